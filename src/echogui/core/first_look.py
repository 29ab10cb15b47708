"""A quick first look before a first examination: one fast, high pass along the bed, and the
chest's extent along the head axis found on what it saw, for the two sweeps' start and end.

The layout's chest envelope (`planning.chest_region`) is where the chest of an adult lying at
the shoulder marker is; a patient lying 15 cm toward the head or the feet has part of the chest
outside it. Before anything of this patient is known, the first look finds the trunk:

- the pass (`look_path`): the LiDAR's scan plane across the body as in a sweep, the sector
  centred on the bed's midline, the tool pitched `LOOK_PITCH_DEG` toward the head so that the
  scan line runs ahead of the probe tip (the gate's head plane stops the tip, not what the
  LiDAR sees), high above the chest envelope (`LOOK_CLEARANCE_M`) so that the sector spans
  the bed's width, at the gate's TCP ceiling (`LOOK_SPEED_M_S`: scan lines 25 mm apart).
- the trunk (`chest_from_look`): the points over the bed, a height map of 3 cm cells (wider
  than the lines' spacing), and `core.registration.torso.find_torso`'s trunk: its wide rows
  end toward the head where the shoulders give way to the neck (the longest run of wide rows:
  a head on a pillow beyond the neck is not the trunk). The sternoclavicular joints
  lie `SHOULDER_TO_CLAVICLE_M` below that end, the xiphisternal junction `STERNUM_M` below
  them (medians on the population's tune family; `benchmarks/sweep_coverage.py
  --calibrate-first-look`), each with a margin that covers the spread seen there. From those
  two levels `planning.chest_from_body` makes the chest the sweeps cover, as for a previous
  examination (8 cm below the xiphoid to 3 cm above the clavicles), within what the gate lets
  a sweep reach toward the head (`head_limit`).

Anything implausible (no trunk, a trunk too narrow, too low, too high or too short, a trunk's
head end at the end of the pass) raises `FirstLookError` with the reason: the caller then
plans the default sweeps and says why.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core import planning
from echogui.core.geometry import make_T
from echogui.core.registration.torso import TorsoError, find_torso

LOOK_SPEED_M_S = 0.25        # the gate's TCP ceiling (devices.safety.SafetyConfig.max_tcp_speed_m_s)
LOOK_ACC_M_S2 = 1.0          # under the gate's 1.2 m/s^2
LOOK_CLEARANCE_M = 0.20      # tip above the chest envelope's top: the sector spans the bed
LOOK_PITCH_DEG = 20.0        # the scan plane leans toward the head
LOOK_RANGE_P_M = (0.25, 0.98)  # where the scan line runs along the bed, {P} y (clipped by the gate)
LOOK_CELL_M = 0.03           # the height map's cell: wider than the 25 mm between lines

# The levels below the trunk's head end. Measured on the tune family (10 bodies x 4 trials, the
# pass simulated on each; `benchmarks/sweep_coverage.py --calibrate-first-look --population tune`):
# trunk head end - the higher sternoclavicular joint median 47 mm (5th-95th percentile -3..64,
# extremes -20..93 mm), sternoclavicular joint - xiphisternal junction median 149 mm (135..160).
# The margin covers the 5th-95th percentile of the first: the sweeps' ends sit 40 mm beyond
# the planned 8 cm below the xiphoid and 3 cm above the clavicles.
SHOULDER_TO_CLAVICLE_M = 0.047
STERNUM_M = 0.149
LEVEL_MARGIN_M = 0.04


class FirstLookError(ValueError):
    """The first look found nothing plausible; the message says what."""


def _axes(layout: planning.WorkcellLayout):
    R = layout.T_B_bed[:3, :3]
    head, ant = R @ [0.0, 1.0, 0.0], R @ [0.0, 0.0, 1.0]
    return head, ant, np.cross(head, ant)


def head_limit(layout: planning.WorkcellLayout, T_C_L: np.ndarray = planning.NOMINAL_T_C_L,
               margin_m: float = 0.005) -> float:
    """How far toward the head (from the nominal chest centre, along the head axis) a chest's
    head end may be for the sweeps' tips to stay `margin_m` inside the gate's head plane: the
    sweeps over the nominal envelope, moved until their head-end tips reach it."""
    nominal = planning.chest_region(layout)
    head, _ant, _left = _axes(layout)
    paths = planning.sweep_paths(nominal, np.asarray(T_C_L, float))
    tip = max(float(np.asarray(T)[:3, 3] @ head) for p in paths for T in (p.T_start, p.T_end))
    plane = float((layout.T_B_bed @ [0.0, layout.shoulder_marker_y_m, 0.0, 1.0])[:3] @ head) - margin_m
    return 0.5 * nominal.length_m + (plane - tip)


def look_path(layout: planning.WorkcellLayout = planning.DEFAULT_LAYOUT,
              T_C_L: np.ndarray = planning.NOMINAL_T_C_L, *, clearance_m: float = LOOK_CLEARANCE_M,
              pitch_deg: float = LOOK_PITCH_DEG, speed_m_s: float = LOOK_SPEED_M_S,
              range_P_m: tuple = LOOK_RANGE_P_M, margin_m: float = 0.01) -> planning.SweepPath:
    """The first look's pass: a straight TCP line along the bed's midline whose LiDAR scan line
    (its centre ray, at the chest envelope's top) runs over `range_P_m` of the bed, the head end
    cut `margin_m` before the gate's head plane stops the tip."""
    head, ant, left = _axes(layout)
    T_C_L = np.asarray(T_C_L, float)
    R_B_L0 = np.stack([ant, left, head], axis=1)   # x_L up (the sector looks down), z_L along the bed
    R_B_L = Rotation.from_rotvec(np.radians(pitch_deg) * left).as_matrix() @ R_B_L0
    R_B_C = R_B_L @ T_C_L[:3, :3].T
    view = -R_B_L[:, 0]
    top = layout.T_B_bed[:3, 3] + ant * layout.chest_max_height_m   # bed midline, chest-top level
    off = R_B_C @ T_C_L[:3, 3]                                     # tip -> LiDAR
    s = (clearance_m + off @ ant) / -(view @ ant)                  # LiDAR -> chest-top level
    ahead = off @ head + s * (view @ head)                        # scan line ahead of the tip
    lateral = -(off @ left + s * (view @ left))
    y0 = float(layout.T_B_bed[:3, 3] @ head)
    plane = y0 + layout.shoulder_marker_y_m - margin_m
    lo = y0 + range_P_m[0] - ahead
    hi = min(y0 + range_P_m[1] - ahead, plane)
    if hi - lo < 0.2:
        raise ValueError(f"the first look's pass would be {1000 * (hi - lo):.0f} mm long")
    base = top - head * float(top @ head) + ant * clearance_m + left * lateral
    T0, T1 = make_T(R_B_C, base + head * lo), make_T(R_B_C, base + head * hi)
    return planning.SweepPath(T0, T1, float(speed_m_s), 0.0, 0.0)


def _in_bed(points_B: np.ndarray, layout: planning.WorkcellLayout) -> np.ndarray:
    """The points over the bed's footprint, between just under the mattress top and 0.6 m above it."""
    p = np.asarray(points_B, float)
    d = (p - layout.T_B_bed[:3, 3]) @ layout.T_B_bed[:3, :3]
    w, ln = layout.bed_size_m
    keep = (np.abs(d[:, 0]) <= 0.5 * w) & (np.abs(d[:, 1]) <= 0.5 * ln) & (d[:, 2] > -0.06) & (d[:, 2] < 0.6)
    return p[keep]


def chest_from_look(points_B: np.ndarray, layout: planning.WorkcellLayout = planning.DEFAULT_LAYOUT,
                    T_C_L: np.ndarray = planning.NOMINAL_T_C_L, *, seen_P_m: tuple | None = None,
                    shoulder_to_clavicle_m: float = SHOULDER_TO_CLAVICLE_M, sternum_m: float = STERNUM_M,
                    margin_m: float = LEVEL_MARGIN_M) -> tuple[planning.ChestRegion, dict]:
    """The chest to sweep from the first look's points in {B} (`planning.chest_from_body`'s
    region and info, + 'trunk_head_end_P_m', 'clavicle_P_m', 'xiphoid_P_m', 'trunk_width_m',
    'trunk_top_m' (bed frame y and heights), 'from': ['first look', ...]). `seen_P_m`: the bed
    frame y range the pass's scan lines covered (a trunk reaching its head end is refused).
    Raises FirstLookError when what was seen is not a plausible trunk."""
    head, ant, _left = _axes(layout)
    pts = _in_bed(points_B, layout)
    if len(pts) < 500:
        raise FirstLookError(f"only {len(pts)} returns over the bed: is the LiDAR scanning and the bed in view?")
    bed_z = float(layout.T_B_bed[:3, 3] @ ant)
    try:
        frame = find_torso(pts, head, ant, bed_plane=(*ant, -bed_z), cell_m=LOOK_CELL_M, contiguous=True)
    except TorsoError as exc:
        raise FirstLookError(f"no trunk on the bed ({exc})") from None
    y0 = float(layout.T_B_bed[:3, 3] @ head)
    lo_P, hi_P = frame.head_range_m[0] - y0, frame.head_range_m[1] - y0
    info = {"trunk_head_end_P_m": hi_P, "trunk_foot_end_P_m": lo_P, "trunk_width_m": frame.width_m,
            "trunk_top_m": frame.top_m}
    if not 0.08 <= frame.top_m <= 0.45:
        raise FirstLookError(f"the highest body found stands {100 * frame.top_m:.0f} cm above the bed, not a chest "
                             "(8-45 cm)")
    if not 0.20 <= frame.width_m <= 0.75:
        raise FirstLookError(f"the trunk found is {100 * frame.width_m:.0f} cm wide, not an adult's (20-75 cm)")
    if hi_P - lo_P < 0.15:
        raise FirstLookError(f"the trunk found is {100 * (hi_P - lo_P):.0f} cm long, not an adult's (at least 15 cm)")
    if seen_P_m is not None and hi_P > seen_P_m[1] - 2 * LOOK_CELL_M:
        raise FirstLookError(f"the trunk reaches the head end of what the first look saw (y {100 * hi_P:.0f} cm on "
                             "the bed): the patient lies beyond where the sweeps can reach")
    clavicle = hi_P - shoulder_to_clavicle_m
    xiphoid = clavicle - sternum_m
    at = lambda y: layout.T_B_bed[:3, 3] + head * y   # noqa: E731 - a point on the bed's midline at y
    landmarks = {"xiphisternal_junction": at(xiphoid), "sternoclavicular_joint_left": at(clavicle)}
    nominal = planning.chest_region(layout)
    try:
        region, found = planning.chest_from_body(
            nominal, landmarks, pts, below_xiphoid_m=planning.CHEST_BELOW_XIPHOID_M + margin_m,
            above_clavicle_m=planning.CHEST_ABOVE_CLAVICLE_M + margin_m, max_shift_m=0.25,
            head_limit_m=head_limit(layout, T_C_L))
    except ValueError as exc:
        raise FirstLookError(str(exc)) from None
    found.update(info, clavicle_P_m=clavicle, xiphoid_P_m=xiphoid, **{"from": ["first look"] + found["from"]})
    return region, found


def seen_range_P(points_B: np.ndarray, layout: planning.WorkcellLayout = planning.DEFAULT_LAYOUT) -> tuple:
    """The bed frame y range a look's points over the bed span (2nd to 98th percentile)."""
    pts = _in_bed(points_B, layout)
    if not len(pts):
        return (0.0, 0.0)
    y = (pts - layout.T_B_bed[:3, 3]) @ layout.T_B_bed[:3, :3][:, 1]
    return float(np.percentile(y, 2)), float(np.percentile(y, 98))
