"""First look: before a first examination, one fast high pass along the bed (core.first_look's
`look_path`, through the gate like every motion), the chest found on what it saw, and the two
sweeps planned over it (`plan_sweeps(chest=...)`). Nothing plausible found: no chest, and the
message says why; the caller plans the default sweeps over the layout's envelope."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from echogui.core import first_look as fl
from echogui.core.errors import InputError
from echogui.core.reconstruction import ReconstructionParams, reconstruct
from echogui.core.session import Session
from echogui.devices.acquisition import AcquisitionParams
from echogui.devices.capture import sweep_capture
from echogui.devices.motion import planned_duration
from echogui.workflow.connect import DeviceSet
from echogui.workflow.control import Progress, StopToken, no_progress
from echogui.workflow.move import clear_of_the_body
from echogui.workflow.sweeps import FoundChest, PlannedSweeps, gate_paths

DEFAULT_SWEEPS = "the default sweeps over the bed's chest envelope"
_LOOK = ReconstructionParams(max_gap_fraction=1.0)


def look_params(params: AcquisitionParams = AcquisitionParams()) -> AcquisitionParams:
    """The acquisition parameters of the pass: its ramps at core.first_look.LOOK_ACC_M_S2."""
    return dataclasses.replace(params, sweep_acc_m_s2=fl.LOOK_ACC_M_S2)


def plan_first_look(devices: DeviceSet, T_C_L: np.ndarray, params: AcquisitionParams = AcquisitionParams()
                    ) -> PlannedSweeps:
    """The pass with the gate's verdict (draw it with `workflow.preview.preview_sweeps(devices,
    plan, look_params(params))`: the transfer to it included)."""
    path = fl.look_path(devices.layout, np.asarray(T_C_L, float))
    return gate_paths(devices, [path], look_params(params))


@dataclass
class FirstLook:
    chest: FoundChest | None  # None: nothing plausible; plan the default sweeps
    message: str  # what the operator reads
    points_B: np.ndarray  # what the pass saw, in {B}
    robot_s: float  # the transfer to the pass and the pass, as measured (wall time of the motion)
    pass_s: float  # the pass alone, as planned
    record: dict  # what the session keeps (first_look.json)

    @property
    def found(self) -> bool:
        return self.chest is not None


def found_text(chest: FoundChest | None, why: str = "") -> str:
    if chest is None:
        return f"The first look found nothing plausible ({why}): {DEFAULT_SWEEPS}."
    return f"Sweeps over the {chest.summary()}."


def run_first_look(devices: DeviceSet, session: Session | None, plan: PlannedSweeps, T_C_L: np.ndarray, *,
                   params: AcquisitionParams = AcquisitionParams(), retreat: bool = False,
                   surface_points: np.ndarray | None = None, progress: Progress = no_progress,
                   stop: StopToken | None = None) -> FirstLook:
    """The pass (after a retreat from near the body if the operator confirmed it), then the
    chest on what it saw, both saved in `session` (first_look.npz, first_look.json). A motion
    or device fault raises as the sweeps' do; a pass that saw nothing plausible returns
    `chest=None` with the reason."""
    clear_of_the_body(devices, surface_points, params=params, allow_retreat=retreat, progress=progress, stop=stop)
    p = look_params(params)
    t0 = time.monotonic()
    arrays, _complete = sweep_capture(devices.robot, devices.lidar, devices.envelope, plan.paths, None,
                                      lambda stage, f: progress(f"first look: {stage}", f), stop, params=p)
    robot_s = time.monotonic() - t0
    progress("first look: finding the chest", 1.0)
    pass_s = float(sum(planned_duration(m) for m in plan.approved if m is not None))
    record = {"robot_s": round(robot_s, 2), "pass_planned_s": round(pass_s, 2),
              "pass": {"T_start": np.asarray(plan.paths[0].T_start).tolist(),
                       "T_end": np.asarray(plan.paths[0].T_end).tolist(), "speed_m_s": plan.paths[0].speed_m_s}}
    chest, why, points = None, "", np.empty((0, 3))
    try:
        # the trunk's extent needs no exactness: samples in a gap of the robot stream (a loaded
        # host) are dropped, never the look (too few left: chest_from_look says so)
        points = np.asarray(reconstruct(arrays, np.asarray(T_C_L, float), _LOOK).points)
        seen = fl.seen_range_P(points, devices.layout)
        record["seen_P_m"] = list(seen)
        region, info = fl.chest_from_look(points, devices.layout, T_C_L, seen_P_m=seen)
        chest = FoundChest(region, info)
    except (fl.FirstLookError, InputError) as exc:  # InputError: the pass' robot stream has gaps
        why = str(exc)
    record.update(found=chest is not None, reason=why, points=int(len(points)),
                  **({} if chest is None else {"chest": chest.info, "center_B": chest.region.center_B.tolist(),
                                               "length_m": chest.region.length_m}))
    if session is not None:
        session.save_first_look(arrays, record)
        session.log_event("first look", found=record["found"], reason=why, robot_s=record["robot_s"])
    return FirstLook(chest, found_text(chest, why), points, robot_s, pass_s, record)
