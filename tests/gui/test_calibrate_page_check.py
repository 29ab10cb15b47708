"""The Calibrate page's quick check on the live simulated world: a stored calibration that still
fits is reused (shown with its age and residual, the step done), and after the LiDAR was moved
on its holder the check rejects it and the step waits for a full calibration."""

from __future__ import annotations

import numpy as np
import pytest

from echogui.workflow.steps import StepState

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900), pytest.mark.xdist_group("live_world")]


@pytest.fixture
def stored_path(tmp_path):
    from echogui.core.calibration import CalibrationParams, calibrate, save_calibration
    from echogui.devices.sim.capture import SimOptions, simulate_calibration

    capture, _truth = simulate_calibration(SimOptions())
    path = tmp_path / "previous" / "calibration.json"
    path.parent.mkdir()
    save_calibration(path, calibrate(capture, CalibrationParams()))
    return path


def _check(cal, qtbot):
    cal.last_check = None
    assert cal.check_button.isEnabled()
    cal.check_button.click()
    qtbot.waitUntil(lambda: cal.last_check is not None or "calibrate" in cal.controller.failures, timeout=120_000)
    assert cal.last_check is not None, cal.controller.failures
    qtbot.waitUntil(lambda: not cal.busy, timeout=10_000)
    return cal.last_check


def test_the_check_reuses_a_calibration_that_fits_and_refuses_it_after_the_lidar_moved(window, qtbot, stored_path):
    c, wz = window.controller, window.wizard
    window.settings.last_calibration = str(stored_path)
    window.apply_settings(window.settings)
    connect = window.pages["connect"]
    connect.connect_button.click()
    qtbot.waitUntil(lambda: c.connected or "connect" in c.failures, timeout=90_000)
    assert c.connected, c.failures
    assert wz.next() and wz.current_step == "calibrate"
    cal = window.pages["calibrate"]
    assert "residual" in cal.last_label.text() and "old" in cal.last_label.text()  # its age and residual
    assert not cal.check_button.isEnabled()  # the board must be confirmed first
    cal.board_placed.setChecked(True)

    check = _check(cal, qtbot)
    assert check.passed, check.summary()
    assert c.calibration is not None and "checked" in c.calibration_source
    assert wz.state("calibrate") == StepState.DONE
    assert "Quick check passed" in cal.check_label.text()
    assert c.session.has("calibration") and c.session.has("calibration_check")
    window.grab().save(str(stored_path.parent / "calibrate-check-passed.png"))

    assert "T_C_L_true" in c.devices.world.command("mount 0 0 0 0.5 0 0")  # a knock: 0.5 deg
    errors = []
    c.error.connect(lambda title, text: errors.append(title))
    check = _check(cal, qtbot)
    assert not check.passed and "moved" in check.reason
    assert c.calibration is None and wz.state("calibrate") != StepState.DONE
    assert "Quick check failed" in cal.check_label.text()
    assert errors and "no longer fits" in errors[-1]
    assert cal.run_button.isEnabled()  # a full calibration is what is left
    assert np.isfinite(check.offset_m)
