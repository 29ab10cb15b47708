"""How the two sweeps are aimed in a simulated capture: by the planner, or as an operator would.

`SweepSpec` holds what an operator sets by hand: where each sweep starts and ends, its lateral
offset from the midline, its tool tilt, the speed and the clearance. `aim='planner'` places
them as the app's planner does (core/planning.chest_region: the layout's chest envelope at the
bed marks, wherever the patient really lies); `aim='patient'` places them on the patient's own
chest, as an operator who looks at the patient aims: from the patient's midline, from
OPERATOR_BELOW_XIPHOID_M below the xiphisternal junction to OPERATOR_ABOVE_CLAVICLE_M beyond
the sternoclavicular joints, at the planner's height above the bed. Both go through
core/planning.sweep_paths (the same tool orientation, tip clearance and mount offsets as every
planned sweep); the sweeps run along the bed's long axis.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from echogui.core import planning
from echogui.core.geometry import transform_points

AIMS = ("planner", "patient")
OPERATOR_BELOW_XIPHOID_M = 0.15   # the lower ribs and a little of the abdomen
OPERATOR_ABOVE_CLAVICLE_M = 0.05


@dataclass(frozen=True)
class SweepSpec:
    aim: str = "planner"
    end_shifts_m: tuple = ((0.0, 0.0), (0.0, 0.0))   # per sweep (start, end), + towards the head
    lateral_offsets_m: tuple = (0.07, 0.10)           # sector centre from the midline, + left
    tilts_deg: tuple = (12.0, -12.0)                  # tool roll about the head axis, + to the left flank
    speed_m_s: float = planning.DEFAULT_SWEEP_SPEED_M_S
    clearance_m: float = 0.10                         # tip above the highest expected chest skin

    def __post_init__(self):
        object.__setattr__(self, "end_shifts_m", tuple(tuple(float(x) for x in e) for e in self.end_shifts_m))
        object.__setattr__(self, "lateral_offsets_m", tuple(float(x) for x in self.lateral_offsets_m))
        object.__setattr__(self, "tilts_deg", tuple(float(x) for x in self.tilts_deg))
        n = len(self.tilts_deg)
        if self.aim not in AIMS:
            raise ValueError(f"sweep aim must be one of {AIMS}, not {self.aim!r}")
        if n < 1 or len(self.lateral_offsets_m) != n or len(self.end_shifts_m) != n:
            raise ValueError("one lateral offset, tilt and (start, end) shift pair per sweep")
        if any(abs(t) > 30.0 for t in self.tilts_deg):
            raise ValueError(f"sweep tilts must be within +-30 deg, got {self.tilts_deg}")
        if any(abs(x) > 0.10 for e in self.end_shifts_m for x in e):
            raise ValueError(f"sweep end shifts must be within +-0.10 m, got {self.end_shifts_m}")
        if any(not -0.05 <= x <= 0.20 for x in self.lateral_offsets_m):
            raise ValueError(f"sweep lateral offsets must be in -0.05..0.20 m, got {self.lateral_offsets_m}")
        if not 0.005 <= self.speed_m_s <= 0.25:
            raise ValueError(f"sweep speed must be in 0.005..0.25 m/s, got {self.speed_m_s}")
        if not 0.02 <= self.clearance_m <= 0.40:
            raise ValueError(f"sweep clearance must be in 0.02..0.40 m, got {self.clearance_m}")

    def to_json(self) -> dict:
        d = asdict(self)
        d["end_shifts_m"] = [list(e) for e in self.end_shifts_m]
        return d

    @classmethod
    def from_json(cls, d: dict) -> "SweepSpec":
        try:
            return cls(**d)
        except TypeError as exc:
            raise ValueError(f"bad sweep spec: {exc}") from None


def operator_chest(landmarks_P: dict, T_B_P: np.ndarray, layout: planning.WorkcellLayout) -> tuple[np.ndarray, float]:
    """(chest point in {B}, length): the patient's midline halfway along the operator's
    sweep range, at the planner's chest-top height above the bed."""
    jn, xs = landmarks_P["jugular_notch"], landmarks_P["xiphisternal_junction"]
    sc = 0.5 * (landmarks_P["sternoclavicular_joint_left"] + landmarks_P["sternoclavicular_joint_right"])
    y0 = xs[1] - OPERATOR_BELOW_XIPHOID_M
    y1 = sc[1] + OPERATOR_ABOVE_CLAVICLE_M
    mid = 0.5 * (y0 + y1)
    # the midline through jugular notch and xiphoid, at the middle level
    s = (mid - xs[1]) / (jn[1] - xs[1]) if abs(jn[1] - xs[1]) > 1e-6 else 0.0
    x_mid = xs[0] + s * (jn[0] - xs[0])
    c_B = transform_points(T_B_P, np.array([[x_mid, mid, 0.0]]))[0]
    c_B[2] = layout.T_B_bed[2, 3] + layout.chest_max_height_m
    return c_B, float(y1 - y0)


def sweep_paths_for(spec: SweepSpec, layout: planning.WorkcellLayout, landmarks_P: dict | None = None,
                    T_B_P: np.ndarray | None = None, T_C_L: np.ndarray = planning.NOMINAL_T_C_L):
    """The sweeps of a spec through core/planning.sweep_paths."""
    kw = dict(clearance_m=spec.clearance_m, tilts_deg=spec.tilts_deg, lateral_offsets_m=spec.lateral_offsets_m,
              speed_m_s=spec.speed_m_s, end_shifts_m=spec.end_shifts_m)
    if spec.aim == "planner":
        return planning.sweep_paths(planning.chest_region(layout), T_C_L, **kw)
    if landmarks_P is None or T_B_P is None:
        raise ValueError("aim 'patient' needs the patient's landmarks")
    centre, length = operator_chest(landmarks_P, T_B_P, layout)
    R = layout.T_B_bed[:3, :3]
    return planning.sweep_paths(centre, T_C_L, length_m=length, head_axis=R @ [0.0, 1.0, 0.0],
                                anterior_axis=R @ [0.0, 0.0, 1.0], margin_m=0.0, **kw)
