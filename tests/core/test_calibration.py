"""Plane-based LiDAR-TCP calibration: recovery, robustness, degeneracy, determinism, JSON."""

import json

import numpy as np
import pytest
from scipy.optimize import approx_fprime
from scipy.spatial.transform import Rotation

from echogui.core.calibration import (CalibrationParams, calibrate, check_pose_diversity,
                                      load_calibration, save_calibration, synth)
from echogui.core.calibration import solver as S
from echogui.core.calibration.lines import fit_all_lines, ransac_line
from echogui.core.errors import DegenerateCalibrationError, InputError
from echogui.core.geometry import invert_T

from calib_synth import capture, degenerate_lidar_poses


def errors(result, T_true):
    dR = Rotation.from_matrix(result.T_C_L[:3, :3] @ T_true[:3, :3].T).as_rotvec()
    dt = result.translation_m - T_true[:3, 3]
    return dt, np.degrees(dR)


def test_noiseless_capture_is_recovered_exactly():
    cap = capture(seed=3, noiseless=True)
    res = calibrate(cap)
    dt, dR = errors(res, cap["true_T_C_L"])
    assert np.abs(dt).max() < 1e-7 and np.abs(dR).max() < 1e-6
    assert np.allclose(res.plane_normal_B, cap["true_plane_normal_B"], atol=1e-8)
    assert res.plane_offset_m == pytest.approx(float(cap["true_plane_offset_m"]), abs=1e-8)
    assert res.overall_rms_m < 1e-8


def test_residuals_are_signed_along_the_reported_normal():
    cap = capture(seed=0)
    res = calibrate(cap)
    lines = [ln for ln in fit_all_lines(cap, CalibrationParams()) if ln.ok]
    k = lines[0].pose
    x_B = (cap["tcp_poses"][k] @ res.T_C_L @ np.c_[lines[0].points_L, np.ones(lines[0].n_inliers)].T).T[:, :3]
    expected = x_B @ res.plane_normal_B + res.plane_offset_m
    assert np.allclose(res.residuals_m[res.residual_pose == k], expected, atol=1e-12)
    # the normal points at the LiDAR
    origin = (cap["tcp_poses"][k] @ res.T_C_L)[:3, 3]
    assert origin @ res.plane_normal_B + res.plane_offset_m > 0.2


def test_c1_noise_recovery_is_within_the_reported_uncertainty():
    cap = capture(seed=0)
    res = calibrate(cap)
    dt, dR = errors(res, cap["true_T_C_L"])
    assert np.all(np.abs(dt) < 3.0 * res.sigma_translation_m), (dt, res.sigma_translation_m)
    assert np.all(np.abs(dR) < 3.0 * res.sigma_rotation_deg), (dR, res.sigma_rotation_deg)
    assert np.linalg.norm(dt) < 1.5e-3 and np.linalg.norm(dR) < 0.2
    # the paper's level: sigma within ~1 mm and 0.2 deg; the residual is the sensor noise
    assert np.all(res.sigma_translation_m < 1e-3) and np.all(res.sigma_rotation_deg < 0.2)
    assert 2.0e-3 < res.overall_rms_m < 3.0e-3
    assert res.n_poses_used == 20 and not res.outlier_poses


def test_more_revolutions_reach_half_a_millimetre_and_a_tenth_of_a_degree():
    cap = capture(seed=1, revolutions=40)
    res = calibrate(cap)
    dt, dR = errors(res, cap["true_T_C_L"])
    assert np.linalg.norm(dt) < 0.5e-3 and np.linalg.norm(dR) < 0.1, (dt, dR)


@pytest.mark.parametrize("seed", [11, 12, 13, 14])
def test_random_extrinsics_converge_without_a_guess(seed):
    cap = capture(seed=seed, mount="random")
    res = calibrate(cap)  # no initial_T_C_L given
    dt, dR = errors(res, cap["true_T_C_L"])
    assert np.all(np.abs(dt) < 4.0 * res.sigma_translation_m), (dt, res.sigma_translation_m)
    assert np.all(np.abs(dR) < 4.0 * res.sigma_rotation_deg), (dR, res.sigma_rotation_deg)
    assert np.linalg.norm(dt) < 2e-3 and np.linalg.norm(dR) < 0.3


def test_point_to_plane_only_is_available_and_close():
    cap = capture(seed=0)
    res = calibrate(cap, CalibrationParams(refine="plane"))
    dt, dR = errors(res, cap["true_T_C_L"])
    assert np.linalg.norm(dt) < 3e-3 and np.linalg.norm(dR) < 0.4
    assert res.solver["objective"] == "cauchy point-to-plane"


