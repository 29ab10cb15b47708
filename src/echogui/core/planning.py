"""Pose sets and paths shared by the real robot and the simulated world.

Everything here is pure geometry on the robot's prior knowledge: where the board and the bed
are (the work-cell layout), and the LiDAR mount as designed (the CAD value of T_C_L, which
calibration then refines). Nothing here reads a scan.

Work-cell layout (`WorkcellLayout`, default `DEFAULT_LAYOUT`)
------------------------------------------------------------
{B} is the UR5e base: z up, the bed's long axis along +y_B (head toward +y_B), the patient's
left toward +x_B, i.e. toward the robot (contract, "Patient frame default"):

- bed frame {P}: origin on the mattress top, middle of its width and length, axes = {B}'s.
  The robot stands beside the bed on the patient's left: `T_B_bed` puts {P} at
  (-0.50, -0.32, -0.20) m (the phantoms' own default `placement.T_B_P`, resources/README.md),
  so the bed (0.90 x 2.00 m) spans x_B in [-0.95, -0.05], its top 0.20 m below the robot
  base (the robot sits on a 0.75 m pedestal; the mattress top is 0.55 m above the floor).
- calibration board (600 x 900 mm): on a side table on the robot's other side, top surface
  at z_B = -0.15, centred at (0.45, 0, -0.15), 600 mm side along x_B. `board_T_B` maps board
  coordinates (origin at the top-surface centre, z = board normal) into {B}, i.e. it is the
  board's pose T_B_board.
- chest region: the operator lays the patient with the shoulders at the bed's shoulder
  marker (the paper's blue marker at y_P = 0.70 m, which also bounds motion toward the head).
  From that marker the chest of an adult lies, in {P}, between y = 0.32 m (lower ribs) and
  y = 0.66 m (clavicles), |x| <= 0.20 m, and its skin is at most 0.30 m above the mattress.
  (Checked on the 13 shipped MakeHuman bodies, 1.48-1.88 m tall: sternoclavicular joints at
  y = 0.58-0.62, PMI at y = 0.42-0.48, highest chest skin 0.205-0.298 m.) The sweeps are
  planned on that envelope before anything is scanned (`chest_region`).

LiDAR mount as designed (`NOMINAL_T_C_L`)
-----------------------------------------
{C} is the probe tip with z_C along the probe (into the patient). The C1 sits on the holder
12 cm behind the tip and 7.5 cm off the probe axis along +y_C. Its scan plane is parallel to
the x_C-z_C plane (z_L = +y_C), so the probe itself never crosses the beam; -x_L = +z_C, so
the sector theta in [135, 225] deg is centred on the probe's viewing direction. In a sweep y_C
points to the head, so the scan line runs 7.5 cm ahead of the tip toward the head.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core import kinematics as kin
from echogui.core.geometry import SECTOR_DEG, invert_T, make_T, parse_axis

# ---------------------------------------------------------------------------------------
# mount and tool as designed

# Columns: x_L = -z_C, y_L = -x_C, z_L = +y_C (right-handed: x_L x y_L = z_L).
NOMINAL_R_C_L = np.array([[0.0, -1.0, 0.0],
                          [0.0, 0.0, 1.0],
                          [-1.0, 0.0, 0.0]])
NOMINAL_t_C_L = np.array([0.0, 0.075, -0.120])
NOMINAL_T_C_L = make_T(NOMINAL_R_C_L, NOMINAL_t_C_L)

# Probe holder + Clarius C3: the tip sits 0.20 m along the flange z axis.
NOMINAL_T_F_C = kin.tcp_transform(kin.DEFAULT_TCP_OFFSET_M)

# The sweep speed: the one default that the app's settings (gui.settings) and the planner
# share. 50 mm/s because the C1 turns at 10 Hz, so successive scan lines lie 5 mm apart along
# the head axis: the same order as the spacing of the samples along a line (0.72 deg a
# sample, 3.8 mm at the ~0.3 m range of a sweep) and as preprocessing's 4 mm voxel, so the
# cloud is about isotropic at the resolution the estimate works at. The probe moves 1.25 mm
# while the 90 deg sector passes (25 ms), and every sample is placed with the robot pose at
# its own time stamp, so nothing is smeared. It is the speed the accuracy benchmark
# (benchmarks/accuracy.py, through devices.sim.capture) and the end-to-end test measure the
# estimate at. Slower sweeps only add points that the voxel filter removes again (20 mm/s:
# 2 mm lines, 44 s of sweeping for the two sweeps instead of 18 s).
DEFAULT_SWEEP_SPEED_M_S = 0.05


# ---------------------------------------------------------------------------------------
# work-cell layout


def _translation(x, y, z) -> np.ndarray:
    return make_T(np.eye(3), [x, y, z])


@dataclass(frozen=True)
class WorkcellLayout:
    """Where things are in {B}, as the robot knows them before a scan (see module docstring)."""

    T_B_bed: np.ndarray = field(default_factory=lambda: _translation(-0.50, -0.32, -0.20))
    bed_size_m: tuple = (0.90, 2.00)                     # width (x), length (y)
    floor_z_m: float = -0.75
    board_T_B: np.ndarray = field(default_factory=lambda: _translation(0.45, 0.0, -0.15))
    board_size_m: tuple = (0.60, 0.90)                   # along board x, board y
    board_thickness_m: float = 0.012
    # chest envelope in {P}: from the shoulder marker, for an adult lying at the marker
    chest_y_range_m: tuple = (0.32, 0.66)
    chest_half_width_m: float = 0.20
    chest_max_height_m: float = 0.30
    shoulder_marker_y_m: float = 0.70

    def to_json(self) -> dict:
        return {
            "T_B_bed": self.T_B_bed.tolist(), "bed_size_m": list(self.bed_size_m),
            "floor_z_m": self.floor_z_m, "board_T_B": self.board_T_B.tolist(),
            "board_size_m": list(self.board_size_m), "board_thickness_m": self.board_thickness_m,
            "chest_y_range_m": list(self.chest_y_range_m),
            "chest_half_width_m": self.chest_half_width_m,
            "chest_max_height_m": self.chest_max_height_m,
            "shoulder_marker_y_m": self.shoulder_marker_y_m,
        }

    def safety_hints(self, clearance_m: float = 0.03) -> dict:
        """Keyword arguments for `devices.safety.SafetyConfig` that fit this work cell: the
        TCP box covers the board and the bed's chest half (not the base column), the head
        plane is the shoulder marker, the bed plane is the mattress top and the body box is
        the chest envelope. (SafetyConfig's own defaults describe another cell.)"""
        R = self.T_B_bed[:3, :3]
        if not np.allclose(R, np.eye(3), atol=1e-9):
            raise ValueError("safety hints assume the bed axes are {B}'s (no bed rotation)")
        bed = self.T_B_bed[:3, 3]
        bw, bl = self.board_size_m
        b = self.board_T_B[:3, 3]
        bh = 0.5 * max(bw, bl)
        y0, y1 = self.chest_y_range_m
        lo = np.minimum([bed[0] - self.bed_size_m[0] / 2, bed[1] + y0 - 0.45, bed[2]],
                        [b[0] - bh, b[1] - bh, b[2]])
        hi = np.maximum([bed[0] + self.bed_size_m[0] / 2, bed[1] + self.shoulder_marker_y_m, bed[2] + 0.9],
                        [b[0] + bh, b[1] + bh, b[2] + 0.9])
        return {
            "workspace_min_m": tuple(float(v) for v in lo),
            "workspace_max_m": tuple(float(v) for v in hi),
            "head_plane_point_m": (float(bed[0]), float(bed[1] + self.shoulder_marker_y_m), float(bed[2])),
            "head_plane_normal": (0.0, 1.0, 0.0),
            "bed_top_z_m": float(bed[2]),
            "min_clearance_m": float(clearance_m),
            "body_box_min_m": (float(bed[0] - self.chest_half_width_m), float(bed[1] + y0 - 0.3), float(bed[2])),
            "body_box_max_m": (float(bed[0] + self.chest_half_width_m), float(bed[1] + y1), float(bed[2] + self.chest_max_height_m)),
        }

    @classmethod
    def from_json(cls, d: dict) -> "WorkcellLayout":
        kw = dict(d)
        for k in ("T_B_bed", "board_T_B"):
            if k in kw:
                kw[k] = np.asarray(kw[k], dtype=float)
        for k in ("bed_size_m", "board_size_m", "chest_y_range_m"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)


DEFAULT_LAYOUT = WorkcellLayout()


@dataclass(frozen=True)
class ChestRegion:
    """The chest envelope in {B}: `center_B` is on the midline, halfway along the chest, at the
    highest expected skin (so a clearance above it is a clearance above the whole chest)."""

    center_B: np.ndarray
    head_axis: np.ndarray
    anterior_axis: np.ndarray
    length_m: float       # clavicles to lower ribs, along the head axis
    half_width_m: float   # midline to flank

    @property
    def left_axis(self) -> np.ndarray:
        # patient's left = head x anterior for a supine patient (+y x +z = +x)
        return np.cross(self.head_axis, self.anterior_axis)


def chest_region(layout: WorkcellLayout = DEFAULT_LAYOUT) -> ChestRegion:
    """The nominal chest envelope in {B} from the bed placement (module docstring)."""
    y0, y1 = layout.chest_y_range_m
    c_P = np.array([0.0, 0.5 * (y0 + y1), layout.chest_max_height_m, 1.0])
    R = layout.T_B_bed[:3, :3]
    return ChestRegion(center_B=(layout.T_B_bed @ c_P)[:3], head_axis=R @ [0.0, 1.0, 0.0],
                       anterior_axis=R @ [0.0, 0.0, 1.0], length_m=y1 - y0,
                       half_width_m=layout.chest_half_width_m)


# ---------------------------------------------------------------------------------------
# sweeps


@dataclass(frozen=True)
class SweepPath:
    """One straight sweep of the TCP from T_start to T_end (both T_B_C) at speed_m_s."""

    T_start: np.ndarray
    T_end: np.ndarray
    speed_m_s: float
    tilt_deg: float = 0.0           # tool roll about the head axis
    lateral_offset_m: float = 0.0   # where the sector's centre ray meets the chest, from midline

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.T_end[:3, 3] - self.T_start[:3, 3]))


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def sweep_paths(chest, T_C_L: np.ndarray = NOMINAL_T_C_L, clearance_m: float = 0.10,
                length_m: float | None = None, head_axis="+y", anterior_axis="+z",
                lateral_offsets_m=(0.07, 0.10), tilts_deg=(12.0, -12.0), margin_m: float = 0.05,
                speed_m_s: float = DEFAULT_SWEEP_SPEED_M_S, end_shifts_m=None) -> list[SweepPath]:
    """The paper's two linear sweeps over the left chest.

    `chest` is a `ChestRegion` or a (3,) point in {B} (midline, middle of the chest, highest
    expected skin; then `length_m` is needed, default 0.35 m). Each sweep runs parallel to the
    head axis; the tool looks along -anterior, rolled by `tilts_deg[i]` about the head axis
    (positive rolls the view toward the patient's left flank), with its LiDAR scan plane
    across the body (z_L along the head axis). The sector's centre ray meets the chest-top
    level `lateral_offsets_m[i]` to the patient's left of the midline, and the probe tip stays
    `clearance_m` above the highest expected skin (the tip is the tool's lowest point).
    The scan plane travels from `margin_m` below the lower ribs to `margin_m` beyond the
    clavicles (the tip is offset from the scan plane by the mount, which is accounted for);
    `end_shifts_m`, one (start, end) pair per sweep, moves those ends along the head axis
    (+ towards the head), as an operator's hand-set sweeps start and stop.
    """
    if isinstance(chest, ChestRegion):
        center = np.asarray(chest.center_B, dtype=float)
        head = _unit(chest.head_axis)
        ant = _unit(chest.anterior_axis)
        length = chest.length_m if length_m is None else float(length_m)
    else:
        center = np.asarray(chest, dtype=float).reshape(3)
        head = parse_axis(head_axis) if isinstance(head_axis, str) else _unit(head_axis)
        ant = parse_axis(anterior_axis) if isinstance(anterior_axis, str) else _unit(anterior_axis)
        length = 0.35 if length_m is None else float(length_m)
    if abs(head @ ant) > 1e-6:
        raise ValueError("head and anterior axes must be perpendicular")
    if len(lateral_offsets_m) != len(tilts_deg):
        raise ValueError("one lateral offset per tilt")
    shifts = [(0.0, 0.0)] * len(tilts_deg) if end_shifts_m is None else [tuple(map(float, e)) for e in end_shifts_m]
    if len(shifts) != len(tilts_deg) or any(len(e) != 2 for e in shifts):
        raise ValueError("one (start, end) shift pair per sweep")
    left = np.cross(head, ant)
    R_C_L = T_C_L[:3, :3]
    t_C_L = T_C_L[:3, 3]
    paths = []
    for offset, tilt, (shift0, shift1) in zip(lateral_offsets_m, tilts_deg, shifts):
        # LiDAR orientation: x_L = +anterior (so -x_L, the sector centre, looks into the body),
        # z_L = head axis; then roll about the head axis. A positive roll turns -x_L toward
        # +left, i.e. the view reaches round the left flank.
        R_B_L0 = np.stack([ant, np.cross(head, ant), head], axis=1)
        R_roll = Rotation.from_rotvec(np.radians(-tilt) * head).as_matrix()
        R_B_L = R_roll @ R_B_L0
        R_B_C = R_B_L @ R_C_L.T
        view = -R_B_L[:, 0]
        # Tip height: clearance above the chest top; lateral: the centre ray through the target.
        lidar_off = R_B_C @ t_C_L
        tip_h = clearance_m  # relative to the chest-top level, along anterior
        lidar_h = tip_h + lidar_off @ ant
        s = lidar_h / -(view @ ant)                     # ray length down to chest-top level
        lidar_lat_at_target = offset - s * (view @ left)
        tip_lat = lidar_lat_at_target - lidar_off @ left
        # Along the head axis the scan plane sits at the LiDAR's position (z_L = head).
        plane_from_tip = lidar_off @ head
        y_lo = -0.5 * length - margin_m - plane_from_tip + shift0
        y_hi = 0.5 * length + margin_m - plane_from_tip + shift1
        if y_hi - y_lo < 0.05:
            raise ValueError(f"sweep shorter than 5 cm after the end shifts ({y_hi - y_lo:.3f} m)")
        base = center + ant * tip_h + left * tip_lat
        p0 = base + head * y_lo
        p1 = base + head * y_hi
        paths.append(SweepPath(make_T(R_B_C, p0), make_T(R_B_C, p1), float(speed_m_s),
                               float(tilt), float(offset)))
    return paths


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
