"""Geometric paths and time profiles of UR moveL / moveJ.

Both the safety gate (which samples the path it approves) and the simulated controller
(which executes it) use these, so the checked path is the executed path.

- moveL: the TCP position moves on a straight line and the orientation by slerp, both with
  one scalar parameter s ∈ [0, 1]; the profile is a trapezoid in arc length with the tool
  speed/acceleration (a pure rotation uses them as rad/s, rad/s², as the UR controller does).
- moveJ: all joints move on the straight joint-space line; the leading joint follows a
  trapezoid with the joint speed/acceleration and the others are scaled to arrive together.
- A stop decelerates along the same path, so a stopped robot stays on the approved path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core.geometry import make_T


@dataclass(frozen=True)
class TrapezoidProfile:
    """Time law s(t) over a distance `length` with speed `v` and acceleration `a`."""

    length: float
    v: float
    a: float

    def __post_init__(self):
        if self.v <= 0 or self.a <= 0:
            raise ValueError("speed and acceleration must be positive")

    @property
    def _ramp(self):
        # (peak speed, ramp time, ramp distance); a triangle when the cruise speed is not reached
        d_ramp = self.v * self.v / (2 * self.a)
        if 2 * d_ramp >= self.length:
            vp = math.sqrt(self.a * self.length)
            return vp, vp / self.a, self.length / 2
        return self.v, self.v / self.a, d_ramp

    @property
    def duration(self) -> float:
        if self.length <= 0:
            return 0.0
        vp, tr, dr = self._ramp
        return 2 * tr + (self.length - 2 * dr) / vp

    def at(self, t: float) -> tuple[float, float]:
        """(distance, speed) at time t ≥ 0."""
        if self.length <= 0:
            return 0.0, 0.0
        vp, tr, dr = self._ramp
        T = self.duration
        if t <= 0:
            return 0.0, 0.0
        if t < tr:
            return 0.5 * self.a * t * t, self.a * t
        if t < T - tr:
            return dr + vp * (t - tr), vp
        if t < T:
            tau = T - t
            return self.length - 0.5 * self.a * tau * tau, self.a * tau
        return self.length, 0.0


class LinearPath:
    """Straight TCP line from T0 to T1 (position linear, orientation slerp)."""

    kind = "linear"

    def __init__(self, T0, T1):
        self.T0 = np.array(T0, dtype=float)
        self.T1 = np.array(T1, dtype=float)
        self.dp = self.T1[:3, 3] - self.T0[:3, 3]
        self.rel_rotvec = Rotation.from_matrix(self.T0[:3, :3].T @ self.T1[:3, :3]).as_rotvec()
        self.translation_m = float(np.linalg.norm(self.dp))
        self.rotation_rad = float(np.linalg.norm(self.rel_rotvec))

    @property
    def length(self) -> float:
        """Profile distance: metres, or radians for a pure rotation."""
        return self.translation_m if self.translation_m > 1e-7 else self.rotation_rad

    def pose(self, s: float) -> np.ndarray:
        s = min(max(float(s), 0.0), 1.0)
        R = self.T0[:3, :3] @ Rotation.from_rotvec(self.rel_rotvec * s).as_matrix()
        return make_T(R, self.T0[:3, 3] + self.dp * s)

    def poses(self, s) -> np.ndarray:
        s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
        R = self.T0[:3, :3] @ Rotation.from_rotvec(self.rel_rotvec[None, :] * s[:, None]).as_matrix()
        return make_T(R, self.T0[:3, 3] + self.dp[None, :] * s[:, None])


class JointPath:
    """Straight joint-space line from q0 to q1."""

    kind = "joint"

    def __init__(self, q0, q1):
        self.q0 = np.array(q0, dtype=float)
        self.q1 = np.array(q1, dtype=float)
        self.dq = self.q1 - self.q0

    @property
    def length(self) -> float:
        return float(np.max(np.abs(self.dq)))

    def q(self, s: float) -> np.ndarray:
        s = min(max(float(s), 0.0), 1.0)
        return self.q0 + self.dq * s

    def qs(self, s) -> np.ndarray:
        s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
        return self.q0[None, :] + self.dq[None, :] * s[:, None]


class PathMotion:
    """A path executed with a trapezoid, interruptible by a decelerating stop.

    `sample(t)` gives the path parameter s ∈ [0, 1] at time t since start; `stop(t, dec)`
    replaces the rest of the profile by a ramp down at `dec` from the current speed.
    """

    def __init__(self, path, speed: float, acc: float):
        self.path = path
        self.L = path.length
        self.profile = TrapezoidProfile(max(self.L, 0.0), speed, acc)
        self._stop = None  # (t_stop, d_stop, v_stop, dec)

    @property
    def stopping(self) -> bool:
        return self._stop is not None

    def _dist(self, t):
        if self._stop is None:
            return self.profile.at(t)
        t0, d0, v0, dec = self._stop
        tau = min(max(t - t0, 0.0), v0 / dec if dec > 0 else 0.0)
        return min(d0 + v0 * tau - 0.5 * dec * tau * tau, self.L), max(v0 - dec * tau, 0.0)

    def sample(self, t: float) -> float:
        if self.L <= 0:
            return 1.0
        return self._dist(t)[0] / self.L

    def finished(self, t: float) -> bool:
        if self._stop is None:
            return t >= self.profile.duration
        t0, d0, v0, dec = self._stop
        return dec <= 0 or t >= t0 + v0 / dec

    def reached_end(self, t: float) -> bool:
        return self.finished(t) and self.sample(t) >= 1.0 - 1e-12

    def stop(self, t: float, dec: float):
        if self._stop is not None:
            return
        d, v = self.profile.at(t)
        self._stop = (t, d, v, max(float(dec), 1e-6))
