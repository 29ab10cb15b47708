"""The words the operator reads about a result (the app's pages and `echogui exam` alike)."""

import numpy as np

from echogui.core.geometry import make_T
from echogui.workflow.report import age_text, calibration_age_text, method_text, number, pose_rows, uncertainty_text


def test_method_line_says_how_the_point_was_found():
    used = {"method": "ours", "registration_info": {"shape_model": {"used": True, "rms_m": 0.0022, "members": 316}}}
    assert method_text(used) == "Method ours: chest shape model of 316 bodies fitted (2.2 mm off the scan)"
    assert method_text({"method": "paper", "registration_info": {}}) == "Method paper"
    assert method_text({"method": "multiatlas", "registration_info": {"best_atlas": "x"}}) == \
        "Method multiatlas: best atlas x"
    assert method_text({}) == ""


def test_predicted_error_is_shown_or_said_to_be_missing():
    assert uncertainty_text({"method": "ours", "uncertainty_m": 0.0062}) == "6.2 mm (1 sigma, along the skin)"
    assert uncertainty_text({"method": "paper", "uncertainty_m": None}) == "not available"
    assert uncertainty_text({"method": "paper", "uncertainty_m": "x"}) == "not available"


def test_pose_rows_in_mm_and_degrees():
    T = make_T(np.diag([1.0, -1.0, -1.0]), [0.05, 0.2, 0.3])
    pose = {"probe_point_m": [0.05, 0.2, 0.3], "probe_normal": [0.0, 0.0, 1.0], "probe_pose": T.tolist(),
            "template": "male", "scale": 1.0, "fitness": 0.93}
    rows = dict(pose_rows(pose, T))
    assert rows["p_S (probe point)"] == "x 50.0  y 200.0  z 300.0 mm"
    assert rows["n_S (outward normal)"].endswith("0.0° from +z_B")
    assert rows["template / scale / fitness"] == "male / 1.00 / 0.930"
    assert "pre-contact TCP" in rows and "method" not in rows
    assert rows["p_S uncertainty"] == "not available"


def test_numbers_and_ages_from_files_never_raise():
    assert number(None, 2) == "?" and number("x", 1) == "?" and number(1, 2) == "1.00"
    assert age_text(None) == age_text("not a date") == "age unknown"
    assert age_text("2020-01-01T00:00:00Z").endswith("days old")


def test_the_age_of_a_calibration_file(tmp_path):
    f = tmp_path / "calibration.json"
    f.write_text('{"created_utc": "2020-01-01T00:00:00Z"}')
    assert calibration_age_text(f).endswith("days old")
    f.write_text("not json")
    assert calibration_age_text(f) == "age unknown"
    assert calibration_age_text(tmp_path / "missing.json") == "age unknown"


def test_the_clutter_line_names_the_poses_and_the_shares():
    from echogui.workflow.report import clutter_text

    assert clutter_text([], 20) == ""
    clutter = [{"pose": k, "share": s, "other_surfaces": o, "edge": e, "sector_returns": n}
               for k, s, o, e, n in ((0, 0.10, 50, 10, 600), (3, 0.40, 230, 10, 600), (7, 0.05, 20, 10, 600))]
    text = clutter_text(clutter, 20, most=2)
    assert text.startswith("Clutter set aside in 3 of 20 poses: 18 % of their returns (300 on other surfaces, "
                           "30 at the board's edges)")
    assert text.endswith("most in pose 4 40 %, pose 1 10 % and 1 more")


def test_the_surface_line_says_how_far_the_returns_moved():
    from echogui.core.preprocessing import Stage
    from echogui.workflow.report import surface_text

    st = Stage("surface", np.zeros((1234, 3)), 1234, 0.1,
               {"median_distance_m": 0.0021, "median_sigma_m": 0.0028, "dropped": 17})
    assert surface_text(st) == ("Denoised surface: 1,234 returns moved onto the fitted skin, by 2.1 mm median "
                                "(local noise 2.8 mm); 17 off the surface dropped")
    assert surface_text(Stage("body", np.zeros((1, 3)), 1, 0.0)) == ""


def test_the_calibration_report_in_words(tmp_path):
    from echogui.core.calibration import CalibrationParams, calibrate, save_calibration, synth
    from echogui.workflow.report import calibration_report_lines, degeneracy_findings, stored_rms_text

    poses = synth.plan_lidar_poses(synth.Board(), 12, seed=3)
    res = calibrate(synth.simulate_capture(synth.default_mount_T_C_L(), lidar_poses_B=poses, seed=5),
                    CalibrationParams())
    lines = calibration_report_lines(res)
    assert lines[0].startswith("<b>Overall RMS") and f"{res.n_poses_used} poses" in lines[0]
    assert lines[1].startswith("σ translation") and lines[-1].startswith("Pose diversity: ")
    assert degeneracy_findings({"ok": False, "advice": "tilt more"}) == ["tilt more"]
    assert degeneracy_findings({"findings": ["a", "b"]}) == ["a", "b"] and degeneracy_findings({}) == []
    save_calibration(tmp_path / "c.json", res)
    assert stored_rms_text(tmp_path / "c.json") == f"residual {1000 * res.overall_rms_m:.2f} mm RMS"
    (tmp_path / "bad.json").write_text("{")
    assert stored_rms_text(tmp_path / "bad.json") == "unreadable"
