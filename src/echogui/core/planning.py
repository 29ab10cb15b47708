"""Pose sets and paths shared by the real robot and the simulated world.

Everything here is pure geometry on the robot's prior knowledge: where the board and the bed
are (the work-cell layout), and the LiDAR mount as designed (the CAD value of T_C_L, which
calibration then refines). Nothing here reads a scan, except `chest_from_body`, which takes a
body an earlier examination found.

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
from echogui.core.geometry import make_T, parse_axis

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

# The bedside sweep speed: as fast as the line spacing the estimate needs allows. The C1 draws
# SCAN_HZ lines a second, so a speed v spaces them v / SCAN_HZ apart. Measured
# (11 shipped phantoms, one placement each, method 'ours', simulated sweeps): the probe-point
# error at 5 / 8 / 10 mm lines (50 / 80 / 100 mm/s) is median 5.0 / 3.6 / 5.1 mm, max 12.0 /
# 53.2 (one fit not converged) / 13.2 mm: 10 mm lines, twice the registration's 5 mm voxel,
# cost nothing measurable, and halve the 18 s of sweeping. DEFAULT_SWEEP_SPEED_M_S above stays
# the speed the accuracy benchmarks measure the estimate at.
SCAN_HZ = 10.0
BEDSIDE_LINE_SPACING_M = 0.010


def sweep_speed_for(line_spacing_m: float = BEDSIDE_LINE_SPACING_M, scan_hz: float = SCAN_HZ) -> float:
    """The sweep speed that spaces the LiDAR's scan lines `line_spacing_m` apart."""
    return float(line_spacing_m) * float(scan_hz)


BEDSIDE_SWEEP_SPEED_M_S = sweep_speed_for()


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


# What the chest of a body found on an earlier look spans along the head axis: the atlases'
# own chest crop (core.atlas.build_atlas: 8 cm below the xiphisternal junction to 3 cm above
# the sternoclavicular joints), the part of the body the registration compares. Measured
# (benchmarks/sweep_coverage.py, 11 phantoms, one placement each, 'ours' leave-one-out, 100
# mm/s, the chest found by a first simulated examination): e_par median / max 5.7 / 14.7 mm
# over the layout's envelope (2 x 440 mm swept), 4.5 / 14.3 mm over the found chest (median
# 735 mm swept: 1.4 s less sweeping); starting 12 cm below the xiphoid 4.6 / 13.4 mm (786 mm),
# 15 cm 4.9 / 10.9 mm (846 mm). Each patient's error moves by a few mm either way with the
# sweeps' placement (female_muscular 5.7 -> 9.0-10.2 mm at all three, male_thin 9.2 -> 1.9-
# 8.3): the registration's spread, no trend with the length.
CHEST_BELOW_XIPHOID_M = 0.08
CHEST_ABOVE_CLAVICLE_M = 0.03


def chest_from_body(nominal: ChestRegion, landmarks_B: dict | None = None, body_points_B: np.ndarray | None = None,
                    *, below_xiphoid_m: float = CHEST_BELOW_XIPHOID_M, above_clavicle_m: float = CHEST_ABOVE_CLAVICLE_M,
                    max_shift_m: float = 0.05, skin_margin_m: float = 0.01,
                    head_limit_m: float | None = None) -> tuple[ChestRegion, dict]:
    """The chest envelope for the sweeps from a body already seen (a previous examination's
    registered atlas, `landmarks_B`: 'xiphisternal_junction' and 'sternoclavicular_joint_left'/
    '_right' in {B}; its scan, `body_points_B`), instead of the layout's envelope for any adult.

    Along the head axis the chest runs from `below_xiphoid_m` below the xiphisternal junction
    to `above_clavicle_m` beyond the higher sternoclavicular joint, each end kept within
    `max_shift_m` of the nominal envelope's (a misregistered look cannot send the sweeps
    elsewhere), and the head end at most `head_limit_m` (along the head axis from the nominal
    centre: where the gate's head plane stops the sweeps, `core.first_look.head_limit`). The chest top stays the nominal one unless the body rises above it (the 99th
    percentile of the points over the chest's footprint + `skin_margin_m`): never lower, so
    each sweep's LiDAR footprint across the body is what the nominal plan gives. Returns the
    region and what was used ({'length_m', 'ends_m' (along the head axis from the nominal
    centre), 'top_raised_m', 'from'})."""
    head, ant, left = _unit(nominal.head_axis), _unit(nominal.anterior_axis), nominal.left_axis
    c0 = np.asarray(nominal.center_B, float)
    lo0, hi0 = -0.5 * nominal.length_m, 0.5 * nominal.length_m
    lo, hi, used = lo0, hi0, []
    if landmarks_B is not None:
        xs = np.asarray(landmarks_B["xiphisternal_junction"], float)
        sc = [np.asarray(landmarks_B[k], float) for k in ("sternoclavicular_joint_left", "sternoclavicular_joint_right")
              if k in landmarks_B]
        if not sc:
            raise ValueError("no sternoclavicular joint among the landmarks")
        lo = float((xs - c0) @ head - below_xiphoid_m)
        hi = float(max((p - c0) @ head for p in sc) + above_clavicle_m)
        if hi - lo < 0.10:
            raise ValueError(f"the chest found is {1000 * (hi - lo):.0f} mm long: not a chest")
        lo = float(np.clip(lo, lo0 - max_shift_m, lo0 + max_shift_m))
        hi = float(np.clip(hi, hi0 - max_shift_m, hi0 + max_shift_m))
        if head_limit_m is not None:
            hi = min(hi, float(head_limit_m))
        if hi - lo < 0.10:
            raise ValueError(f"the chest left inside the limits is {1000 * (hi - lo):.0f} mm long: not a chest")
        used.append("landmarks")
    raised = 0.0
    if body_points_B is not None and len(body_points_B):
        d = np.asarray(body_points_B, float) - c0
        a, h, lt = d @ ant, d @ head, d @ left
        over = (h >= lo) & (h <= hi) & (np.abs(lt) <= nominal.half_width_m)
        if np.count_nonzero(over) >= 100:
            raised = max(0.0, float(np.percentile(a[over], 99.0)) + skin_margin_m)
            used.append("body points")
    center = c0 + head * (0.5 * (lo + hi)) + ant * raised
    region = ChestRegion(center_B=center, head_axis=nominal.head_axis, anterior_axis=nominal.anterior_axis,
                         length_m=hi - lo, half_width_m=nominal.half_width_m)
    return region, {"length_m": hi - lo, "ends_m": [lo, hi], "top_raised_m": raised, "from": used}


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
