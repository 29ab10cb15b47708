"""A whole examination, headless: connect, calibrate, sweep, estimate, move to the pre-contact
pose — the wizard's steps in its order, through the same functions, recorded into the same
`Examination` model and session folder (`echogui exam`; the GUI opens the folder offline).

Where the wizard asks the operator, this decides by rule: a calibration is accepted when its
pose set was not degenerate; the sweeps run only when the gate approved both; the robot moves
only to a converged estimate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from echogui.core.calibration import CalibrationResult
from echogui.core.planning import DEFAULT_SWEEP_SPEED_M_S
from echogui.core.session import Session
from echogui.devices.acquisition import AcquisitionParams
from echogui.devices.profile import DeviceProfile
from echogui.workflow.calibrate import calibrate
from echogui.workflow.child_process import run_in_child
from echogui.workflow.connect import DeviceSet, connect
from echogui.workflow.control import Progress, StopToken, no_progress, raise_if_stopped
from echogui.workflow.estimate import estimate_params, run_estimate
from echogui.workflow.examination import Examination
from echogui.workflow.move import move_to_pose, precontact_pose
from echogui.workflow.sweeps import plan_sweeps, run_sweeps


class ExamFailed(RuntimeError):
    """A step could not be completed; `step` names it. What was recorded stays in the session."""

    def __init__(self, step: str, message: str):
        super().__init__(f"{step}: {message}")
        self.step = step


@dataclass(frozen=True)
class ExamOptions:
    """The operator's choices (the GUI's settings hold the same, in mm for display)."""

    profile: DeviceProfile = field(default_factory=DeviceProfile)
    acquisition: AcquisitionParams = field(default_factory=AcquisitionParams)
    calibration: CalibrationResult | None = None  # reuse this one instead of calibrating
    n_poses: int = 20
    clearance_m: float = 0.10  # d_safe between the LiDAR sweep and the body
    sweep_speed_m_s: float = DEFAULT_SWEEP_SPEED_M_S
    template: str = "auto"
    head_axis: str = "+y"
    anterior_axis: str = "+z"
    standoff_m: float = 0.05  # pre-contact stand-off along the normal (core.probe_pose's default)
    move_speed_m_s: float = 0.05  # the final approach
    move: bool = True  # to the pre-contact pose when the estimate converged
    robot_stale_after_s: float | None = None  # None: the profile's default

    def estimate_choices(self) -> dict:
        """What the estimate was asked for, as the session records it with the pose."""
        return {"template": self.template, "head_axis": self.head_axis, "anterior_axis": self.anterior_axis,
                "standoff_m": self.standoff_m, "exclude_subject": self.profile.subject}


@dataclass
class ExamReport:
    session: Path
    calibration_rms_m: float
    points: int
    converged: bool
    moved: bool
    pose: dict
    timings_s: dict[str, float]


def run_exam(session: Session, options: ExamOptions = ExamOptions(), *, progress: Progress = no_progress,
             stop: StopToken | None = None) -> ExamReport:
    """Every step into `session` (new and empty), devices closed at the end whatever happens.
    Raises ExamFailed (the step and why), Stopped, or InputError."""
    exam = Examination()
    exam.start_session(session)
    timings: dict[str, float] = {}
    try:
        devices = _timed(timings, "connect", lambda: connect(options.profile, progress=progress, stop=stop,
                                                             robot_stale_after_s=options.robot_stale_after_s))
        try:
            _timed(timings, "calibrate", lambda: _calibrate(exam, devices, options, progress, stop))
            _timed(timings, "sweeps", lambda: _sweep(exam, devices, options, progress, stop))
            _timed(timings, "estimate", lambda: _estimate(exam, options, progress, stop))
            if exam.pose["converged"] and options.move:
                _timed(timings, "move", lambda: _move(exam, devices, options, progress, stop))
        finally:
            devices.close()
    finally:
        exam.detach_log()
    return ExamReport(session.path, float(exam.calibration.overall_rms_m), len(exam.raw_cloud.points),
                      bool(exam.pose["converged"]), exam.moved_to_precontact, exam.pose, timings)


def _timed(timings: dict, step: str, fn):
    t0 = time.perf_counter()
    try:
        return fn()
    finally:
        timings[step] = round(time.perf_counter() - t0, 2)


def _calibrate(exam: Examination, devices: DeviceSet, options: ExamOptions, progress: Progress,
               stop: StopToken | None) -> None:
    if options.calibration is not None:
        exam.set_calibration(options.calibration, "given")
        return
    run = calibrate(devices, exam.session, params=options.acquisition, n_poses=options.n_poses, progress=progress,
                    stop=stop)
    exam.set_calibration_capture(run.capture)
    if not run.result.degeneracy.get("ok", True):
        raise ExamFailed("calibrate", "the pose set was degenerate: " + "; ".join(run.result.degeneracy["findings"]))
    exam.set_calibration(run.result)


def _sweep(exam: Examination, devices: DeviceSet, options: ExamOptions, progress: Progress,
           stop: StopToken | None) -> None:
    T_C_L = exam.calibration.T_C_L
    plan = plan_sweeps(devices, T_C_L, clearance_m=options.clearance_m, speed_m_s=options.sweep_speed_m_s,
                       params=options.acquisition)
    if not plan.all_approved:
        refusals = [f"sweep {i + 1}: {'; '.join(r)}" for i, (ok, r) in enumerate(plan.verdicts) if not ok]
        raise ExamFailed("sweeps", "the safety gate refuses the plan: " + " | ".join(refusals))
    run = run_sweeps(devices, exam.session, plan.paths, T_C_L, params=options.acquisition, progress=progress,
                     stop=stop)
    exam.set_sweeps(run.sweeps, run.complete)
    exam.set_raw_cloud(run.cloud)
    raise_if_stopped(stop)
    if not run.complete:
        raise ExamFailed("sweeps", f"stopped early ({run.message}); the partial capture is kept in the session")


def _estimate(exam: Examination, options: ExamOptions, progress: Progress, stop: StopToken | None) -> None:
    choices = options.estimate_choices()
    params = estimate_params(**choices)
    step = partial(run_estimate, exam.raw_points, params)
    exam.set_estimate(run_in_child(step, progress=progress, stop=stop), params=choices)


def _move(exam: Examination, devices: DeviceSet, options: ExamOptions, progress: Progress,
          stop: StopToken | None) -> None:
    T = precontact_pose(exam.pose, options.standoff_m)
    arrived = move_to_pose(devices, T, speed_m_s=options.move_speed_m_s, surface_points=exam.surface_points(),
                           params=options.acquisition, progress=progress, stop=stop)
    exam.set_moved(arrived)
    raise_if_stopped(stop)
