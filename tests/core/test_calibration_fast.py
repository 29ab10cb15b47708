"""The fast calibration's planning and schedule (core.calibration_planning.calibration_plan,
core.calibration_schedule) and the quick check's arithmetic (core.calibration_check), on
synthetic captures with a known mount; the check on the live world is in
tests/workflow/test_calibration_check.py."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from echogui.core import calibration_planning, planning
from echogui.core.calibration import CalibrationParams, calibrate, check_pose_diversity, synth
from echogui.core.calibration_check import CheckParams, check_calibration, check_poses, reveal_responses
from echogui.core.calibration_schedule import CalibrationSchedule, ScheduleParams
from echogui.devices.sim.mount import TRUE_T_C_L

BOARD = planning.DEFAULT_LAYOUT.board_T_B
START_Q = np.array([-2.37, -1.84, 1.37, -1.1, -1.57, -0.8])  # the simulated arm's start


@pytest.fixture(scope="module")
def plan():
    from echogui.core import kinematics as kin

    T_start = kin.fk(START_Q, planning.NOMINAL_T_F_C)
    return calibration_planning.calibration_plan(BOARD, T_start, q_start=START_Q)


def _capture(poses_B_C, T_C_L, revolutions, seed):
    board = synth.Board(T_B_board=np.asarray(BOARD, float), floor_z_m=None)
    return synth.simulate_capture(T_C_L, board, seed=seed, revolutions=revolutions,
                                  lidar_poses_B=np.asarray(poses_B_C) @ T_C_L)


def test_the_plan_reaches_the_targets_in_fewer_poses_and_seconds_than_the_20_pose_set(plan):
    k = plan.poses_needed(calibration_planning.TARGET_SIGMA_TRANSLATION_M, calibration_planning.TARGET_SIGMA_ROTATION_DEG)
    assert k is not None and 6 < k < 14
    assert check_pose_diversity(plan.poses[:k]).ok
    # the predicted sigma only falls as poses are added
    worst = [max(1000 * np.max(p["sigma_translation_m"]), 10 * np.max(p["sigma_rotation_deg"]))
             for p in plan.predicted if p is not None]
    assert all(b <= a + 1e-9 for a, b in zip(worst, worst[1:]))
    # the 20-pose, 10-revolution set it replaces, at the same transfer model
    old = calibration_planning.calibration_poses(BOARD, n=20, seed=0)
    H = sum(calibration_planning.pose_information(T, BOARD, n_samples=1200) for T in old)
    before = calibration_planning.sigma_from_information(H)
    assert np.max(before["sigma_translation_m"]) > calibration_planning.TARGET_SIGMA_TRANSLATION_M
    tm = calibration_planning.TransferModel()
    old_s = sum(tm.hop_s(a, b[None])[0] + tm.overhead_s + 1.0 for a, b in zip(old[:-1], old[1:]))
    assert plan.seconds[:k].sum() < 0.8 * old_s  # (the joints counted for the new plan only)


def test_the_schedule_stops_when_the_solved_sigma_meets_the_target_and_scales_revolutions(plan):
    T_true = TRUE_T_C_L.copy()
    sched = CalibrationSchedule(plan, BOARD, ScheduleParams())
    assert sched.revolutions(0) == plan.revolutions
    cap = _capture(plan.poses, T_true, plan.revolutions, seed=3)
    stopped = None
    for k in range(len(plan.poses)):
        keep = cap["pose_index"] <= k
        sub = {"tcp_poses": cap["tcp_poses"][:k + 1], "pose_index": cap["pose_index"][keep],
               "angle_deg": cap["angle_deg"][keep], "range_m": cap["range_m"][keep], "quality": cap["quality"][keep]}
        one = cap["pose_index"] == k
        sched.observe(k, cap["tcp_poses"][k], cap["angle_deg"][one], cap["range_m"][one], plan.revolutions)
        if sched.enough(sub):
            stopped = k + 1
            break
    assert stopped is not None and stopped < len(plan.poses)
    result = sched.last_solution
    assert np.all(result.sigma_translation_m <= calibration_planning.TARGET_SIGMA_TRANSLATION_M)
    assert np.all(result.sigma_rotation_deg <= calibration_planning.TARGET_SIGMA_ROTATION_DEG)
    assert np.linalg.norm(result.T_C_L[:3, 3] - T_true[:3, 3]) < 3 * np.linalg.norm(result.sigma_translation_m)
    # the synthetic noise is the nominal one: about the plan's revolutions
    assert abs(sched.revolutions(stopped) - plan.revolutions) <= 0.5 * plan.revolutions


def test_a_noisier_line_asks_for_more_revolutions(plan):
    sched = CalibrationSchedule(plan, BOARD, ScheduleParams())
    noisy = synth.NoiseModel(range_sigma_m=0.004)
    board = synth.Board(T_B_board=np.asarray(BOARD, float), floor_z_m=None)
    T = TRUE_T_C_L.copy()
    cap = synth.simulate_capture(T, board, seed=1, revolutions=5, noise=noisy,
                                 lidar_poses_B=plan.poses[:1] @ T)
    sched.observe(0, cap["tcp_poses"][0], cap["angle_deg"], cap["range_m"], 5)
    assert sched.revolutions(1) > plan.revolutions


def _moved(T, shift_mm=(0, 0, 0), rot_deg=(0, 0, 0)):
    out = np.array(T, float)
    out[:3, :3] = out[:3, :3] @ Rotation.from_rotvec(np.radians(rot_deg)).as_matrix()
    out[:3, 3] += np.asarray(shift_mm, float) / 1000
    return out


@pytest.fixture(scope="module")
def stored():
    T_true = TRUE_T_C_L.copy()
    poses = calibration_planning.calibration_poses(BOARD, n=20, seed=0, T_C_L=T_true)
    return calibrate(_capture(poses, T_true, 10, seed=5), CalibrationParams()), T_true


@pytest.mark.parametrize("shift_mm, rot_deg", [((0, 0, 0), (0, 0, 0))]
                         + [(tuple(2 * s * np.eye(3)[i]), (0, 0, 0)) for i in range(3) for s in (1, -1)]
                         + [((0, 0, 0), tuple(0.5 * s * np.eye(3)[i])) for i in range(3) for s in (1, -1)])
def test_the_check_passes_the_mount_it_was_calibrated_on_and_rejects_2_mm_or_half_a_degree(stored, shift_mm,
                                                                                           rot_deg):
    result, T_true = stored
    T_now = _moved(T_true, shift_mm, rot_deg)  # the LiDAR where it sits now
    poses = check_poses(BOARD, result.T_C_L, None)
    check = check_calibration(_capture(poses, T_now, 3, seed=11), result)
    moved = any(shift_mm) or any(rot_deg)
    assert check.passed is (not moved), check.summary()
    assert check.lines_used == 4


def test_the_check_poses_reveal_every_single_move():
    T = TRUE_T_C_L.copy()
    poses = check_poses(BOARD, T, None)
    best = np.max([reveal_responses(P, BOARD, T) for P in poses], axis=0)
    assert np.all(best > CheckParams().max_offset_m), best


def test_a_check_without_board_lines_fails_with_a_reason(stored):
    result, T_true = stored
    poses = check_poses(BOARD, result.T_C_L, None)
    cap = _capture(poses, T_true, 3, seed=2)
    cap["range_m"] = np.zeros_like(cap["range_m"])  # nothing in view
    check = check_calibration(cap, result)
    assert not check.passed and "board" in check.reason