# --- outlier poses


def test_a_pose_without_a_board_line_is_reported_not_dropped():
    cap = capture(seed=2)
    sel = cap["pose_index"] == 5
    rng = np.random.default_rng(0)
    cap["range_m"][sel] = rng.uniform(0.2, 1.2, sel.sum())  # returns scattered everywhere
    res = calibrate(cap)
    assert res.outlier_poses == [5]
    assert res.outlier_details[0]["stage"] == "line" and res.outlier_details[0]["pose"] == 5
    assert "board line" in res.outlier_details[0]["reason"]
    assert res.pose_used[5] is False and res.per_pose_rms_m[5] is None
    assert res.n_poses_used == 19
    dt, dR = errors(res, cap["true_T_C_L"])
    assert np.all(np.abs(dt) < 3.5 * res.sigma_translation_m)


def test_a_wrong_robot_pose_is_reported_as_a_plane_outlier():
    cap = capture(seed=2)
    cap["tcp_poses"][7, :3, 3] += cap["tcp_poses"][7, :3, 2] * 0.03  # 30 mm off along the tool axis
    res = calibrate(cap)
    assert res.outlier_poses == [7]
    assert res.outlier_details[0]["stage"] == "plane"
    assert "off the fitted plane" in res.outlier_details[0]["reason"]
    assert res.per_pose_rms_m[7] > 0.01  # still reported, for the per-pose bars
    dt, dR = errors(res, cap["true_T_C_L"])
    assert np.all(np.abs(dt) < 3.5 * res.sigma_translation_m)
    assert np.all(np.abs(dR) < 3.5 * res.sigma_rotation_deg)


def test_sector_filter_is_applied():
    cap = capture(seed=2)
    # 0-60 deg looks away from the board: nothing usable, said in one line
    with pytest.raises(InputError, match="no pose gave a usable board line"):
        calibrate(cap, CalibrationParams(sector_deg=(0.0, 60.0)))
    lines = fit_all_lines(cap, CalibrationParams(sector_deg=(160.0, 200.0)))
    a = np.mod(cap["angle_deg"][np.concatenate([ln.sample_index for ln in lines])], 360)
    assert a.min() >= 160.0 and a.max() <= 200.0


# --- degeneracy


def degenerate_capture(kind):
    lidar_poses = degenerate_lidar_poses(kind)
    return synth.simulate_capture(synth.default_mount_T_C_L(), lidar_poses_B=lidar_poses, seed=5)


def test_parallel_scan_planes_are_refused():
    cap = degenerate_capture("translation_only")
    with pytest.raises(DegenerateCalibrationError, match="share one orientation.*scan plane is parallel") as ei:
        calibrate(cap)
    assert "tilted" in str(ei.value) and "two different tool axes" in str(ei.value)


def test_rotations_about_one_axis_are_refused_and_the_missing_axes_named():
    cap = degenerate_capture("about_scan_normal")
    with pytest.raises(DegenerateCalibrationError, match="about one axis only") as ei:
        calibrate(cap)
    msg = str(ei.value)
    # the LiDAR's scan-plane normal is x_C for the nominal mount; the advice names y_C and z_C
    assert "x_C" in msg.split(":")[1] and "y_C" in msg and "z_C" in msg
    # with the nominal mount known, the check also sees that the scan planes are parallel
    rep = check_pose_diversity(cap["tcp_poses"], T_C_L_nominal=synth.default_mount_T_C_L())
    assert rep.metrics["scan_plane_spread_deg"] < 1.0 and not rep.ok


def test_identical_poses_are_refused():
    cap = degenerate_capture("identical")
    with pytest.raises(DegenerateCalibrationError, match="all 12 poses are identical"):
        calibrate(cap)


def test_too_few_poses_are_refused():
    cap = capture(seed=0)
    keep = cap["pose_index"] < 2
    small = {k: cap[k][keep] for k in ("pose_index", "angle_deg", "range_m", "quality")}
    small["tcp_poses"] = cap["tcp_poses"][:2]
    with pytest.raises(DegenerateCalibrationError, match="too few poses: only 2 distinct poses"):
        calibrate(small)


