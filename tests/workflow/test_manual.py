"""The manual fallback's pose: made from the picked point exactly as from p_S, labelled manual."""

import numpy as np
import pytest

from echogui.core.errors import InputError
from echogui.core.probe_pose import ProbePoseParams, probe_pose
from echogui.core.session import Session
from echogui.workflow.manual import is_manual, manual_pose
from echogui.workflow.report import method_text, pose_rows, uncertainty_text


def cap(n_side=30):
    g = (np.arange(n_side) - (n_side - 1) / 2) * 0.01
    x, y = np.meshgrid(g, g + 0.2)
    z = 0.25 + 0.05 * np.exp(-(x**2 + (y - 0.2) ** 2) / 0.02)
    return np.c_[x.ravel(), y.ravel(), z.ravel()]


def test_the_pose_is_the_probe_pose_of_the_nearest_scan_point():
    pts = cap()
    click = pts[400] + [0.003, -0.002, 0.004]  # a click lands near, not on, a point
    pose = manual_pose(pts, click, standoff_m=0.04)
    ref = probe_pose(pts, click, "+y", "+z", ProbePoseParams(standoff_m=0.04))
    assert np.allclose(pose["probe_point_m"], pts[400])
    assert np.allclose(pose["probe_normal"], ref.normal) and pose["probe_normal"][2] > 0.9
    assert np.allclose(pose["probe_pose"], ref.T_B_probe)
    assert np.allclose(np.asarray(pose["precontact_pose"])[:3, 3], pts[400] + 0.04 * ref.normal)
    assert pose["method"] == "manual" and is_manual(pose) and pose["converged"] is True
    assert pose["manual"]["pick_to_scan_m"] == pytest.approx(np.linalg.norm([0.003, 0.002, 0.004]))
    # no estimate behind it: no template was fitted
    assert pose["template"] is None and pose["scale"] is None and "replaced_estimate" not in pose
    assert "picked by the operator" in method_text(pose)
    assert uncertainty_text(pose) == "not available"
    assert "template / scale / fitness" not in dict(pose_rows(pose, None))


def test_a_manual_pose_with_no_estimate_behind_it_opens_in_its_session(tmp_path):
    # the report and the offline window read it through the session's pose check
    from echogui.core.session import Session

    s = Session.create(tmp_path)
    s.save_pose(manual_pose(cap(), cap()[400]))
    assert Session.open(s.path).load_pose()["template"] is None


def test_it_keeps_what_it_replaced_and_passes_the_session_check(tmp_path):
    pts = cap()
    est = {"method": "ours", "template": "female", "scale": 0.95, "fitness": 0.41, "inlier_rmse_m": 0.009,
           "converged": False, "reason": "fitness 0.41 below 0.6", "probe_point_m": [0.0, 0.2, 0.3]}
    pose = manual_pose(pts, pts[10], replaced=est)
    assert pose["template"] == "female" and pose["fitness"] == 0.41
    assert pose["replaced_estimate"]["method"] == "ours" and pose["replaced_estimate"]["converged"] is False
    assert "replaces the ours estimate (not converged: fitness 0.41 below 0.6)" in method_text(pose)
    s = Session.create(tmp_path, name="manual")
    s.save_pose(pose)
    again = Session.open(s.path)  # strict: every contract key is there
    assert again.load_pose()["method"] == "manual"


def test_bad_picks_are_input_errors():
    pts = cap()
    with pytest.raises(InputError):
        manual_pose(pts, [np.nan, 0, 0])
    with pytest.raises(InputError):
        manual_pose(pts, [0.1, 0.2])
    with pytest.raises(InputError):
        manual_pose(pts[:5], pts[0])  # too few points for the normal


def test_uncertainty_text():
    assert uncertainty_text({"uncertainty_m": 0.0042}).startswith("4.2 mm")
    assert uncertainty_text({"uncertainty_m": None}) == "not available"
    assert uncertainty_text({}) == "not available"
