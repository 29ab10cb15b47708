"""The Sweeps page's first look: the pass drawn with the gate's verdict and confirmed before it
moves, what it found shown, the sweeps planned over it; skipped for the default sweeps; and a
first look that finds nothing plausible says so and keeps the default sweeps."""

from __future__ import annotations

import numpy as np
import pytest

from echogui.core import planning

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900), pytest.mark.xdist_group("live_world")]


def test_a_first_look_finds_a_patient_off_the_marks_and_the_sweeps_follow(window, qtbot, tmp_path):
    from test_flow import _connect, _fast, _reuse_calibration

    c = window.controller
    _fast(window)
    window.settings.phantom = "tune:0:0"  # 13 cm toward the feet of the bed's marks
    window.apply_settings(window.settings)
    _connect(window, qtbot)
    _reuse_calibration(window, tmp_path)
    assert window.wizard.go_to("sweeps")
    sw = window.pages["sweeps"]
    assert "First look" in sw.chest_label.text() and sw.look_button.isEnabled()
    sw.look_button.click()
    qtbot.waitUntil(lambda: sw.look_box is not None or "REFUSED" in sw.verdict.text(), timeout=60_000)
    assert sw.look_box is not None, sw.verdict.text()
    assert "First look: one pass" in sw.verdict.text() and "approved" in sw.verdict.text()
    assert "plan_ok_lines" in window.viewport.plotter.actors  # the arm's swept envelope, green
    assert not sw.look_button.isEnabled()  # while the question is open
    window.grab().save(str(tmp_path / "first-look-planned.png"))
    sw.look_confirm_button.click()
    qtbot.waitUntil(lambda: sw.look is not None or "sweeps" in c.failures, timeout=120_000)
    assert sw.look is not None and sw.look.found, (c.failures, sw.look and sw.look.message)
    assert "first look found" in sw.chest_label.text() and "s of robot time" in sw.chest_label.text()
    assert window.viewport.has_layer("first_look")
    assert c.session.has("first_look") and c.session.has("first_look_capture")
    # the sweeps are planned over what it found at once, their lengths shown
    qtbot.waitUntil(lambda: sw.plan is not None, timeout=60_000)
    assert sw.plan.chest is sw.looked and sw.plan.all_approved, sw.verdict.text()
    assert sw.verdict.text().count("approved") >= 2 and "Sweep 1:" in sw.verdict.text()
    nominal_start = planning.sweep_paths(planning.chest_region(), planning.NOMINAL_T_C_L)[0].T_start
    assert np.asarray(sw.plan.paths[0].T_start)[1, 3] < nominal_start[1, 3] - 0.05  # moved with the patient
    window.grab().save(str(tmp_path / "first-look-found.png"))
    # skipped: the default sweeps
    assert sw.forget_button.isEnabled()
    sw.forget_button.click()
    assert sw.looked is None and "default sweeps" in sw.chest_label.text() and sw.plan is None


def test_a_first_look_that_finds_nothing_keeps_the_default_sweeps(window, qtbot):
    from echogui.workflow.first_look import FirstLook, found_text

    sw = window.pages["sweeps"]
    look = FirstLook(None, found_text(None, "no trunk on the bed"), np.zeros((0, 3)), 4.2, 2.6, {})
    sw._on_looked(look)
    text = sw.chest_label.text()
    assert "nothing plausible (no trunk on the bed)" in text and "default sweeps" in text and "4.2 s" in text
    assert sw.looked is None and sw.look is look