def test_diversity_check_works_on_a_planned_pose_set_alone():
    good = synth.plan_lidar_poses(synth.Board(), 20, seed=3) @ invert_T(synth.default_mount_T_C_L())
    rep = check_pose_diversity(good, T_C_L_nominal=synth.default_mount_T_C_L())
    assert rep.ok, rep.message()
    assert min(rep.metrics["rotation_spread_deg"][:2]) > 10.0
    bad = degenerate_lidar_poses("translation_only") @ invert_T(synth.default_mount_T_C_L())
    rep = check_pose_diversity(bad)
    assert not rep.ok and "parallel" in rep.message()


def test_too_many_rejected_poses_make_the_remaining_set_degenerate():
    cap = capture(seed=2)
    for k in range(3, 20):  # only 3 poses keep a board line
        cap["range_m"][cap["pose_index"] == k] = 0.0
    with pytest.raises(DegenerateCalibrationError, match="after setting aside 17 pose"):
        calibrate(cap)


def test_ill_conditioned_fit_is_refused_after_the_solve():
    cap = capture(seed=2)
    with pytest.raises(DegenerateCalibrationError, match="poorly determined"):
        calibrate(cap, CalibrationParams(max_sigma_translation_m=1e-5))


def test_result_reports_the_jacobian_diagnostics():
    res = calibrate(capture(seed=0))
    deg = res.degeneracy
    assert deg["ok"] and not deg["findings"]
    sv = np.array(deg["jacobian_singular_values"])
    assert sv.shape == (9,) and np.all(np.diff(sv) <= 0)
    assert deg["condition_number"] == pytest.approx(sv[0] / sv[-1])
    assert 1.0 < deg["condition_number"] < CalibrationParams().max_condition
    assert deg["scan_plane_spread_deg"] > 10.0


# --- pieces


def test_ransac_line_finds_the_dominant_line_with_outliers():
    rng = np.random.default_rng(4)
    s = rng.uniform(-0.3, 0.3, 300)
    n_true = np.array([np.cos(0.4), np.sin(0.4)])
    P = np.outer(s, [-n_true[1], n_true[0]]) + 0.25 * n_true + rng.normal(0, 0.002, (300, 1)) * n_true
    P = np.vstack([P, rng.uniform(-0.5, 0.5, (150, 2))])  # a third of the points are clutter
    n, c, inl = ransac_line(P, np.random.default_rng(0), 200, 0.01)
    n = n * np.sign(n @ n_true)
    assert np.degrees(np.arccos(min(1.0, n @ n_true))) < 1.0
    assert inl[:300].mean() > 0.97 and inl[300:].mean() < 0.1


@pytest.mark.parametrize("mode", ["plane", "range"])
def test_analytic_jacobian_matches_finite_differences(mode):
    cap = capture(seed=2)
    lines = [ln for ln in fit_all_lines(cap, CalibrationParams()) if ln.ok]
    prob = S.Problem.build(cap["tcp_poses"][[ln.pose for ln in lines]], [ln.points_L[:4] for ln in lines])
    T = cap["true_T_C_L"]
    xi = np.r_[Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3], 1.3 * cap["true_plane_normal_B"],
               cap["true_plane_offset_m"]] + np.random.default_rng(0).normal(0, 0.02, 10)
    Ja = S.jacobian_with_gauge(xi, prob, mode)
    Jn = np.array([approx_fprime(xi, lambda x, i=i: S.residuals_with_gauge(x, prob, mode)[i], 1e-7)
                   for i in range(Ja.shape[0])])
    assert np.abs(Ja - Jn).max() < 1e-5 * np.abs(Ja).max()


def test_covariance_is_the_monte_carlo_spread():
    """The reported sigma is the estimator's actual scatter (25 noise draws, one geometry)."""
    cap0 = capture(seed=4)
    T = cap0["true_T_C_L"]
    errs, sig = [], []
    for s in range(25):
        cap = synth.simulate_capture(T, seed=100 + s, lidar_poses_B=cap0["true_lidar_poses_B"],
                                     revolutions=2)
        res = calibrate(cap, CalibrationParams(initial_T_C_L=tuple(map(tuple, T))))
        dt, dR = errors(res, T)
        errs.append(np.r_[dR, dt])
        sig.append(np.r_[res.sigma_rotation_deg, res.sigma_translation_m])
    ratio = np.std(errs, axis=0) / np.mean(sig, axis=0)
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio


# --- determinism and files


def test_same_seed_gives_identical_json(tmp_path):
    cap = capture(seed=6)
    a = calibrate(cap, CalibrationParams(seed=9), created_utc="2026-01-01T00:00:00Z")
    b = calibrate(capture(seed=6), CalibrationParams(seed=9), created_utc="2026-01-01T00:00:00Z")
    save_calibration(tmp_path / "a.json", a)
    save_calibration(tmp_path / "b.json", b)
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()


