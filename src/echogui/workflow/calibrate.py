"""Calibrate: plan the poses over the board, order the tour, check their diversity, capture at
each (every move gated), and solve for T_C_L; or check a stored calibration quickly
(`check_stored`) and reuse it when it passes."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from echogui.core import geometry
from echogui.core.calibration import (CalibrationParams, CalibrationResult, DiversityReport, calibrate as solve,
                                      check_pose_diversity)
from echogui.core.calibration_check import CalibrationCheck, CheckParams, check_calibration, check_poses
from echogui.core.calibration_planning import (CalibrationPlan, TransferModel, calibration_plan, calibration_poses,
                                               calibration_tour)
from echogui.core.calibration_schedule import CalibrationSchedule, ScheduleParams
from echogui.core.session import Session
from echogui.devices.acquisition import AcquisitionParams
from echogui.devices.capture import calibrate_capture
from echogui.workflow.connect import DeviceSet
from echogui.workflow.control import Progress, StopToken, no_progress
from echogui.workflow.move import clear_of_the_body
from echogui.workflow.preview import MotionPreview, preview_retreat, preview_tour, reusable, reuse_record


@dataclass
class CalibrationRun:
    result: CalibrationResult
    capture: dict  # the contract calibration capture (saved to the session pose by pose)
    diversity: DiversityReport  # of the planned pose set
    board_points_B: np.ndarray  # the LiDAR lines on the board, mapped with the result
    poses_planned: int = 0
    poses_recorded: int = 0
    predicted: dict | None = None  # the schedule's predicted sigma when it stopped (fast plan)
    set_aside_points_B: np.ndarray | None = None  # the sector's returns set aside as not the board


@dataclass
class CheckRun:
    check: CalibrationCheck
    capture: dict
    board_points_B: np.ndarray  # the check's lines mapped with the stored T_C_L


def plan_poses(board_T_B: np.ndarray, T_B_C_now: np.ndarray | None, n_poses: int = 20) -> np.ndarray:
    """The D-optimal pose set over the board, in tour order from where the robot is (order only:
    the set is unchanged; the acquisition then plans the tour whole, choosing the arm's
    configuration so that no wrist re-winds)."""
    poses = np.asarray(calibration_poses(board_T_B, n=n_poses, seed=0))
    return poses[calibration_tour(poses, T_B_C_now)]


def fast_plan(board_T_B: np.ndarray, T_B_C_now: np.ndarray | None, schedule: ScheduleParams = ScheduleParams(),
              q_now: np.ndarray | None = None, params: AcquisitionParams = AcquisitionParams()) -> CalibrationPlan:
    """The fast calibration's pose sequence (core.calibration_planning.calibration_plan) for the schedule's
    targets, from where the robot stands (its pose and joints), at the transfer speeds, with
    `params.revolutions_per_pose` a pose until the first line is measured."""
    transfer = TransferModel(speed_m_s=params.move_speed_m_s, acc_m_s2=params.move_acc_m_s2,
                             joint_speed_rad_s=params.joint_speed_rad_s, joint_acc_rad_s2=params.joint_acc_rad_s2)
    return calibration_plan(board_T_B, T_B_C_now, target_sigma_translation_m=schedule.target_sigma_translation_m,
                            target_sigma_rotation_deg=schedule.target_sigma_rotation_deg, q_start=q_now,
                            transfer=transfer, revolutions=int(params.revolutions_per_pose))


def planned_poses(devices: DeviceSet, T_B_C_now: np.ndarray, n_poses: int | None = None,
                  params: AcquisitionParams = AcquisitionParams(), schedule: ScheduleParams = ScheduleParams(),
                  q_now: np.ndarray | None = None) -> tuple[np.ndarray, CalibrationPlan | None]:
    """The calibration's poses from T_B_C_now (joints q_now when the robot stands there): the
    fast plan's (and the plan, for its schedule) with `n_poses=None`, else the fixed set's."""
    # the simulated world says where it put the board; on hardware the work cell's layout does
    board = devices.world.board_T_B
    if n_poses is None:
        plan = fast_plan(board, T_B_C_now, schedule, q_now, params)
        return plan.poses, plan
    return plan_poses(board, T_B_C_now, n_poses), None


def planned_check_poses(devices: DeviceSet, stored: CalibrationResult, T_B_C_now: np.ndarray,
                        check: CheckParams = CheckParams()) -> np.ndarray:
    """The quick check's poses over the board, in tour order from T_B_C_now."""
    poses = check_poses(devices.world.board_T_B, np.asarray(stored.T_C_L, float), T_B_C_now, check)
    return poses[calibration_tour(poses, T_B_C_now)]


