"""Estimate through the warm estimator the app starts at launch: a scan that arrives (here: a
session opened) is preprocessed at once, so Run costs only the rest, with the same pose."""

from __future__ import annotations

import pytest

from gui_helpers import simulated_session

pytestmark = pytest.mark.timeout(400)


@pytest.fixture
def warm_window(qtbot, settings):
    from echogui.gui.main_window import MainWindow
    from echogui.workflow.estimator_service import EstimatorService

    service = EstimatorService().start()
    w = MainWindow(settings, estimator=service)  # the window closes the service
    w.show()
    qtbot.waitExposed(w)
    assert service.wait_ready(180.0)
    yield w
    w.close()
    w.deleteLater()


def _run(window, qtbot) -> dict:
    page, c = window.pages["estimate"], window.controller
    before = c.pose
    page.run_button.click()
    qtbot.waitUntil(lambda: not page.busy and c.pose is not before, timeout=180_000)
    assert c.pose is not None, c.failures
    return c.pose


def test_a_scan_is_preprocessed_as_it_arrives_and_run_starts_from_it(warm_window, qtbot, tmp_path):
    w = warm_window
    page = w.pages["estimate"]
    s = simulated_session(tmp_path / "sessions")
    assert w.open_session(s.path)  # the scan arrives: sent to the estimator at once
    assert w.wizard.go_to("estimate")
    ahead = _run(w, qtbot)
    assert ahead["timings_s"]["preprocess_ahead_s"] > 0.05
    assert "Denoised surface:" in page.results.text() and w.viewport.has_layer("preprocessed")
    assert "s (as the scan arrived)" in page.results.text() and "preprocess_ahead" not in page.results.text()
    # without it (the choice off), the same pose from the estimate's own preprocessing
    page.prepare_ahead = False
    other = simulated_session(tmp_path / "sessions2", seed=7)  # another scan
    assert w.open_session(other.path) and w.wizard.go_to("estimate")
    cold = _run(w, qtbot)
    assert "preprocess_ahead_s" not in cold["timings_s"]
    assert w.open_session(s.path) and w.wizard.go_to("estimate")
    again = _run(w, qtbot)  # the worker kept the last scan prepared: this one, the same pose
    assert again["timings_s"]["preprocess_ahead_s"] > 0.05
    assert again["probe_point_m"] == pytest.approx(ahead["probe_point_m"], abs=1e-9)
