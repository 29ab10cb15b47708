"""Where the calibration puts the LiDAR: poses over the board, their order, and the fast plan.

Pure geometry on the robot's prior knowledge, like `core.planning` (the work-cell layout and the
CAD mount it takes its defaults from): `calibration_poses` (a well-conditioned, reachable set of
probe poses over the board, `CalibrationPlanParams`), `sector_on_board` and
`predicted_uncertainty` (what a pose set sees and how well it would determine T_C_L),
`calibration_tour` (their visiting order), and the fast calibration's pose sequence
`calibration_plan` (each pose the one with the most information per second of robot time,
`TransferModel`, `CalibrationPlan`), with `pose_information`, `sigma_from_information` and
`meets_targets` that the schedule (core.calibration_schedule) stops on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core import kinematics as kin
from echogui.core.geometry import SECTOR_DEG, invert_T, make_T
from echogui.core.planning import DEFAULT_LAYOUT, NOMINAL_T_C_L, NOMINAL_T_F_C

# ---------------------------------------------------------------------------------------
# calibration poses


@dataclass(frozen=True)
class CalibrationPlanParams:
    standoff_m: tuple = (0.18, 0.30)   # LiDAR to board along the sector's centre ray
    tilt_deg: float = 25.0             # max tilt about each of two axes (in-plane, out-of-plane)
    yaw_deg: float = 90.0              # max scan-line yaw either side of the sweep orientation
    edge_margin_m: float = 0.04        # the whole sector must land this far inside the edges
    sector_margin_deg: float = 2.0     # and a little beyond the sector's ends
    max_incidence_deg: float = 65.0
    min_tip_clearance_m: float = 0.06  # probe tip above the board
    n_candidates: int = 600
    range_sigma_m: float = 0.0025      # for the predicted uncertainty
    samples_per_pose: int = 600        # ~5 revolutions x ~125 samples in the sector
    max_sigma_translation_m: float = 0.0015
    max_sigma_rotation_deg: float = 0.25


def _sector_hits(T_B_L, board_T_B, board_size, angles_deg):
    """Ray-plane hits of the sector rays on the board's top plane: (p_L (n,3), x_board (n,3),
    cos incidence (n,)), NaN where a ray is parallel to or points away from the plane."""
    T_board_L = invert_T(board_T_B) @ T_B_L
    a = np.radians(angles_deg)
    d_L = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    d_b = d_L @ T_board_L[:3, :3].T
    o_b = T_board_L[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = -o_b[2] / d_b[:, 2]
    r = np.where(r > 0, r, np.nan)
    return d_L * r[:, None], o_b + d_b * r[:, None], np.abs(d_b[:, 2]), r


def sector_on_board(T_B_C, board_T_B, T_C_L=NOMINAL_T_C_L, board_size_m=(0.6, 0.9),
                    sector_deg=SECTOR_DEG, params: CalibrationPlanParams | None = None) -> bool:
    """Whether the whole sector (plus a margin) lands on the board, not too obliquely."""
    p = params or CalibrationPlanParams()
    ang = np.arange(sector_deg[0] - p.sector_margin_deg, sector_deg[1] + p.sector_margin_deg + 1e-9, 0.5)
    _, xb, cos_i, r = _sector_hits(T_B_C @ T_C_L, board_T_B, board_size_m, ang)
    if not np.all(np.isfinite(r)):
        return False
    hx = 0.5 * board_size_m[0] - p.edge_margin_m
    hy = 0.5 * board_size_m[1] - p.edge_margin_m
    inside = (np.abs(xb[:, 0]) <= hx) & (np.abs(xb[:, 1]) <= hy)
    return bool(inside.all() and np.all(cos_i >= np.cos(np.radians(p.max_incidence_deg)))
                and np.all((r > 0.06) & (r < 1.5)))


def _plane_jacobian(T_B_C, T_C_L, board_T_B, board_size_m, sector_deg, n_samples):
    """Rows d r / d xi for the paper's residual r = n_B^T x_B + d_B at the true solution.

    xi = (dω (3), right-multiplied on R_C_L; dt (3) in {C}; two tilts of n_B; d_B).
    """
    ang = np.linspace(sector_deg[0], sector_deg[1], n_samples)
    T_B_L = T_B_C @ T_C_L
    p_L, _, _, r = _sector_hits(T_B_L, board_T_B, board_size_m, ang)
    ok = np.isfinite(r)
    p_L = p_L[ok]
    n_B = board_T_B[:3, 2]
    u1, u2 = board_T_B[:3, 0], board_T_B[:3, 1]
    n_L = T_B_L[:3, :3].T @ n_B
    n_C = T_B_C[:3, :3].T @ n_B
    x_B = p_L @ T_B_L[:3, :3].T + T_B_L[:3, 3]
    J = np.empty((len(p_L), 9))
    J[:, 0:3] = np.cross(p_L, n_L)
    J[:, 3:6] = n_C
    J[:, 6] = x_B @ u1
    J[:, 7] = x_B @ u2
    J[:, 8] = 1.0
    return J


def predicted_uncertainty(tcp_poses, board_T_B, T_C_L=NOMINAL_T_C_L, board_size_m=(0.6, 0.9),
                          sector_deg=SECTOR_DEG, params: CalibrationPlanParams | None = None) -> dict:
    """Observability of T_C_L from a pose set: the Gauss-Newton covariance the calibration
    would report, sigma^2 (J^T J)^-1, for noise-free geometry and the sensor's range sigma.

    Returns `sigma_translation_m` (3, in {C}), `sigma_rotation_deg` (3), `condition` (of the
    column-scaled Jacobian: rotations expressed as millimetres at 0.3 m lever arm) and `ok`
    (both sigmas under the params' limits). A pose set that leaves a direction unobservable
    (all poses parallel, or one tilt axis never exercised) shows up as a huge sigma.
    """
    p = params or CalibrationPlanParams()
    per_pose = max(8, p.samples_per_pose)
    H = np.zeros((9, 9))
    for T in np.asarray(tcp_poses):
        J = _plane_jacobian(T, T_C_L, board_T_B, board_size_m, sector_deg, 60)
        H += J.T @ J * (per_pose / 60.0)
    scale = np.array([0.3] * 3 + [1.0] * 3 + [0.3, 0.3, 1.0])
    Hs = H / np.outer(scale, scale)
    w = np.linalg.eigvalsh(Hs)
    cond = float(np.sqrt(w[-1] / max(w[0], 1e-300)))
    try:
        cov = np.linalg.inv(H) * p.range_sigma_m ** 2
        sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        sig = np.full(9, np.inf)
    sig_rot_deg = np.degrees(sig[0:3])
    sig_t = sig[3:6]
    ok = bool(np.all(sig_t <= p.max_sigma_translation_m) and np.all(sig_rot_deg <= p.max_sigma_rotation_deg))
    return {"sigma_translation_m": sig_t, "sigma_rotation_deg": sig_rot_deg, "condition": cond, "ok": ok}


def _reachable(T_B_C, T_F_C, min_wrist_deg: float = 20.0, min_elbow_deg: float = 15.0,
               min_radius_m: float = 0.15) -> bool:
    """The UR5e reaches T_B_C on the branch nearest its home posture, away from the wrist
    (q5 near 0 or pi), elbow (q3 near 0) and shoulder (wrist centre over the base axis)
    singularities: near those, short straight moves need joint speeds the safety gate
    refuses."""
    T_B_F = T_B_C @ invert_T(T_F_C)
    q = kin.ik_nearest_home(T_B_F)
    if q is None:
        return False
    return bool(abs(np.sin(q[4])) > np.sin(np.radians(min_wrist_deg))
                and abs(np.sin(q[2])) > np.sin(np.radians(min_elbow_deg))
                and np.hypot(*kin.wrist_centre(T_B_F)[:2]) > min_radius_m)


_CANDIDATES: dict = {}


def _calibration_candidates(board_T_B, standoff_m, seed, T_C_L, board_size_m, sector_deg, T_F_C,
                            p: CalibrationPlanParams) -> list:
    """Random TCP poses over the board that see it with the whole sector and that the arm
    reaches (`calibration_poses`' candidates; same seed, same candidates). Memoised: a second
    calibration or check in the same process plans in a fraction of the time."""
    key = (np.asarray(board_T_B, float).tobytes(), standoff_m, seed, np.asarray(T_C_L, float).tobytes(),
           tuple(board_size_m), tuple(sector_deg), np.asarray(T_F_C, float).tobytes(), p)
    hit = _CANDIDATES.get(key)
    if hit is None:
        hit = _CANDIDATES[key] = _draw_candidates(board_T_B, standoff_m, seed, T_C_L, board_size_m, sector_deg,
                                                  T_F_C, p)
        while len(_CANDIDATES) > 8:
            _CANDIDATES.pop(next(iter(_CANDIDATES)))
    return [T.copy() for T in hit]


def _draw_candidates(board_T_B, standoff_m, seed, T_C_L, board_size_m, sector_deg, T_F_C,
                     p: CalibrationPlanParams) -> list:
    lo, hi = standoff_m if standoff_m is not None else p.standoff_m
    rng = np.random.default_rng(seed)
    board_T_B = np.asarray(board_T_B, dtype=float)
    n_B = board_T_B[:3, 2]
    bx, by = board_T_B[:3, 0], board_T_B[:3, 1]
    inv_CL = invert_T(T_C_L)
    cands = []
    for _ in range(p.n_candidates):
        yaw = np.radians(rng.uniform(-p.yaw_deg, p.yaw_deg))
        a_in = np.radians(rng.uniform(-p.tilt_deg, p.tilt_deg))
        a_out = np.radians(rng.uniform(-p.tilt_deg, p.tilt_deg))
        d = rng.uniform(lo, hi)
        target = board_T_B[:3, 3] + bx * rng.uniform(-0.12, 0.12) * board_size_m[0] / 0.6 \
            + by * rng.uniform(-0.22, 0.22) * board_size_m[1] / 0.9
        # Base orientation as in a sweep (x_L along the board normal, z_L along board y),
        # yawed about the normal, then tilted about z_L (in-plane) and y_L (out of plane).
        R0 = np.stack([n_B, np.cross(by, n_B), by], axis=1)
        R = Rotation.from_rotvec(yaw * n_B).as_matrix() @ R0
        R = R @ Rotation.from_rotvec([0.0, 0.0, a_in]).as_matrix() @ Rotation.from_rotvec([0.0, a_out, 0.0]).as_matrix()
        view = -R[:, 0]
        T_B_L = make_T(R, target - d * view)
        T_B_C = T_B_L @ inv_CL
        tip = T_B_C[:3, 3] - board_T_B[:3, 3]
        if tip @ n_B < p.min_tip_clearance_m:
            continue
        if not sector_on_board(T_B_C, board_T_B, T_C_L, board_size_m, sector_deg, p):
            continue
        if not _reachable(T_B_C, T_F_C):
            continue
        cands.append(T_B_C)
    return cands


def calibration_poses(board_T_B: np.ndarray = DEFAULT_LAYOUT.board_T_B, n: int = 20,
                      standoff_m: tuple | None = None, seed: int = 0,
                      T_C_L: np.ndarray = NOMINAL_T_C_L, board_size_m=(0.6, 0.9),
                      sector_deg=SECTOR_DEG, T_F_C: np.ndarray = NOMINAL_T_F_C,
                      params: CalibrationPlanParams | None = None) -> np.ndarray:
    """K = n diverse TCP poses T_B_C over the board, (n,4,4).

    Candidates: the sector's centre ray aimed at a random point of the board's central area
    from a random stand-off, the scan line yawed up to ±`yaw_deg` and the LiDAR tilted up to
    ±`tilt_deg` about two axes (within its scan plane, and out of it). A candidate is kept when
    the whole sector lands on the board (margins, incidence), the tip clears the board, and
    the UR5e can reach it. From those, n are chosen greedily for the largest information
    (D-optimal: each pick maximises log det of the accumulated J^T J of the plane residuals),
    then ordered as a short tour. Raises ValueError when fewer than n candidates survive or the
    result fails the predicted-uncertainty check (`predicted_uncertainty`).
    """
    p = params or CalibrationPlanParams()
    board_T_B = np.asarray(board_T_B, dtype=float)
    cands = _calibration_candidates(board_T_B, standoff_m, seed, T_C_L, board_size_m, sector_deg, T_F_C, p)
    if len(cands) < n:
        raise ValueError(f"only {len(cands)} reachable poses see the board with the whole sector "
                         f"(need {n}): move the board closer or widen the stand-off range")
    infos = []
    for T in cands:
        J = _plane_jacobian(T, T_C_L, board_T_B, board_size_m, sector_deg, 60)
        infos.append(J.T @ J)
    scale = np.array([0.3] * 3 + [1.0] * 3 + [0.3, 0.3, 1.0])
    S = 1.0 / np.outer(scale, scale)
    H = np.eye(9) * 1e-6
    chosen: list[int] = []
    for _ in range(n):
        best, best_val = -1, -np.inf
        for i, I in enumerate(infos):
            if i in chosen:
                continue
            val = np.linalg.slogdet((H + I) * S)[1]
            if val > best_val:
                best, best_val = i, val
        chosen.append(best)
        H = H + infos[best]
    poses = np.array([cands[i] for i in chosen])
    poses = poses[_short_tour(poses)]
    check = predicted_uncertainty(poses, board_T_B, T_C_L, board_size_m, sector_deg, p)
    if not check["ok"]:
        raise ValueError(f"pose set is poorly conditioned: sigma_t {check['sigma_translation_m']} m, "
                         f"sigma_rot {check['sigma_rotation_deg']} deg")
    return poses


def _short_tour(poses: np.ndarray, m_per_rad: float = 0.5) -> np.ndarray:
    """Nearest-neighbour order from the pose nearest the robot base, the cost of a step being
    its translation plus its rotation at `m_per_rad`: a moveL that turns the tool far over a
    short distance needs fast joints (the safety gate refuses it at transfer speed)."""
    xyz = poses[:, :3, 3]
    R = poses[:, :3, :3]
    left = list(range(len(poses)))
    cur = int(np.argmin(np.linalg.norm(xyz, axis=1)))
    order = [cur]
    left.remove(cur)
    while left:
        rel = np.einsum("ji,njk->nik", R[cur], R[left])
        ang = np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1)
        cost = np.linalg.norm(xyz[left] - xyz[cur], axis=1) + m_per_rad * ang
        cur = left[int(np.argmin(cost))]
        order.append(cur)
        left.remove(cur)
    return np.array(order)


def calibration_tour(poses: np.ndarray, T_start: np.ndarray | None = None, speed_m_s: float = 0.20,
                     rot_speed_rad_s: float = 1.0) -> np.ndarray:
    """An order to visit the calibration poses in that keeps the transfers short, starting
    from where the robot is (`T_start`, T_B_C) when given.

    The solve does not depend on the order (the pose set itself is the D-optimal one), the
    robot's time does. Cost of a transfer = the longer of its translation time at `speed_m_s`
    and its rotation time at `rot_speed_rad_s`; nearest neighbour from T_start (or from every
    pose when there is none), then 2-opt with the first node kept first."""
    T = np.asarray(poses, float)
    n = len(T)
    if n < 3:
        return np.arange(n)
    nodes = T if T_start is None else np.concatenate([np.asarray(T_start, float)[None], T])
    p = nodes[:, :3, 3]
    d = np.linalg.norm(p[:, None] - p[None], axis=2) / speed_m_s
    R = nodes[:, :3, :3]
    rel = np.einsum("aji,bjk->abik", R, R)  # R_a^T R_b
    cos = np.clip((np.trace(rel, axis1=2, axis2=3) - 1.0) / 2.0, -1.0, 1.0)
    C = np.maximum(d, np.arccos(cos) / rot_speed_rad_s)
    starts = [0] if T_start is not None else range(len(nodes))
    best = None
    for s0 in starts:
        order, left = [s0], set(range(len(nodes))) - {s0}
        while left:
            j = min(left, key=lambda j: C[order[-1], j])
            order.append(j)
            left.remove(j)
        improved = True
        while improved:  # 2-opt, the first node (the robot) stays first
            improved = False
            for i in range(1, len(order) - 1):
                for k in range(i + 1, len(order)):
                    a, b = order[i - 1], order[i]
                    c = order[k]
                    e = order[k + 1] if k + 1 < len(order) else None
                    old = C[a, b] + (C[c, e] if e is not None else 0.0)
                    new = C[a, c] + (C[b, e] if e is not None else 0.0)
                    if new < old - 1e-9:
                        order[i:k + 1] = order[i:k + 1][::-1]
                        improved = True
        cost = sum(C[order[i], order[i + 1]] for i in range(len(order) - 1))
        if best is None or cost < best[0]:
            best = (cost, order)
    order = np.asarray(best[1])
    if T_start is not None:
        order = order[1:] - 1
    return order


# ---------------------------------------------------------------------------------------
# calibration pose sequence chosen for information per second

# The fast plan's candidates tilt further than calibration_poses' (40 instead of 25 deg): the
# translation along the probe axis (about the board normal, where the plane offset absorbs it)
# is only seen through tilts, and it is the weakest direction of the 25 deg set.
FAST_PLAN_PARAMS = CalibrationPlanParams(tilt_deg=40.0, n_candidates=900)

# What the fast calibration stops on, per axis: each below the worst axis of the 20-pose,
# 10-revolution D-optimal set it replaces (predicted 0.10 / 0.31 / 0.55 mm and 0.024 / 0.071 /
# 0.008 deg), so no direction is known worse than before.
TARGET_SIGMA_TRANSLATION_M = 0.45e-3
TARGET_SIGMA_ROTATION_DEG = 0.07


@dataclass(frozen=True)
class TransferModel:
    """How long the robot takes between two calibration poses, for planning only (the gate's
    approved motions are what runs): a trapezoid over the translation at the transfer speed
    and acceleration, or over the tool's rotation at `rot_speed_rad_s` when that is longer, and
    `overhead_s` a pose (arrival, settle, the wait for the LiDAR's next revolution start)."""

    speed_m_s: float = 0.25
    acc_m_s2: float = 1.2
    rot_speed_rad_s: float = 1.0
    rot_acc_rad_s2: float = 2.0
    overhead_s: float = 0.25
    revolution_s: float = 0.1  # the C1 at 10 Hz
    # the joints (when the arm's start joints are known): the leading joint's travel to the
    # nearest IK solution, at AcquisitionParams' joint move speed; a hop whose wrist must
    # re-wind costs what that joint move costs, however short it is in Cartesian space
    joint_speed_rad_s: float = 1.0
    joint_acc_rad_s2: float = 1.2

    def hop_s(self, T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
        """Seconds from T_a (4,4) to each of T_b (n,4,4)."""
        T_b = np.asarray(T_b, float).reshape(-1, 4, 4)
        d = np.linalg.norm(T_b[:, :3, 3] - T_a[:3, 3], axis=1)
        rel = np.einsum("ji,njk->nik", T_a[:3, :3], T_b[:, :3, :3])
        ang = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
        return np.maximum(_trapezoid_s(d, self.speed_m_s, self.acc_m_s2),
                          _trapezoid_s(ang, self.rot_speed_rad_s, self.rot_acc_rad_s2))


def _trapezoid_s(L, v, a):
    L = np.asarray(L, float)
    return np.where(v * v / a >= L, 2.0 * np.sqrt(L / a), L / v + v / a)


@dataclass(frozen=True)
class CalibrationPlan:
    """Calibration poses in visit order, each chosen for the most information per second of
    robot time (`calibration_plan`). `predicted[k]` is the predicted 1-sigma after the first
    k + 1 poses at the plan's revolutions and the sensor's nominal noise (None before the
    extrinsic is determined); `seconds[k]` the planned cost of pose k (move + recording)."""

    poses: np.ndarray
    revolutions: int
    predicted: list
    seconds: np.ndarray
    samples_per_revolution: int

    def poses_needed(self, sigma_translation_m: float, sigma_rotation_deg: float) -> int | None:
        """How many poses the plan needs for the targets at the nominal noise (None: not reached)."""
        for k, pr in enumerate(self.predicted):
            if pr is not None and meets_targets(pr, sigma_translation_m, sigma_rotation_deg):
                return k + 1
        return None


def meets_targets(pred: dict, sigma_translation_m: float, sigma_rotation_deg: float) -> bool:
    return bool(np.all(np.asarray(pred["sigma_translation_m"]) <= sigma_translation_m)
                and np.all(np.asarray(pred["sigma_rotation_deg"]) <= sigma_rotation_deg))


_INFO_SCALE = np.array([0.3] * 3 + [1.0] * 3 + [0.3, 0.3, 1.0])  # rotations as mm at 0.3 m


def pose_information(T_B_C, board_T_B, T_C_L=NOMINAL_T_C_L, board_size_m=(0.6, 0.9), sector_deg=SECTOR_DEG,
                     n_samples: float = 120.0, range_sigma_m: float = 0.0025) -> np.ndarray:
    """J^T J / sigma^2 (9x9) of one pose's plane residuals for `n_samples` returns on the
    board at range noise `range_sigma_m`: the information it adds about (T_C_L, plane)."""
    J = _plane_jacobian(np.asarray(T_B_C, float), T_C_L, board_T_B, board_size_m, sector_deg, 60)
    return J.T @ J * (float(n_samples) / len(J)) / range_sigma_m ** 2


def sigma_from_information(H: np.ndarray) -> dict | None:
    """The 1-sigma of rotation (deg) and translation (m) of T_C_L from the information H of
    the poses so far (None while H is singular: the extrinsic is not determined yet)."""
    Hs = H / np.outer(_INFO_SCALE, _INFO_SCALE)
    w = np.linalg.eigvalsh(Hs)
    if w[0] <= w[-1] * 1e-12:
        return None
    sig = np.sqrt(np.clip(np.diag(np.linalg.inv(H)), 0.0, None))
    return {"sigma_rotation_deg": np.degrees(sig[0:3]), "sigma_translation_m": sig[3:6]}


def _ik_table(poses: np.ndarray, T_F_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every IK solution of every pose, stacked: (solutions (m,6), the pose each belongs to)."""
    sols, owner = [], []
    for i, T in enumerate(poses):
        for q in kin.ik_solutions(T, T_F_C):
            if np.all(np.isfinite(q)):
                sols.append(q)
                owner.append(i)
    return np.array(sols).reshape(-1, 6), np.array(owner, int)


def _nearest_ik(table, q: np.ndarray, n: int) -> tuple[list, np.ndarray]:
    """For each of the n poses, its IK solution nearest q (max joint distance after 2 pi
    unwrapping, within the joint limits) and that distance (inf: none); kin.ik_closest for all
    poses at once."""
    sols, owner = table
    U = sols + 2 * np.pi * np.round((q - sols) / (2 * np.pi))
    lim = kin.JOINT_LIMITS_RAD
    ok = np.all((U >= lim[:, 0] - 1e-9) & (U <= lim[:, 1] + 1e-9), axis=1)
    d = np.where(ok, np.max(np.abs(U - q), axis=1), np.inf)
    best = np.full(n, np.inf)
    np.minimum.at(best, owner, d)
    out: list = [None] * n
    for j in np.flatnonzero(np.isfinite(d) & (d == best[owner])):
        if out[owner[j]] is None:
            out[owner[j]] = U[j]
    return out, best


def _worst_ratio(H: np.ndarray, target: np.ndarray) -> np.ndarray:
    """max over the six extrinsic axes of (sigma / target)^2 for a stack of information
    matrices (..., 9, 9); inf where one is singular."""
    with np.errstate(all="ignore"):
        try:
            cov = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            return np.full(H.shape[:-2], np.inf)
    var = np.diagonal(cov, axis1=-2, axis2=-1)[..., :6]
    r = np.max(var / target ** 2, axis=-1)
    return np.where(np.isfinite(r) & (np.min(var, axis=-1) > 0), r, np.inf)


def calibration_plan(board_T_B: np.ndarray = DEFAULT_LAYOUT.board_T_B, T_start: np.ndarray | None = None, *,
                     n_max: int = 14, revolutions: int = 15, seed: int = 0, T_C_L: np.ndarray = NOMINAL_T_C_L,
                     board_size_m=(0.6, 0.9), sector_deg=SECTOR_DEG, T_F_C: np.ndarray = NOMINAL_T_F_C,
                     params: CalibrationPlanParams = FAST_PLAN_PARAMS, transfer: TransferModel = TransferModel(),
                     samples_per_revolution: int = 120,
                     target_sigma_translation_m: float = TARGET_SIGMA_TRANSLATION_M,
                     target_sigma_rotation_deg: float = TARGET_SIGMA_ROTATION_DEG,
                     time_weight: float = 0.5, q_start: np.ndarray | None = None) -> CalibrationPlan:
    """Up to `n_max` calibration poses in the order they are visited, from `T_start` (where
    the robot is), each the candidate (`calibration_poses`' generator, tilted up to
    `params.tilt_deg`) that buys the most information per second of robot time: the transfer
    from the previous pose (`transfer`) plus `revolutions` LiDAR revolutions. Until the
    extrinsic is determined "information" is the gain in log det (D-optimal); from then on it
    is the drop of the worst axis' (sigma / target)^2, the quantity the capture stops on
    (core.calibration_schedule), so the plan aims at the weakest direction instead of
    sharpening the strong ones. The tail of the plan is a reserve the capture only visits
    when the measured noise is worse than the nominal. With `q_start` (the arm's joints at
    T_start) each hop also costs the joint travel to the candidate's nearest IK solution.

    `time_weight` is the exponent on the seconds (1: information per second; 0: ignore the
    robot's time). 0.5 measured best: at 1 the plan hops to near poses that add little and
    needs 14 poses (39 s) for the targets, at 0.5 nine (25 s), against 47 s for the 20-pose
    set (TransferModel's estimate; the GUI measured 45 s for it). Logged in
    benchmarks/gui_flow.py."""
    p = params
    board_T_B = np.asarray(board_T_B, dtype=float)
    cands = np.array(_calibration_candidates(board_T_B, None, seed, T_C_L, board_size_m, sector_deg, T_F_C, p))
    if len(cands) < n_max:
        raise ValueError(f"only {len(cands)} reachable poses see the board with the whole sector "
                         f"(need {n_max}): move the board closer or widen the stand-off range")
    n_per_pose = samples_per_revolution * revolutions
    infos = np.array([pose_information(T, board_T_B, T_C_L, board_size_m, sector_deg, n_per_pose, p.range_sigma_m)
                      for T in cands])
    S = 1.0 / np.outer(_INFO_SCALE, _INFO_SCALE)
    target = np.r_[[np.radians(target_sigma_rotation_deg)] * 3, [target_sigma_translation_m] * 3]
    record_s = transfer.overhead_s + revolutions * transfer.revolution_s
    # a prior far below one pose's information: log det is defined from the first pose on
    H = np.eye(9) * 1e-9 * float(np.median(np.trace(infos, axis1=1, axis2=2)))
    H0 = H.copy()
    free = np.ones(len(cands), bool)
    prev = None if T_start is None else np.asarray(T_start, float)
    q = None if q_start is None else np.asarray(q_start, float)
    ik = None if q is None else _ik_table(cands, T_F_C)
    chosen, seconds, predicted = [], [], []
    for _ in range(n_max):
        stack = H[None] + infos
        now = _worst_ratio(H - H0, target) if chosen else np.inf
        if np.isfinite(now):
            gain = now - _worst_ratio(stack - H0[None], target)
        else:
            gain = np.linalg.slogdet(stack * S[None])[1] - np.linalg.slogdet(H * S)[1]
        move = np.zeros(len(cands)) if prev is None else transfer.hop_s(prev, cands)
        q_next = None
        if q is not None:
            q_next, dq = _nearest_ik(ik, q, len(cands))
            move = np.maximum(move, _trapezoid_s(np.where(np.isfinite(dq), dq, 1e3), transfer.joint_speed_rad_s,
                                                 transfer.joint_acc_rad_s2))
        score = np.where(free, gain / (move + record_s) ** time_weight, -np.inf)
        best = int(np.argmax(score))
        chosen.append(best)
        seconds.append(float(move[best] + record_s))
        free[best] = False
        H = H + infos[best]
        prev = cands[best]
        if q_next is not None and q_next[best] is not None:
            q = q_next[best]
        predicted.append(sigma_from_information(H - H0))
    return CalibrationPlan(cands[chosen], int(revolutions), predicted, np.asarray(seconds), samples_per_revolution)
