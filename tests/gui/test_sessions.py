"""File → Open of a session folder: offline view; corrupt sessions give a clear message."""

from __future__ import annotations

import json

import numpy as np

from echogui.workflow.steps import StepState
from gui_helpers import known_cloud, make_session


def test_reopen_saved_session_offline(window, qtbot, tmp_path):
    s = make_session(tmp_path / "sessions")
    assert window.open_session(s.path)
    c = window.controller
    assert c.offline and not c.connected
    assert np.allclose(c.raw_points, known_cloud())
    assert c.pose["template"] == "male"
    assert c.sweeps is not None and c.calibration_capture is not None
    wz = window.wizard
    assert wz.state("estimate") == StepState.DONE
    assert wz.state("review") == StepState.READY
    assert wz.state("marker") == StepState.READY  # re-pick is allowed offline
    assert wz.current_step == "review"
    review = window.pages["review"]
    assert "x 50.0" in review.pose_label.text()  # p_S in mm
    assert not review.move_button.isEnabled()  # no robot offline
    assert window.viewport.has_layer("raw") and window.viewport.has_layer("probe")
    assert str(s.path) in window.session_label.text()
    assert str(s.path) == window.settings.recent_sessions[0]
    assert not window.banner.isVisible()
    # the recent-sessions menu lists it
    window._fill_recent()
    assert any(a.text() == str(s.path) for a in window.recent_menu.actions())


def test_corrupt_manifest_gives_a_clear_message_and_app_stays_usable(window, qtbot, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "session.json").write_text("{ not json")
    assert not window.open_session(bad)
    assert window.banner.isVisible()
    assert "session.json" in window.banner_label.text()
    assert window.error_boxes and "Cannot open" in window.error_boxes[-1].windowTitle()
    assert "session.json" in window.statusBar().currentMessage() or "Cannot open" in window.statusBar().currentMessage()
    assert window.controller.session is None
    # still usable: a good session opens afterwards
    good = make_session(tmp_path / "sessions")
    assert window.open_session(good.path)
    assert window.controller.raw_cloud is not None


def test_not_a_folder_and_missing_folder(window, qtbot, tmp_path):
    assert not window.open_session(tmp_path / "nope")
    assert "no such session folder" in window.banner_label.text()


def test_corrupt_file_is_left_out_and_named(window, qtbot, tmp_path):
    s = make_session(tmp_path / "sessions")
    (s.path / "pose.json").write_text(json.dumps({"probe_point_m": [0, 0, 0]}))  # checksum now differs
    assert window.open_session(s.path)
    c = window.controller
    assert c.pose is None and c.raw_cloud is not None
    assert "pose.json" in window.banner_label.text()
    assert window.wizard.state("review") == StepState.LOCKED
