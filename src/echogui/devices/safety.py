"""The safety gate: every motion is checked here before the robot driver will send it.

`SafetyEnvelope.approve_linear` / `approve_joint` check the target and the whole path,
sampled densely with the same path model the controller executes
(`devices.robot.trajectory`), and return an `ApprovedMotion` or raise `SafetyViolation`
with readable reasons. `URRobot.execute` accepts nothing else and re-verifies the seal.

The envelope (all in {B}, metres):
- a workspace box for the TCP (probe tip);
- a virtual plane toward the patient's head: the TCP never goes beyond it;
- a minimum clearance above the bed plane and above obstacles (the patient's body): a
  bounding box and/or a point cloud given with `update_obstacles`, kept as a height map
  dilated by the clearance radius so a lookup is one array index;
- TCP speed/acceleration and joint speed/acceleration limits;
- joint limits and IK reachability with a continuous joint solution from the current q (a
  straight Cartesian line that needs a branch switch or excessive joint speed is refused,
  because the controller would protective-stop on it).

Inputs are checked before anything is computed from them: a pose must be a finite proper
rigid transform (RᵀR = I, det R = +1, bottom row 0 0 0 1: a sheared, scaled or mirrored
matrix describes no pose the robot can take), joint vectors six finite numbers, speeds and
accelerations finite positive numbers, and both ends of a path inside the workspace box
before the path is sampled, so the sampling is bounded by the box (a target 10⁶ m away
once sampled its path for 10 s, then ran out of memory).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import maximum_filter

from echogui.core import kinematics as kin
from echogui.core.trajectory import JointPath, LinearPath


class SafetyViolation(Exception):
    """A pose or motion left the envelope; `reasons` lists each finding in words."""

    def __init__(self, reasons):
        self.reasons = list(reasons)
        super().__init__("; ".join(self.reasons) if self.reasons else "unsafe motion")


@dataclass(frozen=True)
class Verdict:
    ok: bool
    reasons: tuple[str, ...] = ()

    def __bool__(self):
        return self.ok


@dataclass(frozen=True)
class SafetyConfig:
    # TCP workspace box (the default leaves the base column and the floor out).
    workspace_min_m: tuple[float, float, float] = (-0.60, 0.15, 0.02)
    workspace_max_m: tuple[float, float, float] = (0.60, 0.85, 0.80)
    # Virtual plane toward the head: a point on it and its normal pointing toward the head.
    # Allowed: (p − point)·normal ≤ 0. Default: head toward +y_B (contract), plane at y = 0.80.
    head_plane_point_m: tuple[float, float, float] = (0.0, 0.80, 0.0)
    head_plane_normal: tuple[float, float, float] = (0.0, 1.0, 0.0)
    # Bed top plane (z_B of the mattress) and clearance kept above bed and body.
    bed_top_z_m: float = 0.0
    min_clearance_m: float = 0.03
    # Optional body bounding region (min, max corners); the TCP stays min_clearance above it.
    body_box_min_m: tuple[float, float, float] | None = None
    body_box_max_m: tuple[float, float, float] | None = None
    # Motion limits (moveL: m/s, m/s²; moveJ: rad/s, rad/s²).
    max_tcp_speed_m_s: float = 0.25
    max_tcp_acc_m_s2: float = 1.2
    max_joint_speed_rad_s: float = 1.05
    max_joint_acc_rad_s2: float = 1.4
    joint_limits_rad: tuple = tuple(map(tuple, kin.JOINT_LIMITS_RAD))
    tcp_offset_m: float = kin.DEFAULT_TCP_OFFSET_M
    # Path sampling and IK continuity.
    path_step_m: float = 0.002
    path_step_rad: float = 0.01
    # The arm's joint speed needed by a moveL at full speed must stay under this (rad/s).
    joint_speed_limit_for_linear_rad_s: float = kin.JOINT_SPEED_MAX_RAD_S * 0.8
    obstacle_cell_m: float = 0.01


# A pose's rotation must be orthonormal to this (products of exact transforms stay ~1e-15).
RIGID_TOL = 1e-6


def _number(value, what: str) -> float:
    """A finite real number (not a bool, a string or an array), else SafetyViolation."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SafetyViolation([f"{what} must be a number, got {type(value).__name__}"])
    return float(value)


