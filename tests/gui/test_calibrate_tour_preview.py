"""The Calibrate page draws the calibration tour and the quick check's 4 poses before either
runs: the arm's swept envelope in the 3D view, coloured by the gate's verdict, with a line for
each tour; a start asked for while they are being planned waits for the drawing."""

from __future__ import annotations

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900), pytest.mark.xdist_group("live_world")]


def test_the_tours_are_drawn_before_the_robot_moves(window, qtbot, tmp_path):
    from echogui.core.calibration import CalibrationParams, calibrate, save_calibration
    from echogui.devices.sim.capture import SimOptions, simulate_calibration

    capture, _truth = simulate_calibration(SimOptions())
    path = tmp_path / "previous" / "calibration.json"
    path.parent.mkdir()
    save_calibration(path, calibrate(capture, CalibrationParams()))
    c, wz = window.controller, window.wizard
    window.settings.last_calibration = str(path)
    window.apply_settings(window.settings)
    window.pages["connect"].connect_button.click()
    qtbot.waitUntil(lambda: c.connected or "connect" in c.failures, timeout=90_000)
    assert c.connected, c.failures
    assert wz.next() and wz.current_step == "calibrate"
    cal = window.pages["calibrate"]
    events = []
    cal._tour_runner.finished.connect(lambda _t: events.append("drawn"))
    cal._check_runner.progress.connect(lambda s, _f: events.append(s))
    cal.board_placed.setChecked(True)
    # the check asked for at once: it waits for the tours (planned on entering the page)
    assert cal._tour_runner.running
    cal.check_button.click()
    qtbot.waitUntil(lambda: cal.last_check is not None or "calibrate" in c.failures, timeout=120_000)
    assert cal.last_check is not None and cal.last_check.passed, c.failures
    moves = [i for i, e in enumerate(events) if e.startswith("moving to pose")]
    assert moves and events.index("drawn") < moves[0], events[:8]
    # both tours said, the check's drawn while it ran: green, approved
    text = cal.tour_label.text()
    assert "Calibration tour:" in text and "Quick check's tour: 4 poses" in text and "REFUSED" not in text, text
    assert cal.tour_choice.currentIndex() == 1
    assert "plan_ok_lines" in window.viewport.plotter.actors and "plan_bad_lines" not in window.viewport.plotter.actors
    assert [p.label for p in cal.tours["check"].paths][-1] == "to check pose 4"
    # after the check the robot stands elsewhere: the tours are planned again from there
    qtbot.waitUntil(lambda: not cal._tour_runner.running and cal.tours, timeout=60_000)
    cal.tour_choice.setCurrentIndex(0)
    tour = cal.tours["calibration"]
    assert tour.approved and tour.poses >= 7 and tour.paths[-1].label == f"to pose {tour.poses}"
    assert len(tour.paths) == len(tour.motions)
    window.grab().save(str(tmp_path / "calibrate-tour.png"))
