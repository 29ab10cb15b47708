"""Sweeps: plan the two linear sweeps and have the gate judge them, capture them (saved as they
happen, live points on the way), reconstruct the raw cloud from what was saved."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from echogui.core import planning
from echogui.core.reconstruction import RawCloud, ReconstructionParams, reconstruct
from echogui.core.session import Session
from echogui.core.sweep_capture import SweepCapture
from echogui.devices.acquisition import AcquisitionError, AcquisitionParams
from echogui.devices.capture import sweep_capture
from echogui.devices.interfaces import Robot
from echogui.devices.lidar.samples import SampleBlock
from echogui.devices.safety import ApprovedMotion, SafetyViolation
from echogui.workflow.connect import DeviceSet
from echogui.workflow.control import Progress, StopToken, no_progress
from echogui.workflow.move import clear_of_the_body

log = logging.getLogger(__name__)


@dataclass
class PlannedSweeps:
    paths: list[planning.SweepPath]
    verdicts: list[tuple[bool, list[str]]]  # (approved, the gate's reasons if not) per path
    approved: list[ApprovedMotion | None]

    @property
    def all_approved(self) -> bool:
        return all(ok for ok, _ in self.verdicts)


@dataclass
class SweepRun:
    cloud: RawCloud
    complete: bool  # False: stopped early, the partial capture was kept
    sweeps: SweepCapture  # as saved in the session
    message: str = ""  # why it stopped early


def plan_sweeps(devices: DeviceSet, T_C_L: np.ndarray, *, clearance_m: float, speed_m_s: float,
                params: AcquisitionParams = AcquisitionParams()) -> PlannedSweeps:
    """The two sweeps over the left chest at `clearance_m`, each with the gate's verdict."""
    region = planning.chest_region(devices.layout)
    paths = planning.sweep_paths(region, np.asarray(T_C_L), clearance_m=clearance_m, speed_m_s=speed_m_s)
    verdicts, approved = [], []
    for p in paths:
        try:
            m = devices.envelope.approve_linear(p.T_start, p.T_end, p.speed_m_s, params.sweep_acc_m_s2)
        except SafetyViolation as exc:
            verdicts.append((False, list(exc.reasons)))
            approved.append(None)
        else:
            verdicts.append((True, []))
            approved.append(m)
    return PlannedSweeps(list(paths), verdicts, approved)


def live_points(block: SampleBlock, robot: Robot, T_C_L: np.ndarray) -> np.ndarray:
    """A LiDAR block mapped into {B} for display, by core.reconstruction with the robot's poses
    around it (the reconstruction proper is made from the saved capture afterwards). Before
    the robot has streamed two poses around the block, its current pose stands for all."""
    t = np.asarray(block.t, float)
    if not len(t):
        return np.empty((0, 3))
    t_s, T_s = robot.history.window(t.min() - 0.05, t.max() + 0.05)
    if len(t_s) < 2:
        t_s = np.array([t.min() - 1.0, t.max() + 1.0])
        T_s = np.repeat(np.asarray(robot.state().T_B_C, float)[None], 2, axis=0)
    capture = SweepCapture(robot_t=np.asarray(t_s, float), robot_tcp_poses=np.asarray(T_s, float), lidar_t=t,
                           angle_deg=block.angle_deg, range_m=block.range_m, quality=block.quality,
                           sweep_index=np.zeros(len(t), np.int8))
    return reconstruct(capture, np.asarray(T_C_L, float)).points


def run_sweeps(devices: DeviceSet, session: Session, paths: list[planning.SweepPath], T_C_L: np.ndarray, *,
               params: AcquisitionParams = AcquisitionParams(), on_points: Callable[[np.ndarray], None] | None = None,
               live_hz: float = 10.0, retreat: bool = False, surface_points: np.ndarray | None = None,
               progress: Progress = no_progress, stop: StopToken | None = None) -> SweepRun:
    """Retreat from near the body first if the operator confirmed it (`retreat`, with the
    scanned surface to check it against), then the sweeps, then the reconstruction from the
    saved capture. `on_points(points_B)` gets the live points at most `live_hz` times a second.
    A sweep stopped early (STOP, a fault) keeps and reconstructs what was captured."""
    clear_of_the_body(devices, surface_points, params=params, allow_retreat=retreat, progress=progress, stop=stop)
    pending: list[SampleBlock] = []
    last = [0.0]

    def flush():
        pts = [live_points(b, devices.robot, T_C_L) for b in pending]
        pending.clear()
        pts = [p for p in pts if len(p)]
        if pts and on_points is not None:
            on_points(np.vstack(pts))

    def on_samples(block, _sweep_index):
        # Blocks arrive at LiDAR rate; a view wants at most ~10 updates a second.
        pending.append(block)
        now = time.monotonic()
        if now - last[0] >= 1.0 / live_hz:
            last[0] = now
            flush()

    message = ""
    try:
        _arrays, complete = sweep_capture(devices.robot, devices.lidar, devices.envelope, paths, session, progress,
                                          stop, on_samples, params=params)
    except AcquisitionError as exc:
        # Abort, STOP, LiDAR unplugged, protective stop: keep what was captured, if anything.
        if not exc.partial:
            raise
        complete, message = False, str(exc)
        log.warning("sweeps ended early, keeping the partial capture: %s", message)
    flush()
    progress("reconstructing", 1.0)
    # Captured data is on disk before anything is computed from it (architecture rule).
    sweeps = session.load_sweeps()
    cloud = reconstruct(sweeps, np.asarray(T_C_L), ReconstructionParams())
    return SweepRun(cloud, bool(complete), sweeps, message)
