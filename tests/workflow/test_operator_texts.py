"""What the pages show and decide without a widget (moved out of gui/): the sweeps' verdicts and
outcome, the status lines, the LiDAR and profile as Connect names them, the stored settings, the
wizard's Back/Next, the manual fallback's hint, the Review page's pose table."""

from types import SimpleNamespace

import numpy as np
import pytest

from echogui.core.geometry import make_T
from echogui.core.planning import SweepPath
from echogui.devices.lidar.samples import LidarHealth, LidarInfo
from echogui.workflow.connect import DeviceSet
from echogui.workflow.manual import pick_hint, replaced_estimate
from echogui.workflow.preview import MotionPreview, PlannedPath
from echogui.workflow.report import pose_html
from echogui.workflow.settings import AppSettings, stored_settings
from echogui.workflow.status import LidarStatus, RobotStatus, lidar_line, robot_line, short, tcp_text
from echogui.workflow.steps import neighbour
from echogui.workflow.sweeps import PlannedSweeps, SweepRun


def _plan():
    paths = [SweepPath(make_T(np.eye(3), [0, 0, 0]), make_T(np.eye(3), [0, 0.3, 0]), 0.1),
             SweepPath(make_T(np.eye(3), [0.1, 0, 0]), make_T(np.eye(3), [0.1, 0.25, 0]), 0.05)]
    return PlannedSweeps(paths, [(True, []), (False, ["below the head plane", "too fast"])], [None, None])


def test_the_sweeps_plan_in_words_and_as_drawn():
    plan = _plan()
    assert plan.summary_lines() == ["Sweep 1: 300 mm at 100 mm/s — approved",
                                    "Sweep 2: 250 mm at 50 mm/s — REFUSED: below the head plane; too fast"]
    refused = MotionPreview([], False, ["the move to sweep 2 leaves the box", "other"])
    assert plan.summary_lines(refused)[-1] == "REFUSED: the move to sweep 2 leaves the box"
    ok = SimpleNamespace(reasons=[], motions=[object(), object()], approved=True, duration_s=12.4)
    assert plan.summary_lines(ok)[-1].startswith("With the transfers: 2 motions, about 12 s")
    (a0, b0, ok0), (_, b1, ok1) = plan.ends()
    assert ok0 and not ok1 and np.allclose(b0, [0, 0.3, 0]) and np.allclose(b1, [0.1, 0.25, 0])


def test_how_the_sweeps_ended():
    cloud = SimpleNamespace(points=np.zeros((1234, 3)))
    done = SweepRun(cloud, True, None)
    assert done.outcome_text() == "Sweeps complete: 1,234 points." and done.fault is None
    aborted = SweepRun(cloud, False, None, "stopped by the operator")
    assert aborted.fault is None and aborted.outcome_text().endswith("(1,234 points). stopped by the operator")
    lost = SweepRun(None, False, None, "LiDAR lost")
    assert lost.fault == "LiDAR lost" and lost.n_points == 0


def test_status_lines():
    assert lidar_line(None, None).level == "off"
    line = lidar_line(LidarStatus(True, True, 5000.0, 600.0), "Good")
    assert (line.level, line.text, line.tooltip) == ("ok", "health Good, scanning 5.0 kS/s, 10.0 Hz", None)
    assert lidar_line(LidarStatus(True), None) == type(line)("warn", "health ?, idle")
    lost = lidar_line(LidarStatus(False, error="x" * 60), "good")
    assert lost.level == "bad" and lost.text == "x" * 47 + "…" and lost.tooltip == "x" * 60
    assert robot_line(RobotStatus(True, "RUNNING", "NORMAL")).text == "mode RUNNING, safety NORMAL"
    assert robot_line(RobotStatus(True, "RUNNING", "PROTECTIVE_STOP")).level == "bad"
    assert robot_line(RobotStatus(False)).text == "lost" and short("abc", 2) == "a…"
    T = make_T(np.eye(3), [0.1, -0.2, 0.3])
    assert tcp_text(T) == "(100.0, -200.0, 300.0) mm  rotvec (0.0, 0.0, 0.0)°"