def _as_pose(T, name: str) -> np.ndarray:
    """A finite proper rigid 4x4 transform as float64, else SafetyViolation naming it."""
    try:
        T = np.array(T, dtype=float)
    except (TypeError, ValueError):
        raise SafetyViolation([f"{name} pose is not numeric"]) from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SafetyViolation([f"{name} pose is not a finite 4x4 transform"])
    R = T[:3, :3]
    with np.errstate(all="ignore"):  # a junk matrix of 1e300s overflows: it is refused all the same
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        det = float(np.linalg.det(R))
    if not err <= RIGID_TOL or not det > 0 or np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-12:
        raise SafetyViolation([f"{name} pose is not a rigid transform (rotation error {err:.2g}, "
                               f"det {det:.3g}, bottom row {T[3].tolist()})"])
    return T


def _as_joints(q, name: str) -> np.ndarray:
    try:
        q = np.array(q, dtype=float)
    except (TypeError, ValueError):
        raise SafetyViolation([f"{name} joint vector is not numeric"]) from None
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise SafetyViolation([f"{name} joint vector is not 6 finite numbers"])
    return q


# ---------------------------------------------------------------- the approved motion
_GATE_TOKEN = object()


def _digest(*arrays) -> str:
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    return h.hexdigest()


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class ApprovedMotion:
    """A motion the gate checked. Only `SafetyEnvelope` can make one (a private token), its
    arrays are read-only and sealed with a digest that `verify_approved` re-checks."""

    kind: str  # "linear" | "joint"
    T_from: np.ndarray
    T_to: np.ndarray
    q_from: np.ndarray
    q_to: np.ndarray
    speed: float
    acc: float
    s: np.ndarray  # path parameter of each checked sample
    T_path: np.ndarray  # (n,4,4) checked TCP poses
    q_path: np.ndarray  # (n,6) joint solution along the path
    envelope_id: int = 0
    _token: object = field(default=None, repr=False, compare=False)
    _seal: str = field(default="", repr=False, compare=False)

    def __post_init__(self):
        if self._token is not _GATE_TOKEN:
            raise TypeError("ApprovedMotion is issued by SafetyEnvelope.approve_linear/approve_joint only")

    @property
    def length(self) -> float:
        if self.kind == "linear":
            return float(np.linalg.norm(self.T_to[:3, 3] - self.T_from[:3, 3]))
        return float(np.max(np.abs(self.q_to - self.q_from)))


def _seal_of(m: ApprovedMotion) -> str:
    return _digest(m.T_from, m.T_to, m.q_from, m.q_to, [m.speed, m.acc, m.envelope_id], m.s, m.T_path, m.q_path,
                   [0.0 if m.kind == "linear" else 1.0])


def verify_approved(motion) -> ApprovedMotion:
    """Raise SafetyViolation unless `motion` is an intact ApprovedMotion from the gate."""
    if not isinstance(motion, ApprovedMotion):
        raise SafetyViolation([f"not an ApprovedMotion from the safety gate: {type(motion).__name__}"])
    if motion._token is not _GATE_TOKEN or motion._seal != _seal_of(motion):
        raise SafetyViolation(["ApprovedMotion was altered after approval"])
    return motion