def _start_pose(devices: DeviceSet, surface_points, params, retreat, T_B_C_now, progress, stop) -> np.ndarray:
    if clear_of_the_body(devices, surface_points, params=params, allow_retreat=retreat, progress=progress,
                         stop=stop) > 0 or T_B_C_now is None:
        T_B_C_now = np.asarray(devices.robot.state().T_B_C, float)  # the tour starts where the robot is
    return np.asarray(T_B_C_now, float)


def calibrate(devices: DeviceSet, session: Session, *, params: AcquisitionParams = AcquisitionParams(),
              n_poses: int | None = None, T_B_C_now: np.ndarray | None = None, retreat: bool = False,
              surface_points: np.ndarray | None = None, schedule: ScheduleParams = ScheduleParams(),
              progress: Progress = no_progress, stop: StopToken | None = None,
              preview: MotionPreview | None = None) -> CalibrationRun:
    """The whole calibration. Near the patient it first retreats along the probe axis, if
    `retreat` (the operator confirmed it; `surface_points` is what the retreat is checked
    against). The capture is saved to `session` as it happens; the result is not (the operator
    accepts it first).

    `n_poses=None` (the default): the fast plan, poses chosen for information per second and
    the capture ended when the predicted sigma at the measured noise meets `schedule`'s
    targets, revolutions a pose from the measured line noise. An integer: the fixed D-optimal
    set of that many poses at `params.revolutions_per_pose` each (the paper's protocol). `preview`: the `preview_calibration` the
    operator saw; its poses and tour are run as planned when the robot has not moved since and
    nothing else differs (else planned again)."""
    T_B_C_now = _start_pose(devices, surface_points, params, retreat, T_B_C_now, progress, stop)
    progress("planning the poses", 0.0)
    st = devices.robot.state()
    q_now = np.asarray(st.q, float) if np.allclose(st.T_B_C, T_B_C_now, atol=1e-3) else None
    reuse = _reused(preview, devices, n_poses, params) if schedule == ScheduleParams() else None
    if reuse is not None:
        poses, plan, tour = reuse["poses"], reuse["cal_plan"], reuse["tour"]
    else:
        (poses, plan), tour = planned_poses(devices, T_B_C_now, n_poses, params, schedule, q_now), None
    sched = None if plan is None else CalibrationSchedule(plan, np.asarray(devices.world.board_T_B, float), schedule)
    diversity = check_pose_diversity(poses)
    capture = calibrate_capture(devices.robot, devices.lidar, devices.envelope, poses, session, progress, stop,
                                params=params, schedule=sched, tour=tour)
    progress("solving", 1.0)
    done = None if sched is None else sched.last_solution
    # the schedule solved this very capture when it stopped it: the same input, the same result
    result = done if done is not None and done.n_poses_used and len(done.per_pose_rms_m) == len(capture["tcp_poses"]) \
        else solve(capture, CalibrationParams())
    return CalibrationRun(result, capture, diversity,
                          board_points_B(capture, result.T_C_L, used=result.residual_sample), len(poses),
                          len(capture["tcp_poses"]), None if sched is None else sched.predicted(),
                          set_aside_points_B(capture, result))


def check_stored(devices: DeviceSet, session: Session | None, stored: CalibrationResult, *,
                 params: AcquisitionParams = AcquisitionParams(), check: CheckParams = CheckParams(),
                 T_B_C_now: np.ndarray | None = None, retreat: bool = False,
                 surface_points: np.ndarray | None = None, progress: Progress = no_progress,
                 stop: StopToken | None = None, preview: MotionPreview | None = None) -> CheckRun:
    """The quick check of a stored calibration (core.calibration_check): `check.n_poses`
    poses over the board at `check.revolutions` each, every move gated, the capture and the
    verdict saved to `session`. The caller reuses `stored` when `run.check.passed`, and
    calibrates in full when not."""
    T_B_C_now = _start_pose(devices, surface_points, params, retreat, T_B_C_now, progress, stop)
    progress("planning the check poses", 0.0)
    T_C_L = np.asarray(stored.T_C_L, float)
    reuse = _reused(preview, devices, "check", params, T_C_L) if check == CheckParams() else None
    poses = reuse["poses"] if reuse is not None else planned_check_poses(devices, stored, T_B_C_now, check)
    p = dataclasses.replace(params, revolutions_per_pose=check.revolutions)
    capture = calibrate_capture(devices.robot, devices.lidar, devices.envelope, poses, session, progress, stop,
                                params=p, purpose="check", tour=None if reuse is None else reuse["tour"])
    progress("checking", 1.0)
    result = check_calibration(capture, stored, check)
    if session is not None:
        session.save_calibration_check(result.to_json())
    return CheckRun(result, capture, board_points_B(capture, T_C_L))


