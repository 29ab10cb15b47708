"""Estimate in its worker process (reprocess offline with other parameters); device faults."""

from __future__ import annotations

import json

import numpy as np

from echogui.workflow.steps import StepState
from gui_helpers import make_session, simulated_session


def test_reprocess_offline_with_changed_parameters(window, qtbot, tmp_path):
    s = simulated_session(tmp_path / "sessions")
    assert window.open_session(s.path)
    assert window.wizard.go_to("estimate")
    page, c = window.pages["estimate"], window.controller
    page.template.setCurrentText("female")
    assert page.run_button.isEnabled()
    page.run_button.click()
    assert page.busy and page.cancel_button.isEnabled()
    qtbot.waitUntil(lambda: not page.busy, timeout=120000)
    assert c.pose is not None, c.failures
    assert c.pose["template"] == "female"
    assert len(page._stage_rows) >= 3  # progress per stage was shown
    assert "fitness" in page.results.text() and "Timings" in page.results.text()
    # the denoised surface (the estimate's: the returns projected onto the trimmed Poisson
    # surface, core.estimate.ESTIMATE_PREPROCESS): what it did, and its layer in the 3D view
    assert "Denoised surface:" in page.results.text() and "off the surface dropped" in page.results.text()
    assert page.toggles["preprocessed"].text() == "denoised surface"
    saved = json.loads((s.path / "session.json").read_text())["files"]["pose"]
    assert saved["params"]["template"] == "female"
    # simulated profile: the world's patient is a shipped body, so it is left out of the atlases
    assert saved["params"]["exclude_subject"] == "male_stocky"
    info = c.pose["registration_info"]
    assert info["shape_model"]["excluded"] == ["male_stocky"] and "male_stocky" not in info["shape_model"]["bodies"]
    assert "chest shape model" in page.results.text() and "Predicted error" in page.results.text()
    assert window.viewport.has_layer("shape_model") == bool(info["shape_model"]["used"])
    assert (s.path / "clean.ply").is_file()
    for layer in ("preprocessed", "aligned_template", "probe"):
        assert window.viewport.has_layer(layer), layer
    page.toggles["aligned_template"].setChecked(False)
    assert not window.viewport.is_visible("aligned_template")
    page.toggles["aligned_template"].setChecked(True)
    assert window.viewport.is_visible("aligned_template")
    assert window.wizard.state("review") != StepState.LOCKED


def test_cancel_estimate(window, qtbot, tmp_path):
    s = make_session(tmp_path / "sessions", points=np.random.default_rng(0).normal(0, 0.1, (20000, 3)),
                     with_pose=False)
    assert window.open_session(s.path)
    window.wizard.go_to("estimate")
    page = window.pages["estimate"]
    page.run_button.click()
    qtbot.wait(300)
    with qtbot.waitSignal(page._runner.done, timeout=15000):
        page.cancel_button.click()
    assert window.controller.pose is None
    assert page.run_button.isEnabled()


def test_device_faults_give_one_clear_message_each(window, qtbot):
    from echogui.workflow.status import DeviceStatus, LidarStatus, RobotStatus

    c = window.controller  # snapshots are fed in by hand (no devices: the monitor would poll them)
    robot = RobotStatus(True, "RUNNING", "NORMAL", T_B_C=np.eye(4))
    ok = DeviceStatus(0.0, LidarStatus(True, scanning=False), robot)
    c.show_status(ok)
    assert not window.banner.isVisible()
    unplugged = DeviceStatus(0.1, LidarStatus(False, error="serial port vanished"), robot)
    c.show_status(unplugged)
    assert window.banner.isVisible() and "LiDAR" in window.banner_label.text()
    assert "unplugged" in window.banner_label.text()
    n = len(window.error_boxes)
    c.show_status(unplugged)  # the same fault at the next poll: no second dialog
    assert len(window.error_boxes) == n
    pstop = DeviceStatus(0.2, ok.lidar, RobotStatus(True, "RUNNING", "PROTECTIVE_STOP", protective_stop=True,
                                                    T_B_C=np.eye(4)))
    c.show_status(pstop)
    assert "Protective stop" in window.banner_label.text()
    assert "PROTECTIVE_STOP" in window.status_area.robot.text()
    assert window.pages["connect"].recover_button.isVisibleTo(window.pages["connect"])  # a way out is offered
    # the app stays usable: STOP still works
    with qtbot.waitSignal(window.stop_requested, timeout=1000):
        window.stop_button.click()
