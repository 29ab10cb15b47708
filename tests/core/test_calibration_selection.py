"""Calibration with other surfaces in view: the board's returns chosen by their consistency
with the one board plane (core/calibration/selection.py), on the simulated work cell's
clutter set-up (the board leaning on a side table, table top and floor in the sector, mixed
pixels at depth edges)."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from echogui.core.calibration import CalibrationParams, CalibrationResult, calibrate
from echogui.core.calibration import solver as S
from echogui.core.errors import DegenerateCalibrationError
from echogui.core.geometry import make_T, polar_to_lidar_points, sector_mask, valid_return_mask
from echogui.devices.sim import capture as simcap
from echogui.devices.sim import mount

# A true mount off the nominal one by a few degrees and millimetres, like the benchmark's.
T_TRUE = mount.true_T_C_L((2.0, -1.5, 2.5), (0.004, -0.003, 0.005))
CLUTTER = simcap.SimOptions(phantom=None, seed=1004, board_lean_deg=10.0, pose_design="taught",
                            revolutions=5.0, T_C_L_true=T_TRUE)


@pytest.fixture(scope="module")
def clutter():
    return simcap.simulate_calibration(CLUTTER)


def _errors(T, T_true):
    dR = Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).as_rotvec()
    return T[:3, 3] - T_true[:3, 3], np.degrees(dR)


def _oracle(cap, truth):
    """The estimator on exactly the board's front-face returns (the simulator's truth)."""
    st = truth["sample_truth"]
    keep = (sector_mask(cap["angle_deg"]) & valid_return_mask(cap["range_m"]) & st["on_board"]
            & ~st["mixed"] & ~st["outlier"])
    sets = [polar_to_lidar_points(cap["angle_deg"][keep & (cap["pose_index"] == k)],
                                  cap["range_m"][keep & (cap["pose_index"] == k)]) for k in range(len(cap["tcp_poses"]))]
    prob = S.Problem.build(cap["tcp_poses"], sets)
    sol = S.solve(prob, S.start_from_rotation(T_TRUE[:3, :3], prob, T_TRUE[:3, 3]), 0.005, xtol=1e-6)
    sol = S.solve(prob, sol.x, 0.005, mode="range")
    R, t, *_ = S.unpack(sol.x)
    return make_T(R, t)


def _not_board_share(res, truth) -> float:
    """Share of the returns used that are not the board's front face (outliers that fell
    inside the band are the board's own noise and not counted)."""
    st = truth["sample_truth"]
    idx = res.residual_sample
    wrong = ~st["on_board"][idx] & ~st["outlier"][idx]
    return float(np.mean(wrong | st["mixed"][idx]))


def test_a_capture_with_table_and_floor_in_view_calibrates_within_its_uncertainty(clutter):
    cap, truth = clutter
    st = truth["sample_truth"]
    names = st["geometry_names"]
    in_view = sector_mask(cap["angle_deg"]) & valid_return_mask(cap["range_m"])
    seen = {names[g] for g in np.unique(st["geometry"][in_view])}
    assert {"board", "table", "floor"} <= seen and st["mixed"][in_view].any()  # the clutter is there
    res = calibrate(cap)
    dt, dR = _errors(res.T_C_L, T_TRUE)
    assert np.all(np.abs(dt) < 3.0 * res.sigma_translation_m), (dt, res.sigma_translation_m)
    assert np.all(np.abs(dR) < 3.0 * res.sigma_rotation_deg), (dR, res.sigma_rotation_deg)
    assert np.linalg.norm(dt) < 2.0e-3 and np.linalg.norm(dR) < 0.2
    # What the clutter still costs: the fit stays next to the fit on the board's own returns.
    d_orc, r_orc = _errors(res.T_C_L, _oracle(cap, truth))
    assert np.linalg.norm(d_orc) < 0.25e-3 and np.linalg.norm(r_orc) < 0.04  # the lines alone: 0.30 mm
    # Nearly every return used is the board's: the table's near the fold are set aside.
    assert _not_board_share(res, truth) < 0.005
    assert res.n_poses_used == 20


def test_the_per_pose_lines_alone_take_in_the_table(clutter):
    """The same capture without the selection (the RANSAC lines, as before): the lines' band
    holds the table's returns near the fold, which the selection removes."""
    cap, truth = clutter
    before = calibrate(cap, CalibrationParams(select_rounds=0))
    after = calibrate(cap)
    assert _not_board_share(before, truth) > 0.02
    assert _not_board_share(after, truth) < 0.25 * _not_board_share(before, truth)


def test_the_report_says_which_poses_had_clutter_set_aside(clutter):
    cap, truth = clutter
    res = calibrate(cap)
    flagged = res.clutter_poses(min_share=0.05)
    assert len(flagged) >= 5
    st = truth["sample_truth"]
    in_sector = sector_mask(cap["angle_deg"]) & valid_return_mask(cap["range_m"])
    for c in flagged:
        k = c["pose"]
        table_or_floor = np.mean(~st["on_board"][in_sector & (cap["pose_index"] == k)])
        assert table_or_floor > 0.03  # only poses that did see something else are named
        assert 0 < c["other_surfaces"] + c["edge"] <= c["sector_returns"]
    assert "set aside as not the board" in res.summary()
    again = CalibrationResult.from_json(res.to_json())
    assert again.clutter_poses(min_share=0.05) == flagged


def test_a_pose_that_sees_only_the_table_is_set_aside(clutter):
    """A pose whose sector holds the table and floor but no board: its line, whatever
    RANSAC found, has no returns on the board plane."""
    cap, truth = clutter
    cap = {k: np.array(v, copy=True) for k, v in cap.items()}
    st = truth["sample_truth"]
    sel = cap["pose_index"] == 3
    cap["range_m"][sel & st["on_board"]] = 0.0  # as if the board were not there for pose 3
    res = calibrate(cap)
    assert 3 in res.outlier_poses
    assert not res.pose_used[3]
    dt, _ = _errors(res.T_C_L, T_TRUE)
    assert np.all(np.abs(dt) < 3.5 * res.sigma_translation_m)


def test_a_degenerate_pose_set_is_still_refused_with_clutter_in_view():
    """Poses taught without any tilt or yaw: every scan plane parallel. The degeneracy check
    refuses it before any selection, as it did before."""
    scene = simcap.calibration_scene(CLUTTER, simcap.true_board_T_B(CLUTTER))[2]
    board = simcap.true_board_T_B(CLUTTER)
    poses = simcap.taught_calibration_poses(scene, board, T_TRUE, n=12, seed=1, tilt_deg=0.0, yaw_deg=0.0)
    cap = {"tcp_poses": poses, "pose_index": np.repeat(np.arange(12, dtype=np.int32), 10),
           "angle_deg": np.tile(np.linspace(140, 220, 10), 12), "range_m": np.full(120, 0.4),
           "quality": np.full(120, 40, np.uint8)}
    with pytest.raises(DegenerateCalibrationError, match="one orientation|parallel"):
        calibrate(cap)


def test_selection_is_deterministic(clutter):
    cap, _ = clutter
    a = calibrate(cap)
    b = calibrate(cap, replace(CalibrationParams()))
    np.testing.assert_allclose(a.T_C_L, b.T_C_L, rtol=0, atol=1e-12)
    assert np.array_equal(a.residual_sample, b.residual_sample)