def test_json_has_every_contract_field_and_round_trips(tmp_path):
    res = calibrate(capture(seed=0))
    path = tmp_path / "CALIBRATION.json"
    save_calibration(path, res)
    d = json.loads(path.read_text())
    for key, length in [("T_C_L", 4), ("rotvec_rad", 3), ("translation_m", 3), ("plane_normal_B", 3),
                        ("per_pose_rms_m", 20), ("sigma_translation_m", 3), ("sigma_rotation_deg", 3)]:
        assert len(d[key]) == length, key
    for key in ("plane_offset_m", "overall_rms_m", "n_poses_used", "n_inliers", "degeneracy", "created_utc",
                "residuals_m", "outlier_poses", "outlier_details", "pose_inliers", "params"):
        assert key in d, key
    assert len(d["residuals_m"]) == d["n_inliers"]
    back = load_calibration(path)
    assert np.allclose(back.T_C_L, res.T_C_L) and back.n_inliers == res.n_inliers
    R = Rotation.from_rotvec(d["rotvec_rad"]).as_matrix()
    assert np.allclose(R, np.array(d["T_C_L"])[:3, :3], atol=1e-12)


@pytest.mark.parametrize("corrupt, message", [
    (lambda d: d.pop("sigma_rotation_deg"), "missing 'sigma_rotation_deg'"),
    (lambda d: d["T_C_L"][0].__setitem__(0, 2.0), "not a rigid transform"),
    (lambda d: d["translation_m"].__setitem__(1, float("nan")), "NaN"),
    (lambda d: d.__setitem__("T_C_L", [[1, 0], [0, 1]]), "shape"),
])
def test_load_calibration_validates(tmp_path, corrupt, message):
    res = calibrate(capture(seed=0))
    d = res.to_json()
    corrupt(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(InputError, match=message) as ei:
        load_calibration(path)
    assert str(path) in str(ei.value)


def test_load_calibration_rejects_non_json(tmp_path):
    path = tmp_path / "c.json"
    path.write_text('{"T_C_L": [')
    with pytest.raises(InputError, match="not a valid calibration file"):
        load_calibration(path)


@pytest.fixture(scope="module")
def calibration_json():
    return calibrate(capture(seed=0)).to_json()


def _shift(d, metres):
    d["T_C_L"][0][3] += metres
    d["translation_m"][0] += metres


@pytest.mark.parametrize("corrupt, message", [
    (lambda d: _shift(d, 100.0), "puts the LiDAR 100 m from the TCP"),
    (lambda d: _shift(d, 1e9), "from the TCP"),
    (lambda d: d["translation_m"].__setitem__(0, d["translation_m"][0] + 0.01), "disagree with 'T_C_L'"),
    (lambda d: d["T_C_L"].__setitem__(2, [-v for v in d["T_C_L"][2][:3]] + [d["T_C_L"][2][3]]),
     "not a rigid transform"),  # a mirrored z row: det -1
    (lambda d: d.__setitem__("created_utc", 5), "'created_utc' must be a string"),
    (lambda d: d.__setitem__("residuals_m", "many"), "'residuals_m' must be a list of finite numbers"),
    (lambda d: d.__setitem__("residuals_m", [1.0, None]), "'residuals_m'"),
    (lambda d: d.__setitem__("residual_pose", [0.5]), "'residual_pose' must be a list of integers"),
    (lambda d: d.__setitem__("pose_inliers", {"a": 1}), "'pose_inliers'"),
    (lambda d: d.__setitem__("pose_used", [1, 0]), "'pose_used'"),
    (lambda d: d.__setitem__("outlier_poses", [10 ** 30]), "'outlier_poses'"),
    (lambda d: d.__setitem__("outlier_details", ["pose 3"]), "'outlier_details'"),
    (lambda d: d.__setitem__("covariance_rot_trans", [[1, 2]]), "'covariance_rot_trans'"),
    (lambda d: d.__setitem__("solver", []), "'solver' must be an object"),
    (lambda d: d.__setitem__("params", "x"), "'params' must be an object"),
    (lambda d: d.__setitem__("n_inliers", 10 ** 400), "n_inliers|not a valid"),
])
def test_a_calibration_file_of_the_wrong_kind_or_place_is_refused(tmp_path, calibration_json, corrupt, message):
    d = json.loads(json.dumps(calibration_json))
    corrupt(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(InputError, match=message):
        load_calibration(path)
