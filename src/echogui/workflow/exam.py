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
from pathlib import Path

from echogui.core.calibration import CalibrationResult
from echogui.core.errors import InputError
from echogui.core.planning import BEDSIDE_SWEEP_SPEED_M_S
from echogui.core.session import Session
from echogui.devices.acquisition import AcquisitionError, AcquisitionParams
from echogui.devices.profile import DeviceProfile
from echogui.workflow.calibrate import calibrate
from echogui.workflow.connect import DeviceSet, connect
from echogui.workflow.control import Progress, StopToken, no_progress, raise_if_stopped
from echogui.workflow.estimate import estimate_params
from echogui.workflow.estimator_service import EstimatorService
from echogui.workflow.examination import Examination
from echogui.workflow.move import move_to_pose, precontact_pose
from echogui.workflow.first_look import DEFAULT_SWEEPS, plan_first_look, run_first_look
from echogui.workflow.sweeps import chest_from_session, plan_sweeps, run_sweeps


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
    n_poses: int | None = None  # None: the fast calibration; N: the fixed D-optimal set of N
    clearance_m: float = 0.10  # d_safe between the LiDAR sweep and the body
    sweep_speed_m_s: float = BEDSIDE_SWEEP_SPEED_M_S
    # a previous examination of this patient (its session folder): the sweeps cover the chest it
    # found (workflow.sweeps.chest_from_session) instead of the layout's envelope for any adult
    previous_session: Path | None = None
    # before a first examination: the first look's pass finds the chest (workflow.first_look);
    # a previous examination, when given, takes precedence
    first_look: bool = False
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
    # the estimator warms up (atlases, shape model) while the robot calibrates and sweeps
    estimator = EstimatorService().start()
    try:
        devices = _timed(timings, "connect", lambda: connect(options.profile, progress=progress, stop=stop,
                                                             robot_stale_after_s=options.robot_stale_after_s))
        try:
            _timed(timings, "calibrate", lambda: _calibrate(exam, devices, options, progress, stop))
            _timed(timings, "sweeps", lambda: _sweep(exam, devices, options, progress, stop))
            _timed(timings, "estimate", lambda: _estimate(exam, estimator, options, progress, stop))
            if exam.pose["converged"] and options.move:
                _timed(timings, "move", lambda: _move(exam, devices, options, progress, stop))
        finally:
            devices.close()
    finally:
        estimator.close()
        # the steps' wall times, for the examination report (`echogui session report`)
        exam.save("event", lambda s: s.log_event("examination steps", timings_s=dict(timings)))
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
    chest = None
    if options.previous_session is not None:
        try:
            chest = chest_from_session(options.previous_session, devices.layout)
        except (InputError, ValueError) as exc:  # the envelope then: never worse than without it
            progress(f"sweeps over the layout's chest envelope (the previous examination: {exc})", 0.0)
        else:
            progress(f"sweeps over the {chest.summary()}", 0.0)
            exam.session.log_event("sweeps over the chest of a previous examination", **chest.info)
    elif options.first_look:
        chest = _first_look(exam, devices, options, progress, stop)
    plan = plan_sweeps(devices, T_C_L, clearance_m=options.clearance_m, speed_m_s=options.sweep_speed_m_s,
                       params=options.acquisition, chest=chest)
    if not plan.all_approved:
        refusals = [f"sweep {i + 1}: {'; '.join(r)}" for i, (ok, r) in enumerate(plan.verdicts) if not ok]
        raise ExamFailed("sweeps", "the safety gate refuses the plan: " + " | ".join(refusals))
    run = run_sweeps(devices, exam.session, plan.paths, T_C_L, params=options.acquisition, chest=plan.chest,
                     progress=progress, stop=stop)
    exam.set_sweeps(run.sweeps, run.complete)
    exam.set_raw_cloud(run.cloud)
    raise_if_stopped(stop)
    if not run.complete:
        raise ExamFailed("sweeps", f"stopped early ({run.message}); the partial capture is kept in the session")


def _first_look(exam: Examination, devices: DeviceSet, options: ExamOptions, progress: Progress,
                stop: StopToken | None):
    """The first look's chest, or None (the default sweeps, said) when the gate refuses its pass
    or it finds nothing plausible; a device fault during the pass fails the step."""
    T_C_L = exam.calibration.T_C_L
    plan = plan_first_look(devices, T_C_L, options.acquisition)
    if not plan.all_approved:
        why = "; ".join(r for _ok, rs in plan.verdicts for r in rs)
        progress(f"no first look, the gate refuses its pass ({why}): {DEFAULT_SWEEPS}", 0.0)
        exam.session.log_event("first look refused by the gate", reasons=why)
        return None
    try:
        look = run_first_look(devices, exam.session, plan, T_C_L, params=options.acquisition, progress=progress,
                              stop=stop)
    except AcquisitionError as exc:
        raise ExamFailed("first look", str(exc)) from exc
    progress(look.message, 0.0)
    return look.chest


def _estimate(exam: Examination, estimator: EstimatorService, options: ExamOptions, progress: Progress,
              stop: StopToken | None) -> None:
    choices = options.estimate_choices()
    estimate_params(**choices)  # bad choices fail here, as InputError, before anything is sent
    exam.set_estimate(estimator.estimate(exam.raw_points, choices, progress=progress, stop=stop), params=choices)


def _move(exam: Examination, devices: DeviceSet, options: ExamOptions, progress: Progress,
          stop: StopToken | None) -> None:
    T = precontact_pose(exam.pose, options.standoff_m)
    arrived = move_to_pose(devices, T, speed_m_s=options.move_speed_m_s, surface_points=exam.surface_points(),
                           params=options.acquisition, progress=progress, stop=stop)
    exam.set_moved(arrived)
    raise_if_stopped(stop)
