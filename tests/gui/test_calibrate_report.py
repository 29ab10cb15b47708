"""The calibrate page's report of a calibration made with clutter in view: the operator reads
which poses had returns set aside as not the board, and how much."""

from __future__ import annotations

import re

import numpy as np

from echogui.core.calibration import calibrate, load_calibration, save_calibration
from echogui.devices.sim import capture as simcap
from echogui.devices.sim import mount
from echogui.workflow.calibrate import board_points_B, set_aside_points_B


def test_the_report_names_the_poses_with_clutter_set_aside(window, tmp_path):
    opts = simcap.SimOptions(phantom=None, seed=1004, board_lean_deg=10.0, pose_design="taught", revolutions=2.0,
                             T_C_L_true=mount.true_T_C_L((2.0, -1.5, 2.5), (0.004, -0.003, 0.005)))
    cap, truth = simcap.simulate_calibration(opts)
    result = calibrate(cap)
    clutter = result.clutter_poses()
    assert clutter  # the table and the floor are in every taught pose's sector
    page = window.pages["calibrate"]
    page.show_report(result)
    text = page.report.text()
    m = re.search(r"Clutter set aside in (\d+) of 20 poses: (\d+) % of their returns", text)
    assert m and int(m.group(1)) == len(clutter), text
    worst = max(clutter, key=lambda c: c["share"])
    assert f"most in pose {worst['pose'] + 1} {100 * worst['share']:.0f} %" in text
    # In the 3D view: the board's lines as the fit used them, what it set aside beside them.
    board = board_points_B(cap, result.T_C_L, max_points=10 ** 9, used=result.residual_sample)
    aside = set_aside_points_B(cap, result, max_points=10 ** 9)
    assert len(board) == len(result.residual_sample) and len(aside) > 0.2 * len(board)
    n, c = np.asarray(truth["board_T_B"])[:3, 2], np.asarray(truth["board_T_B"])[:3, 3]
    assert np.median(np.abs((board - c) @ n)) < 0.003 < np.median(np.abs((aside - c) @ n))
    page._show_set_aside(aside)
    assert window.viewport.has_layer("calibration_set_aside")
    page._show_set_aside(None)
    assert not window.viewport.has_layer("calibration_set_aside")
    # saved and read back (a session reopened): the same selection, so the same two layers
    path = tmp_path / "calibration.json"
    save_calibration(path, result)
    back = load_calibration(path)
    np.testing.assert_array_equal(back.residual_sample, result.residual_sample)
    np.testing.assert_array_equal(board_points_B(cap, back.T_C_L, max_points=10 ** 9, used=back.residual_sample), board)
    assert len(set_aside_points_B(cap, back, max_points=10 ** 9)) == len(aside)
    # a selection that does not index this capture (a calibration of another one): all lines, none set aside
    other = {k: np.asarray(v)[: len(np.asarray(v)) // 2] for k, v in cap.items()}
    assert set_aside_points_B(other, back) is None
    assert len(board_points_B(other, back.T_C_L, max_points=10 ** 9, used=back.residual_sample)) > 0


def test_a_saved_selection_that_does_not_fit_its_residuals_is_refused(tmp_path):
    import json

    import pytest

    from echogui.core.errors import InputError

    path = tmp_path / "calibration.json"
    cap, _ = simcap.simulate_calibration(simcap.SimOptions(phantom=None, seed=5, revolutions=1.0))
    save_calibration(path, calibrate(cap))
    d = json.loads(path.read_text())
    for bad in (d["residual_sample"][:-1], [-1] + d["residual_sample"][1:], ["x"] * len(d["residual_sample"])):
        path.write_text(json.dumps(dict(d, residual_sample=bad)))
        with pytest.raises(InputError, match="residual_sample"):
            load_calibration(path)
