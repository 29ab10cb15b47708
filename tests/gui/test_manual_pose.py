"""The manual fallback in the window: the estimate did not converge, the operator clicks the
target on the scan (the Marker step's picking), the pose is made from that point and labelled
manual in POSE.json and on the Review page."""

from __future__ import annotations

import json

import numpy as np

from gui_helpers import known_cloud, make_session, pose_dict


def not_converged_session(parent):
    s = make_session(parent, with_pose=False)
    pose = dict(pose_dict(), converged=False, method="ours", reason="best fitness 0.41 below 0.6")
    s.save_pose(pose, params={"head_axis": "+y", "anterior_axis": "+z"})
    return s


def test_a_click_on_the_scan_makes_the_manual_pose(window, qtbot, tmp_path):
    s = not_converged_session(tmp_path / "sessions")
    assert window.open_session(s.path)
    assert window.wizard.go_to("review")
    v, c, page = window.viewport, window.controller, window.pages["review"]
    box = page.manual
    assert "did not converge" in box.info.text()
    assert not box.estimate_button.isEnabled()  # offline: no estimate result to go back to

    pts = known_cloud()
    target = pts[700]
    v.plotter.view_xy()  # top view: every grid point is visible
    v.render_immediately()
    # not picking yet: a click only turns the view
    v.pick_at_display(*v.world_to_display(pts[100]))
    assert c.pose["method"] == "ours"

    box.pick_button.click()
    assert box.picking and "Click the target" in box.info.text()
    with qtbot.waitSignal(c.pose_changed, timeout=3000):
        v.pick_at_display(*v.world_to_display(target))
    assert not box.picking  # one pick, then the view is the operator's again
    pose = c.pose
    assert pose["method"] == "manual" and pose["converged"] is True
    assert np.allclose(pose["probe_point_m"], target)
    n = np.asarray(pose["probe_normal"])
    assert abs(np.linalg.norm(n) - 1) < 1e-9 and n[2] > 0.8  # out of the cap
    assert np.allclose(np.asarray(pose["probe_pose"])[:3, 2], -n)  # probe z into the body
    assert pose["replaced_estimate"]["method"] == "ours"
    assert pose["template"] == "male"  # the registration it overrides

    saved = json.loads((s.path / "pose.json").read_text())
    assert saved["method"] == "manual" and np.allclose(saved["probe_point_m"], target)
    manifest = json.loads((s.path / "session.json").read_text())
    assert manifest["files"]["pose"]["params"] == {"method": "manual"}
    assert any(e["message"] == "target picked by hand" for e in manifest["events"])

    text = page.pose_label.text()
    assert "manual: target picked by the operator" in text
    assert "replaces the ours estimate (not converged: best fitness 0.41 below 0.6)" in text
    assert "NOT converged" not in text
    assert "Manual pose" in box.info.text()
    assert v.has_layer("probe")

    # reopened, the pose is still the manual one
    assert window.open_session(s.path)
    assert window.controller.pose["method"] == "manual"
    window.wizard.go_to("review")
    assert "manual" in window.pages["review"].pose_label.text()


def test_picking_stops_when_the_page_is_left(window, qtbot, tmp_path):
    s = not_converged_session(tmp_path / "sessions")
    assert window.open_session(s.path)
    assert window.wizard.go_to("review")
    v, c, page = window.viewport, window.controller, window.pages["review"]
    page.manual.pick_button.click()
    assert page.manual.picking
    assert window.wizard.go_to("estimate")
    assert not page.manual.picking
    v.plotter.view_xy()
    v.render_immediately()
    v.pick_at_display(*v.world_to_display(known_cloud()[300]))
    assert c.pose["method"] == "ours"


def test_without_a_pose_the_estimate_page_offers_the_pick(window, qtbot, tmp_path):
    s = make_session(tmp_path / "sessions", with_pose=False)
    assert window.open_session(s.path)
    assert window.wizard.go_to("estimate")
    v, c, est = window.viewport, window.controller, window.pages["estimate"]
    assert c.pose is None and est.manual.pick_button.isEnabled()
    est.manual.pick_button.click()
    v.plotter.view_xy()
    v.render_immediately()
    target = known_cloud()[450]
    v.pick_at_display(*v.world_to_display(target))
    assert c.pose is not None and c.pose["method"] == "manual" and c.pose["template"] is None
    assert "Manual pose" in est.results.text()
    assert window.wizard.go_to("review")  # a pose now: Review is open
    assert "manual" in window.pages["review"].pose_label.text()
