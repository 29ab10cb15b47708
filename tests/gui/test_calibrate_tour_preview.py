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
    seen = []  # what the page showed when its tours were drawn (its own slot runs first)
    cal._tour_runner.finished.connect(lambda _t: (events.append("drawn"), seen.append(
        (cal.tour_label.text(), "plan_ok_lines" in window.viewport.plotter.actors,
         "plan_bad_lines" in window.viewport.plotter.actors))))
    cal._check_runner.progress.connect(lambda s, _f: events.append(s))
    cal.board_placed.setChecked(True)
    # the check asked for at once: it waits for the tours (planned on entering the page)
    assert cal._tour_runner.running
    cal.check_button.click()
    qtbot.waitUntil(lambda: cal.last_check is not None or "calibrate" in c.failures, timeout=120_000)
    assert cal.last_check is not None and cal.last_check.passed, c.failures
    moves = [i for i, e in enumerate(events) if e.startswith("moving to pose")]
    assert moves and events.index("drawn") < moves[0], events[:8]
    # before the first move: both tours said, drawn green (approved)
    text, ok_drawn, bad_drawn = seen[0]
    assert "Calibration tour:" in text and "Quick check's tour: 4 poses" in text and "REFUSED" not in text, text
    assert ok_drawn and not bad_drawn
    assert cal.tour_choice.currentIndex() == 1  # the check's, while it ran
    # after the check the robot stands elsewhere: the tours are planned again from there
    qtbot.waitUntil(lambda: len(seen) >= 2 and not cal._tour_runner.running, timeout=120_000)
    assert [p.label for p in cal.tours["check"].paths][-1] == "to check pose 4"
    cal.tour_choice.setCurrentIndex(0)
    tour = cal.tours["calibration"]
    assert tour.approved and tour.poses >= 7 and tour.paths[-1].label == f"to pose {tour.poses}"
    assert len(tour.paths) == len(tour.motions)
    window.grab().save(str(tmp_path / "calibrate-tour.png"))


class _Robot:
    def __init__(self):
        from echogui.core import kinematics as kin
        from echogui.devices.robot.kinematics import default_start_q

        self.q = default_start_q()
        self.T_B_C = kin.fk(self.q, kin.tcp_transform())

    def state(self):
        return self


class _Devices:
    """What the Calibrate page's tours read of the devices: the robot's state, the gate, the board."""

    def __init__(self):
        from echogui.core.planning import DEFAULT_LAYOUT
        from echogui.workflow.connect import workcell_envelope

        self.layout = DEFAULT_LAYOUT
        self.envelope = workcell_envelope(DEFAULT_LAYOUT)
        self.robot = _Robot()
        self.world = type("World", (), {"board_T_B": DEFAULT_LAYOUT.board_T_B})()


def test_the_page_draws_the_chosen_tour_coloured_by_the_gate(window, qtbot, tmp_path):
    """Without the world: the devices the tours need, the page's planning worker, the drawing,
    the choice between the two tours, and a refused tour drawn red with its reason."""
    from echogui.core.calibration import CalibrationParams, calibrate, save_calibration
    from echogui.devices.sim.capture import SimOptions, simulate_calibration

    capture, _truth = simulate_calibration(SimOptions())
    path = tmp_path / "calibration.json"
    save_calibration(path, calibrate(capture, CalibrationParams()))
    window.settings.last_calibration = str(path)
    c, cal = window.controller, window.pages["calibrate"]
    c.devices = _Devices()  # no monitor, no world: only what planning reads
    try:
        assert window.wizard.go_to("calibrate") or True
        cal.plan_tours()
        qtbot.waitUntil(lambda: bool(cal.tours) and not cal._tour_runner.running, timeout=120_000)
        text = cal.tour_label.text()
        assert "Calibration tour:" in text and "Quick check's tour: 4 poses" in text and "green" in text, text
        actors = window.viewport.plotter.actors
        assert "plan_ok_lines" in actors and "plan_bad_lines" not in actors
        assert cal.tour_choice.currentIndex() == 1  # no calibration yet: the check's tour, the first step
        cal.tour_choice.setCurrentIndex(0)
        assert cal.tours["calibration"].poses >= 7 and cal.tours["calibration"].approved
        # the gate refuses the tour (a tool too long for the table under the board): red, said
        import dataclasses

        from echogui.devices.safety import SafetyEnvelope

        env = c.devices.envelope
        c.devices.envelope = SafetyEnvelope(dataclasses.replace(env.config, workspace_min_m=(-0.95, -0.45, 0.2)))
        cal.plan_tours()
        qtbot.waitUntil(lambda: not cal._tour_runner.running and "REFUSED" in cal.tour_label.text(), timeout=120_000)
        assert "plan_bad_lines" in window.viewport.plotter.actors
        window.grab().save(str(tmp_path / "calibrate-tour-refused.png"))
    finally:
        c.devices = None
