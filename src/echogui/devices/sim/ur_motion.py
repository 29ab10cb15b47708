"""The simulated arm: its kinematic state, the motion it executes, and the limits a real
UR5e controller holds it to whatever a client commands.

A real controller does not trust its clients: its motion planner slows a move so that the
configured tool-speed and joint-speed limits hold, and its safety system protective-stops
the arm when a limit is exceeded anyway or the TCP reaches a safety plane. Without that the
simulator once drove the probe into the bed at 3 m/s on a plain ur_rtde `moveL`. Here:
- `SafetyLimits`: tool speed, joint speed, safety planes (the TCP stays on the side each
  normal points to); `SafetyLimits.for_workcell` sets the planes just outside the app's own
  envelope (bed top, head side), as an integrator would configure the robot;
- `ArmMotion.start` scales the commanded speed down to the limits (moveL: tool speed; moveJ:
  joint speed, and the joint speed at which the TCP peaks at the tool-speed limit);
- `ArmMotion.step` advances one control tick and reports a violation (a joint or tool speed
  above its limit, a TCP beyond a plane, an unreachable step or an IK branch jump) before
  the pose is applied, so a stopped arm is never past a plane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core.geometry import T_to_pose_vector
from echogui.devices.robot import kinematics as kin
from echogui.devices.robot.trajectory import PathMotion

# A joint step larger than this in one 2 ms cycle means IK switched branch (a singularity).
MAX_JOINT_STEP_RAD = 0.05
# The monitor's margin over a limit: the planner's own rounding must not trip it.
LIMIT_MARGIN = 1.05
# UR e-series "normal" safety preset: tool speed 1.5 m/s; joints 180 deg/s.
DEFAULT_TCP_SPEED_MAX_M_S = 1.5
# What the work cell's integrator configures: the probe near a patient never faster than this.
WORKCELL_TCP_SPEED_MAX_M_S = 0.5
# The controller's planes sit this far outside the app's own envelope (defence in depth).
WORKCELL_PLANE_MARGIN_M = 0.02


@dataclass(frozen=True)
class SafetyLimits:
    tcp_speed_max_m_s: float = DEFAULT_TCP_SPEED_MAX_M_S
    joint_speed_max_rad_s: float = kin.JOINT_SPEED_MAX_RAD_S
    planes: tuple = ()  # ((point (3,), normal (3,)), ...): allowed (p - point) . normal >= 0

    @classmethod
    def for_workcell(cls, layout) -> "SafetyLimits":
        """Planes at the bed top and just beyond the app's head-side plane of `layout`
        (a `core.planning.WorkcellLayout`), a tool-speed limit for work near a patient."""
        h = layout.safety_hints()
        head_n = np.asarray(h["head_plane_normal"], float)
        head_n = head_n / np.linalg.norm(head_n)
        head_p = np.asarray(h["head_plane_point_m"], float) + WORKCELL_PLANE_MARGIN_M * head_n
        bed_p = (0.0, 0.0, float(h["bed_top_z_m"]))
        return cls(tcp_speed_max_m_s=WORKCELL_TCP_SPEED_MAX_M_S,
                   planes=((bed_p, (0.0, 0.0, 1.0)), (tuple(head_p), tuple(-head_n))))

    def plane_violation(self, p: np.ndarray) -> str | None:
        for point, normal in self.planes:
            d = float((np.asarray(p, float) - point) @ np.asarray(normal, float))
            if d < 0:
                return f"TCP reaches a safety plane ({-d * 1000:.1f} mm beyond it)"
        return None


class ArmMotion:
    """Joint angles, TCP pose and speed of the simulated arm, and the motion in progress.
    Not thread-safe: the controller calls it under its lock."""

    def __init__(self, T_ft: np.ndarray, q0, dt: float, limits: SafetyLimits):
        self.T_ft = np.array(T_ft, dtype=float)
        self.q = np.array(q0, dtype=float)
        self.T = kin.fk(self.q, self.T_ft)
        self.pose = T_to_pose_vector(self.T)
        self.qd = np.zeros(6)
        self.tcp_speed = np.zeros(6)
        self.dt = dt
        self.limits = limits
        self.motion: PathMotion | None = None
        self.t0 = 0.0
        self.speed_scaling = 1.0

    # -- commands
    def set_tcp(self, T_ft: np.ndarray) -> None:
        self.T_ft = np.array(T_ft, dtype=float)
        self.T = kin.fk(self.q, self.T_ft)
        self.pose = T_to_pose_vector(self.T)

    def start(self, path, speed: float, acc: float, t: float) -> None:
        """Begin `path` at time t with the commanded speed, slowed to the limits."""
        lim = self.limits
        speed = max(float(speed), 1e-6)
        acc = max(float(acc), 1e-6)
        allowed = speed
        if path.kind == "linear":
            if path.translation_m > 1e-7:
                allowed = min(speed, lim.tcp_speed_max_m_s)
        else:
            allowed = min(speed, lim.joint_speed_max_rad_s, self._joint_speed_for_tcp_limit(path))
        self.speed_scaling = allowed / speed
        self.motion = PathMotion(path, allowed, acc)
        self.t0 = t

    def _joint_speed_for_tcp_limit(self, path) -> float:
        """The leading joint's speed at which the TCP's peak speed along a joint path is the
        tool-speed limit (TCP speed = |dp/ds| / length × joint speed along the line)."""
        if path.length <= 1e-9:
            return math.inf
        s = np.linspace(0.0, 1.0, 65)
        p = kin.fk_batch(path.qs(s), self.T_ft)[:, :3, 3]
        dp_ds = np.linalg.norm(np.diff(p, axis=0), axis=1).max() / (s[1] - s[0])
        if dp_ds <= 1e-12:
            return math.inf
        return self.limits.tcp_speed_max_m_s * path.length / dp_ds / LIMIT_MARGIN

    def stop(self, t: float, dec: float) -> None:
        if self.motion is not None:
            self.motion.stop(t - self.t0, dec)

    def halt(self) -> None:
        """Stand still where the arm is (nowhere valid to ramp down to)."""
        self.motion = None
        self.qd[:] = 0.0
        self.tcp_speed[:] = 0.0

    # -- one control tick
    def step(self, t: float, dt: float) -> tuple[str, str]:
        """Advance to time t (dt since the last tick). Returns (event, reason): event ''
        (moving or idle), 'finished' (the motion ended this tick), or 'violation' (the arm
        was halted at its last pose, before the violating one; reason says why)."""
        m = self.motion
        if m is None:
            self.qd[:] = 0.0
            self.tcp_speed[:] = 0.0
            return "", ""
        tau = t - self.t0
        s = m.sample(tau)
        q_prev, T_prev = self.q, self.T
        if m.path.kind == "linear":
            T = m.path.pose(s)
            q = kin.ik_closest(T, q_prev, self.T_ft)
            if q is None or np.max(np.abs(q - q_prev)) > MAX_JOINT_STEP_RAD * max(1.0, dt / self.dt):
                self.halt()
                return "violation", "moveL path leaves the reachable workspace or crosses a singularity"
        else:
            q = m.path.q(s)
            T = kin.fk(q, self.T_ft)
        reason = self._violation(q, q_prev, T, T_prev, dt)
        if reason:
            self.halt()
            return "violation", reason
        self.qd = (q - q_prev) / dt
        v = (T[:3, 3] - T_prev[:3, 3]) / dt
        w = T_prev[:3, :3] @ Rotation.from_matrix(T_prev[:3, :3].T @ T[:3, :3]).as_rotvec() / dt
        self.tcp_speed = np.concatenate([v, w])
        self.q, self.T = q, T
        self.pose = T_to_pose_vector(T)
        if not m.finished(tau):
            return "", ""
        if m.reached_end(tau) and m.path.kind == "linear":
            # Land exactly on the commanded target, as the controller's final setpoint.
            self.T = m.path.T1.copy()
            self.pose = T_to_pose_vector(self.T)
        self.halt()
        self.speed_scaling = 1.0
        return "finished", ""

    def _violation(self, q, q_prev, T, T_prev, dt) -> str:
        lim = self.limits
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(T))):
            return "the motion produced a non-finite joint position"
        if not kin.within_joint_limits(q):
            return "joint position limit"
        plane = lim.plane_violation(T[:3, 3])
        if plane:
            return plane
        # Speeds from positions over at least one nominal tick: a tick the loop ran late
        # covers more time, not more speed.
        span = max(dt, self.dt)
        qd = float(np.max(np.abs(q - q_prev))) / span
        if qd > lim.joint_speed_max_rad_s * LIMIT_MARGIN:
            return f"joint speed limit ({qd:.2f} rad/s > {lim.joint_speed_max_rad_s:.2f})"
        v = float(np.linalg.norm(T[:3, 3] - T_prev[:3, 3])) / span
        if v > lim.tcp_speed_max_m_s * LIMIT_MARGIN + 1e-3:
            return f"tool speed limit ({v:.2f} m/s > {lim.tcp_speed_max_m_s:.2f})"
        return ""