def test_connect_names_the_lidar_and_the_profile():
    d = DeviceSet(None, None, None, "/dev/ttyUSB0", LidarInfo(65, 1, 2, 18, bytes(range(16))), LidarHealth(2, 7),
                  None, None)
    text = d.lidar_text()
    assert text.startswith("/dev/ttyUSB0 — model 65, firmware 1.02, hardware 18, serial ")
    assert text.endswith("; health error (error code 7)")
    assert AppSettings(phantom="tune:3:1").profile_text() == "simulated world (subject tune:3:1)"
    assert AppSettings(profile="hardware").profile_text() == "hardware — LiDAR auto-detect, robot 192.168.1.10"


def test_stored_settings_take_each_field_type_and_survive_bad_values():
    s = stored_settings({"evaluation_mode": "true", "clearance_mm": "120.5", "recent_sessions": "/a",
                         "phantom": 3, "standoff_mm": "not a number", "profile": "robotic"})
    assert s.evaluation_mode is True and s.clearance_mm == 120.5 and s.recent_sessions == ["/a"]
    assert s.phantom == "3" and s.standoff_mm == AppSettings().standoff_mm and s.profile == "simulated"
    assert stored_settings({"recent_sessions": ""}).recent_sessions == []
    assert stored_settings({}) == AppSettings()


@pytest.mark.parametrize("current, direction, locked, want", [
    ("sweeps", +1, {"marker"}, "estimate"),  # the optional step is jumped over
    ("estimate", -1, {"marker"}, "sweeps"),
    ("connect", +1, {"calibrate"}, None),  # a locked step is not
    ("connect", -1, set(), None),
    ("review", +1, set(), None),
])
def test_back_and_next(current, direction, locked, want):
    assert neighbour(current, direction, lambda s: s not in locked) == want


def test_the_manual_fallback_says_what_to_do_and_what_it_replaces():
    est, manual = {"method": "ours", "converged": True}, {"method": "manual", "probe_point_m": [0.1, 0.2, 0.3]}
    assert replaced_estimate(None, est) is est and replaced_estimate(None, manual) is None
    assert replaced_estimate(est, manual) is est
    assert pick_hint(None, True, True).startswith("Click the target")
    assert "(100.0, 200.0, 300.0) mm" in pick_hint(manual, False, True)
    assert "did not converge" in pick_hint({"converged": False}, False, True)
    assert pick_hint(None, False, True).startswith("If the estimate fails")
    assert pick_hint(est, False, True).startswith("If you disagree")


def test_the_review_table_marks_a_manual_target_and_no_convergence():
    pose = {"probe_point_m": [0.05, 0.2, 0.3], "probe_normal": [0, 0, 1.0],
            "probe_pose": make_T(np.diag([1.0, -1.0, -1.0]), [0.05, 0.2, 0.3]).tolist(), "template": "male",
            "scale": 1.0, "fitness": 0.9, "converged": False}
    html = pose_html(pose, None)
    assert html.startswith("<table>") and "x 50.0  y 200.0  z 300.0 mm" in html and "NOT converged" in html
    assert "MANUAL" not in html
    assert "<b>MANUAL</b>" in pose_html({**pose, "method": "manual", "converged": True}, None)


def test_plan_view_holds_the_arm_at_both_ends_and_the_extra_points():
    from echogui.core import kinematics as kin
    from echogui.drawing.robot import plan_view, skeleton

    q0 = np.array(kin.HOME_Q, float)
    paths = [PlannedPath(np.stack([q0, q0 + 0.2]), True), PlannedPath(np.zeros((0, 6)), False)]
    show, radius = plan_view(paths, [1.0, 0.0, 0.0])
    assert len(show) == 2 * len(skeleton(q0)) + 1 and np.allclose(show[-1], [1.0, 0.0, 0.0])
    assert radius == pytest.approx(max(0.4, 0.9 * float(np.ptp(show, axis=0).max())))