def preview_calibration(devices: DeviceSet, *, stored: CalibrationResult | None = None, n_poses: int | None = None,
                        params: AcquisitionParams = AcquisitionParams(), schedule: ScheduleParams = ScheduleParams(),
                        check: CheckParams = CheckParams(), surface_points: np.ndarray | None = None) -> MotionPreview:
    """The tour `calibrate` (or, with `stored`, `check_stored`) would make from where the robot
    is now, before it moves: the retreat first when the probe is near the body, then each
    transfer between the poses, with the gate's verdicts (`workflow.preview.preview_tour`; the
    fast plan's whole tour, though its schedule may end it sooner). Nothing moves."""
    st = devices.robot.state()
    retreat = preview_retreat(devices, surface_points, params)
    if not retreat.approved:
        return retreat
    T, q = np.asarray(st.T_B_C, float), np.asarray(st.q, float)
    if retreat.motions:
        T, q = np.asarray(retreat.motions[-1].T_to, float), np.asarray(retreat.motions[-1].q_to, float)
    plan = None
    if stored is not None:
        poses, label = planned_check_poses(devices, stored, T, check), "check pose"
    else:
        (poses, plan), label = planned_poses(devices, T, n_poses, params, schedule, q), "pose"
    tour = preview_tour(devices, T, q, poses, params, label)
    reuse = None
    if tour.plan is not None and not retreat.motions:  # after a retreat the run plans from where it ends
        reuse = reuse_record(devices, params, **tour.plan, what="check" if stored is not None else n_poses,
                             cal_plan=None if stored is not None else plan,
                             T_C_L=None if stored is None else np.asarray(stored.T_C_L, float))
    return MotionPreview(retreat.paths + tour.paths, tour.approved, tour.reasons, retreat.motions + tour.motions,
                         poses=tour.poses, plan=reuse)


def _reused(preview: MotionPreview | None, devices: DeviceSet, what, params: AcquisitionParams,
            T_C_L: np.ndarray | None = None) -> dict | None:
    """The previewed tour's plan when the run would plan the same: the same kind of tour with the
    same parameters (and stored calibration), the gate's obstacles unchanged since
    (`workflow.preview.reusable`), the robot still where the preview started."""
    r = reusable(preview, devices, params)
    if r is None or r.get("what") != what:
        return None
    if T_C_L is not None and (r["T_C_L"] is None or not np.allclose(r["T_C_L"], T_C_L)):
        return None
    st = devices.robot.state()
    if not (np.allclose(st.T_B_C, r["T_from"], atol=1e-3) and np.allclose(st.q, r["q_from"], atol=1e-3)):
        return None
    return r


def _sector_points_B(capture: dict, T_C_L: np.ndarray, select) -> np.ndarray:
    angle = np.asarray(capture["angle_deg"], float)
    rng = np.asarray(capture["range_m"], float)
    idx = np.asarray(capture["pose_index"], int)
    keep = geometry.valid_return_mask(rng) & geometry.sector_mask(angle) & select
    p_L = geometry.polar_to_lidar_points(angle[keep], rng[keep])
    T = np.asarray(capture["tcp_poses"], float)[idx[keep]] @ np.asarray(T_C_L, float)
    return np.einsum("nij,nj->ni", T[:, :3, :3], p_L) + T[:, :3, 3]


def _thin(p_B: np.ndarray, max_points: int) -> np.ndarray:
    return p_B[np.linspace(0, len(p_B) - 1, max_points).astype(int)] if len(p_B) > max_points else p_B


def board_points_B(capture: dict, T_C_L: np.ndarray, max_points: int = 6000, used=None) -> np.ndarray:
    """Each pose's in-sector returns mapped into {B}: the lines the LiDAR drew on the board;
    with `used` (capture indices, `CalibrationResult.residual_sample`) only those the fit used
    (all of them when `used` does not index this capture: a calibration of another one)."""
    n = len(np.asarray(capture["range_m"]))
    select = np.ones(n, bool)
    used = _indices_in(used, n)
    if used is not None:
        select[:] = False
        select[used] = True
    return _thin(_sector_points_B(capture, T_C_L, select), max_points)


def _indices_in(used, n: int) -> np.ndarray | None:
    """`used` as indices of a capture of n returns; None when empty or not all inside it."""
    used = np.asarray([] if used is None else used, int).ravel()
    if used.size == 0 or used.min() < 0 or used.max() >= n:
        return None
    return used


def set_aside_points_B(capture: dict, result: CalibrationResult, max_points: int = 6000) -> np.ndarray | None:
    """The in-sector returns of the poses used that the fit set aside as not the board (a
    table, the floor, the board's edges), mapped with the result; None when the result does
    not say which returns it used (a file written before it was saved) or is not of this capture."""
    used = _indices_in(result.residual_sample, len(np.asarray(capture["range_m"])))
    if used is None:
        return None
    select = np.isin(np.asarray(capture["pose_index"], int), np.flatnonzero(np.asarray(result.pose_used, bool)))
    select[used] = False
    return _thin(_sector_points_B(capture, result.T_C_L, select), max_points)