# ---------------------------------------------------------------- the envelope
class SafetyEnvelope:
    def __init__(self, config: SafetyConfig | None = None):
        self.config = config or SafetyConfig()
        c = self.config
        self._lo = np.array(c.workspace_min_m, float)
        self._hi = np.array(c.workspace_max_m, float)
        self._pp = np.array(c.head_plane_point_m, float)
        n = np.array(c.head_plane_normal, float)
        self._pn = n / np.linalg.norm(n)
        self._jl = np.array(c.joint_limits_rad, float)
        self._T_ft = kin.tcp_transform(c.tcp_offset_m)
        self._height = None  # (grid, x0, y0, cell)
        self._obstacle_count = 0
        # counts update_obstacles calls: an approval planned ahead (a preview the run reuses)
        # holds only while the obstacles it was checked against are the same
        self.obstacles_version = 0

    # -- obstacles
    def update_obstacles(self, points) -> None:
        """Obstacle points in {B} (e.g. the reconstructed body); replaces earlier ones."""
        self.obstacles_version += 1
        c = self.config
        try:
            P = np.array(points, dtype=float).reshape(-1, 3)
        except (TypeError, ValueError):
            raise SafetyViolation(["obstacle points must be an (N, 3) array of numbers"]) from None
        P = P[np.all(np.isfinite(P), axis=1)]
        # Only points the TCP can come near matter: those under the workspace box, widened by
        # the clearance (a stray return 10 km away once sized the height map to fill memory).
        r = c.min_clearance_m + c.obstacle_cell_m
        near = np.all((P[:, :2] >= self._lo[:2] - r) & (P[:, :2] <= self._hi[:2] + r), axis=1)
        P = P[near]
        self._obstacle_count = len(P)
        if not len(P):
            self._height = None
            return
        cell = c.obstacle_cell_m
        r = c.min_clearance_m
        x0, y0 = P[:, 0].min() - r - cell, P[:, 1].min() - r - cell
        ix = ((P[:, 0] - x0) / cell).astype(int)
        iy = ((P[:, 1] - y0) / cell).astype(int)
        pad = int(math.ceil(r / cell)) + 1
        grid = np.full((ix.max() + pad + 1, iy.max() + pad + 1), -np.inf)
        np.maximum.at(grid, (ix, iy), P[:, 2])
        # Dilate by the clearance radius: a TCP anywhere within r (horizontally) of a point
        # must be r above it (a cylinder, slightly conservative against a sphere).
        k = int(math.ceil(r / cell))
        yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
        footprint = (xx * xx + yy * yy) * cell * cell <= (r + cell) ** 2
        grid = maximum_filter(grid, footprint=footprint, mode="constant", cval=-np.inf)
        self._height = (grid, x0, y0, cell)

    def _obstacle_top(self, p: np.ndarray) -> np.ndarray:
        """Highest dilated obstacle z under each position (−inf where none)."""
        out = np.full(len(p), -np.inf)
        if self._height is None:
            return out
        grid, x0, y0, cell = self._height
        fx = np.floor((p[:, 0] - x0) / cell)
        fy = np.floor((p[:, 1] - y0) / cell)
        inside = (fx >= 0) & (fy >= 0) & (fx < grid.shape[0]) & (fy < grid.shape[1])  # before any int cast
        out[inside] = grid[fx[inside].astype(int), fy[inside].astype(int)]
        return out

    # -- position checks, vectorised; one reason per kind of violation
    def _position_reasons(self, p: np.ndarray, what: str) -> list[str]:
        c = self.config
        reasons = []
        mm = 1000.0
        below = p < self._lo - 1e-9
        above = p > self._hi + 1e-9
        if below.any() or above.any():
            i = int(np.argmax(np.any(below | above, axis=1)))
            reasons.append(f"{what} leaves the workspace box at ({p[i, 0] * mm:.0f}, {p[i, 1] * mm:.0f}, "
                           f"{p[i, 2] * mm:.0f}) mm (box {np.round(self._lo * mm).astype(int).tolist()}–"
                           f"{np.round(self._hi * mm).astype(int).tolist()} mm)")
        beyond = (p - self._pp) @ self._pn
        if np.any(beyond > 1e-9):
            reasons.append(f"{what} crosses the head-side safety plane by {beyond.max() * mm:.1f} mm")
        z_bed = c.bed_top_z_m + c.min_clearance_m
        if np.any(p[:, 2] < z_bed - 1e-9):
            reasons.append(f"{what} comes within {c.min_clearance_m * mm:.0f} mm of the bed "
                           f"(lowest {(p[:, 2].min() - c.bed_top_z_m) * mm:.1f} mm above it)")
        if c.body_box_min_m is not None and c.body_box_max_m is not None:
            lo = np.array(c.body_box_min_m) - [c.min_clearance_m, c.min_clearance_m, 0.0]
            hi = np.array(c.body_box_max_m)
            over = np.all(p[:, :2] >= lo[:2], axis=1) & np.all(p[:, :2] <= hi[:2] + c.min_clearance_m, axis=1)
            low = over & (p[:, 2] < hi[2] + c.min_clearance_m - 1e-9)
            if low.any():
                reasons.append(f"{what} comes within {c.min_clearance_m * mm:.0f} mm of the body region")
        top = self._obstacle_top(p)
        gap = p[:, 2] - top
        if np.any(gap < c.min_clearance_m - 1e-9):
            reasons.append(f"{what} comes within {c.min_clearance_m * mm:.0f} mm of an obstacle "
                           f"(closest {max(gap.min(), 0.0) * mm:.1f} mm above the surface)")
        return reasons

    def _joint_reasons(self, Q: np.ndarray, what: str) -> list[str]:
        bad = (Q < self._jl[:, 0] - 1e-9) | (Q > self._jl[:, 1] + 1e-9)
        if not bad.any():
            return []
        j = int(np.argmax(bad.any(axis=0)))
        return [f"{what} exceeds the limit of joint {j + 1} ({np.degrees(self._jl[j]).round().tolist()} deg)"]

    def check_pose(self, T_B_C, q_near=None) -> Verdict:
        """Is this TCP pose inside the envelope and reachable within the joint limits?"""
        try:
            T = _as_pose(T_B_C, "the")
            q_near = None if q_near is None else _as_joints(q_near, "the nearby")
        except SafetyViolation as exc:
            return Verdict(False, tuple(exc.reasons))
        reasons = self._position_reasons(T[None, :3, 3], "target")
        if reasons:
            return Verdict(False, tuple(reasons))
        if q_near is None:
            sols = [s for s in kin.ik_solutions(T, self._T_ft) if np.all(np.isfinite(s))]
            if not sols:
                reasons.append("target is out of the robot's reach")
        elif kin.ik_closest(T, q_near, self._T_ft) is None:
            reasons.append("target is out of the robot's reach within the joint limits")
        return Verdict(not reasons, tuple(reasons))

    def _limit_reasons(self, speed, acc, vmax, amax, unit) -> list[str]:
        speed = _number(speed, "speed")
        acc = _number(acc, "acceleration")
        reasons = []
        if not (np.isfinite(speed) and speed > 0):
            reasons.append(f"speed must be positive, got {speed}")
        elif speed > vmax + 1e-12:
            reasons.append(f"speed {speed:g} {unit}/s exceeds the limit {vmax:g} {unit}/s")
        if not (np.isfinite(acc) and acc > 0):
            reasons.append(f"acceleration must be positive, got {acc}")
        elif acc > amax + 1e-12:
            reasons.append(f"acceleration {acc:g} {unit}/s² exceeds the limit {amax:g} {unit}/s²")
        return reasons

    def _issue(self, **kw) -> ApprovedMotion:
        arrays = {k: _frozen(kw[k]) for k in ("T_from", "T_to", "q_from", "q_to", "s", "T_path", "q_path")}
        m = ApprovedMotion(kind=kw["kind"], speed=float(kw["speed"]), acc=float(kw["acc"]), envelope_id=id(self),
                           _token=_GATE_TOKEN, **arrays)
        object.__setattr__(m, "_seal", _seal_of(m))
        return m

    def approve_linear(self, T_from, T_to, speed: float, acc: float, q_from=None) -> ApprovedMotion:
        """Check a moveL from T_from (the current pose; `q_from` its joint angles, else the IK
        branch nearest UR's home posture) to T_to."""
        c = self.config
        T_from = _as_pose(T_from, "start")
        T_to = _as_pose(T_to, "target")
        if q_from is not None:
            q_from = _as_joints(q_from, "start")
        reasons = self._limit_reasons(speed, acc, c.max_tcp_speed_m_s, c.max_tcp_acc_m_s2, "m")
        reasons += self._position_reasons(T_to[None, :3, 3], "target")
        # Both ends inside the (convex) box before sampling: the path between them is bounded.
        outside = [f"{name} pose is outside the workspace box" for name, T in (("start", T_from), ("target", T_to))
                   if np.any(T[:3, 3] < self._lo - 1e-9) or np.any(T[:3, 3] > self._hi + 1e-9)]
        if outside:
            raise SafetyViolation(reasons + [r for r in outside if r not in reasons and not r.startswith("target")])
        path = LinearPath(T_from, T_to)
        n = max(2, int(math.ceil(path.translation_m / c.path_step_m)) + 1,
                int(math.ceil(path.rotation_rad / c.path_step_rad)) + 1)
        s = np.linspace(0.0, 1.0, n)
        T_path = path.poses(s)
        path_reasons = self._position_reasons(T_path[:, :3, 3], "path")
        reasons += [r for r in path_reasons if r.replace("path", "target", 1) not in reasons]
        if reasons:
            raise SafetyViolation(reasons)
        q0 = q_from if q_from is not None else kin.ik_closest(T_from, kin.HOME_Q, self._T_ft)
        if q0 is None:
            raise SafetyViolation(["start pose is out of the robot's reach"])
        # Continuity: each step's joint change, at the commanded speed, must stay below the
        # joint speed limit; the controller's IK would otherwise jump branch or overspeed.
        Q = np.empty((n, 6))
        q = q0
        ds = max(path.length / (n - 1), 1e-9)
        for i in range(n):
            qi = kin.ik_closest(T_path[i], q, self._T_ft)
            if qi is None:
                raise SafetyViolation([f"path leaves the reachable workspace at {s[i] * 100:.0f} % "
                                       f"({T_path[i, 0, 3] * 1000:.0f}, {T_path[i, 1, 3] * 1000:.0f}, "
                                       f"{T_path[i, 2, 3] * 1000:.0f}) mm"])
            if i and np.max(np.abs(qi - q)) * speed / ds > c.joint_speed_limit_for_linear_rad_s:
                raise SafetyViolation([f"path passes too close to a singularity at {s[i] * 100:.0f} % "
                                       "(the joints would have to move too fast)"])
            Q[i] = q = qi
        reasons = self._joint_reasons(Q, "path")
        if reasons:
            raise SafetyViolation(reasons)
        return self._issue(kind="linear", T_from=T_from, T_to=T_to, q_from=Q[0], q_to=Q[-1], speed=speed, acc=acc,
                           s=s, T_path=T_path, q_path=Q)

    def approve_joint(self, q_from, q_to, speed: float, acc: float) -> ApprovedMotion:
        """Check a moveJ: joint limits, and every TCP pose along the joint-space line (FK)."""
        c = self.config
        q_from = _as_joints(q_from, "start")
        q_to = _as_joints(q_to, "target")
        reasons = self._limit_reasons(speed, acc, c.max_joint_speed_rad_s, c.max_joint_acc_rad_s2, "rad")
        reasons += self._joint_reasons(np.stack([q_from, q_to]), "target")
        if reasons:
            raise SafetyViolation(reasons)
        path = JointPath(q_from, q_to)
        # Sample so the TCP moves at most ~path_step between samples (reach 0.85 m + tool).
        lever = kin.REACH_M + c.tcp_offset_m
        n = max(2, int(math.ceil(path.length * lever / c.path_step_m)) + 1)
        s = np.linspace(0.0, 1.0, n)
        Q = path.qs(s)
        T_path = kin.fk_batch(Q, self._T_ft)
        reasons = self._position_reasons(T_path[-1:, :3, 3], "target")
        reasons += [r for r in self._position_reasons(T_path[:, :3, 3], "path")
                    if r.replace("path", "target", 1) not in reasons]
        if reasons:
            raise SafetyViolation(reasons)
        return self._issue(kind="joint", T_from=T_path[0], T_to=T_path[-1], q_from=q_from, q_to=q_to, speed=speed,
                           acc=acc, s=s, T_path=T_path, q_path=Q)

    def contains_positions(self, p) -> np.ndarray:
        """Per-position inside test (for independent checks in tests and the GUI)."""
        p = np.atleast_2d(np.asarray(p, dtype=float))
        return np.array([not self._position_reasons(pi[None], "p") for pi in p])
