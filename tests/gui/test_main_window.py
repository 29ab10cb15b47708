"""The shell: opens and closes cleanly, gates steps, STOP everywhere, settings persist."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QApplication

from echogui.workflow.steps import STEPS, StepState
from gui_helpers import known_cloud, make_session, pose_dict


@dataclass
class StandInCalibration:
    """Just the CalibrationResult fields the GUI reads (core.calibration may not exist yet)."""

    T_C_L: np.ndarray = field(default_factory=lambda: np.eye(4))
    per_pose_rms_m: np.ndarray = field(default_factory=lambda: np.full(20, 0.0018))
    residuals_m: np.ndarray = field(default_factory=lambda: np.random.default_rng(0).normal(0, 0.0018, 2000))
    overall_rms_m: float = 0.00182
    sigma_translation_m: np.ndarray = field(default_factory=lambda: np.array([0.0009, 0.001, 0.0011]))
    sigma_rotation_deg: np.ndarray = field(default_factory=lambda: np.array([0.1, 0.15, 0.18]))
    n_poses_used: int = 20
    n_inliers: int = 2000
    degeneracy: dict = field(default_factory=lambda: {"ok": True, "findings": []})
    outlier_poses: list = field(default_factory=list)
    residual_sample: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))

    def clutter_poses(self, min_share: float = 0.02) -> list:
        return []


def raw_cloud(points):
    from echogui.core.reconstruction import RawCloud

    n = len(points)
    return RawCloud(points, np.zeros(n, np.int8), np.zeros(n), np.full(n, 180.0), np.full(n, 0.3))


def test_window_opens_and_closes_without_leaks(window, qtbot):
    assert window.isVisible()
    assert window.wizard.current_step == "connect"
    assert window.viewport.has_layer("bed")
    assert window.stop_button.isVisible()
    # closing is what the no_leaks fixture then checks (threads, timers, render windows)


def test_step_gating_follows_prerequisites(window, qtbot):
    wz, c = window.wizard, window.controller
    assert wz.state("connect") == StepState.READY
    for step in STEPS[1:]:
        assert wz.state(step) == StepState.LOCKED, step
        assert not wz.go_to(step)
        assert wz.current_step == "connect"
    assert not wz.next_button.isEnabled()

    c.set_calibration(StandInCalibration(), save=False)
    assert wz.state("calibrate") == StepState.DONE
    assert wz.state("sweeps") == StepState.LOCKED  # a calibration alone does not connect the robot

    c.set_raw_cloud(raw_cloud(known_cloud()), save=False)
    assert wz.state("sweeps") == StepState.DONE
    assert wz.state("estimate") == StepState.READY
    assert wz.state("marker") == StepState.LOCKED  # evaluation mode is off by default
    assert wz.state("review") == StepState.LOCKED
    assert wz.go_to("estimate")

    c.settings.evaluation_mode = True
    c.changed.emit()
    assert wz.state("marker") == StepState.READY

    c.pose = pose_dict()
    c.changed.emit()
    assert wz.state("estimate") == StepState.DONE
    assert wz.state("review") == StepState.READY
    assert wz.next()
    assert wz.current_step == "review"

    c.set_failed("estimate", "did not converge")
    assert wz.state("estimate") == StepState.FAILED
    assert "did not converge" in wz._items["estimate"].toolTip()

    # a new raw cloud invalidates the pose: Review locks again
    c.set_raw_cloud(raw_cloud(known_cloud()), save=False)
    assert wz.state("review") == StepState.LOCKED


def _activate(window, qtbot):
    window.activateWindow()
    window.raise_()
    qtbot.waitUntil(lambda: QApplication.activeWindow() is window, timeout=3000)


def test_stop_shortcuts_and_button_in_every_step(window, qtbot, tmp_path):
    c = window.controller
    window.settings.evaluation_mode = True
    make_session(tmp_path / "s")
    assert window.open_session(next((tmp_path / "s").iterdir()))
    c.set_calibration(StandInCalibration(), save=False)
    _activate(window, qtbot)
    for step in STEPS:
        assert window.wizard.go_to(step), step
        target = QApplication.focusWidget() or window.wizard.current_page
        for key in (Qt.Key_Escape, Qt.Key_Space):
            with qtbot.waitSignal(window.stop_requested, timeout=1000):
                qtbot.keyClick(target, key)
        with qtbot.waitSignal(window.stop_requested, timeout=1000):
            qtbot.mouseClick(window.stop_button, Qt.LeftButton)
    assert c.stop_event.is_set()
    assert "STOP" in window.statusBar().currentMessage()


def test_stop_works_while_an_error_message_is_shown(window, qtbot):
    _activate(window, qtbot)
    window.show_error("Something failed", "details")
    assert window.error_boxes
    with qtbot.waitSignal(window.stop_requested, timeout=1000):
        qtbot.keyClick(window, Qt.Key_Escape)


def test_a_second_error_joins_the_dialog_on_screen(window, qtbot):
    _activate(window, qtbot)
    window.show_error("LiDAR not responding", "serial port vanished")
    window.show_error("Sweeps stopped early", "LiDAR lost. The 5,000 points captured so far are kept")
    window.show_error("Sweeps stopped early", "LiDAR lost. The 5,000 points captured so far are kept")
    shown = [b for b in window.error_boxes if b.isVisible()]
    assert len(shown) == 1  # one dialog, not a stack the operator must click through
    box = shown[0]
    assert "serial port vanished" in box.text() and box.text().count("5,000 points") == 1
    assert box.windowTitle() == "LiDAR not responding (+1 more)"
    assert "Sweeps stopped early" in window.banner_label.text()  # the banner shows the latest
    box.close()
    qtbot.waitUntil(lambda: not window.error_boxes)
    window.show_error("Robot connection lost", "no data")  # after it is closed: a new dialog
    assert len(window.error_boxes) == 1 and window.error_boxes[0].windowTitle() == "Robot connection lost"


def test_settings_persist_between_instances(qtbot, settings):
    from echogui.gui.main_window import MainWindow
    from echogui.gui.settings import SettingsDialog, load_settings

    w = MainWindow(settings, with_viewport=False)
    qtbot.addWidget(w)
    dlg = SettingsDialog(w.settings, w)
    qtbot.addWidget(dlg)
    dlg.profile.setCurrentIndex(1)
    dlg.serial_port.setText("/dev/ttyUSB7")
    dlg.robot_host.setText("10.0.0.42")
    dlg.clearance.setValue(120.0)
    dlg.sweep_speed.setValue(15.0)
    dlg.move_speed.setValue(40.0)
    assert dlg.serial_port.isEnabled()
    w.apply_settings(dlg.result_settings())
    w.close()

    again = load_settings()
    assert (again.profile, again.serial_port, again.robot_host) == ("hardware", "/dev/ttyUSB7", "10.0.0.42")
    assert (again.clearance_mm, again.sweep_speed_mm_s, again.move_speed_mm_s) == (120.0, 15.0, 40.0)
    w2 = MainWindow(again, with_viewport=False)
    qtbot.addWidget(w2)
    assert "10.0.0.42" in w2.pages["connect"].profile_label.text()
    w2.close()


def test_default_speeds_come_from_one_place(qtbot, settings):
    """The sweep speed the app plans with is the bedside speed (10 mm scan lines; the accuracy
    benchmarks keep the planner's 50 mm/s); a 0 in the transfer and revolution settings is
    devices.acquisition's default (transfers at the gate's ceiling), and the dialog says which
    number."""
    from echogui.core.planning import BEDSIDE_SWEEP_SPEED_M_S, DEFAULT_SWEEP_SPEED_M_S, SCAN_HZ, sweep_paths
    from echogui.devices.acquisition import AcquisitionParams
    from echogui.devices.safety import SafetyConfig
    from echogui.gui.settings import SettingsDialog
    from echogui.workflow.settings import AppSettings

    s = AppSettings()
    assert s.sweep_speed_mm_s == 1000 * BEDSIDE_SWEEP_SPEED_M_S == 100.0
    assert 1000 * BEDSIDE_SWEEP_SPEED_M_S / SCAN_HZ == 10.0  # mm between scan lines
    import inspect

    assert inspect.signature(sweep_paths).parameters["speed_m_s"].default == DEFAULT_SWEEP_SPEED_M_S
    assert s.acquisition_params() == AcquisitionParams()
    d, gate = AcquisitionParams(), SafetyConfig()
    assert d.revolutions_per_pose == 15
    assert (d.move_speed_m_s, d.move_acc_m_s2) == (gate.max_tcp_speed_m_s, gate.max_tcp_acc_m_s2)
    assert (d.joint_speed_rad_s, d.joint_acc_rad_s2) == (gate.max_joint_speed_rad_s, gate.max_joint_acc_rad_s2)
    dlg = SettingsDialog(s)
    qtbot.addWidget(dlg)
    assert dlg.transfer_speed.specialValueText() == "default (250 mm/s)"
    assert dlg.revolutions.specialValueText() == "default (15 rev)"
    assert dlg.sweep_speed.value() == 100.0


def test_excepthook_shows_a_dialog_not_a_traceback(window, qtbot):
    import sys

    from echogui.gui.app import install_excepthook

    old = sys.excepthook
    try:
        install_excepthook(window)
        try:
            raise ValueError("boom in a slot")
        except ValueError:
            sys.excepthook(*sys.exc_info())
    finally:
        sys.excepthook = old
    assert window.banner.isVisible()
    assert "boom in a slot" in window.banner_label.text()
    assert any("boom in a slot" in b.text() for b in window.error_boxes)


def test_calibrate_page_shows_the_report(window, qtbot):
    c = window.controller
    c.set_calibration(StandInCalibration(), save=False)
    assert window.wizard.go_to("calibrate")
    page = window.pages["calibrate"]
    assert "1.82 mm" in page.report.text()
    assert "σ rotation" in page.report.text()
    assert len(page.plots.ax_rms.patches) == 20  # one bar per pose
    assert len(page.plots.ax_hist.patches) == 60  # the histogram's bins
