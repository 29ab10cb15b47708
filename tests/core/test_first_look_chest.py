"""The first look: its pass, and the chest found on what it saw (or a clear refusal)."""

import numpy as np
import pytest

from echogui.core import first_look as fl, planning
from echogui.core.geometry import invert_T, transform_points
from echogui.core.reconstruction import reconstruct

LAYOUT = planning.DEFAULT_LAYOUT


def _look(**sim):
    from echogui.devices.sim.capture import SimOptions, simulate_sweeps

    arr, truth = simulate_sweeps(SimOptions(seed=3, paths=[fl.look_path(LAYOUT)], sweep_acc_m_s2=fl.LOOK_ACC_M_S2,
                                            **sim))
    return np.asarray(reconstruct(arr, np.asarray(truth["T_C_L"])).points), truth


def _levels(truth):
    """(higher sternoclavicular joint, xiphisternal junction) along the bed."""
    from echogui.core.phantoms import phantom_landmarks

    T = invert_T(LAYOUT.T_B_bed) @ np.asarray(truth["patient_T_B"], float)
    lm = truth.get("landmarks_P") or phantom_landmarks(truth["phantom"])
    y = {k: transform_points(T, np.asarray(v, float)[None])[0][1] for k, v in lm.items()}
    return max(y["sternoclavicular_joint_left"], y["sternoclavicular_joint_right"]), y["xiphisternal_junction"]


def test_the_pass_is_high_fast_along_the_midline_and_stops_before_the_head_plane():
    p = fl.look_path(LAYOUT)
    a, b = np.asarray(p.T_start)[:3, 3], np.asarray(p.T_end)[:3, 3]
    head_plane = LAYOUT.T_B_bed[1, 3] + LAYOUT.shoulder_marker_y_m
    assert np.isclose(a[0], b[0]) and np.isclose(a[2], b[2])  # straight along the bed
    assert a[2] >= LAYOUT.T_B_bed[2, 3] + LAYOUT.chest_max_height_m + fl.LOOK_CLEARANCE_M - 1e-9
    assert b[1] < head_plane and b[1] - a[1] > 0.5 and p.speed_m_s == fl.LOOK_SPEED_M_S
    # the LiDAR looks down and ahead, toward the head: its scan line runs ahead of the tip
    R_B_L = (np.asarray(p.T_end) @ planning.NOMINAL_T_C_L)[:3, :3]
    view = -R_B_L[:, 0]
    assert view[2] < -0.9 and view[1] > 0.3
    assert fl.head_limit(LAYOUT) > 0.5 * planning.chest_region(LAYOUT).length_m


@pytest.mark.parametrize("shift", [-0.15, 0.0, 0.12])
def test_the_chest_is_found_where_the_patient_lies(shift):
    """A shipped body moved along the bed: the chest found covers its clavicles to 8 cm below its
    xiphoid (up to where the sweeps may reach), wherever it lies; the envelope does not."""
    pts, truth = _look(phantom="male_thin", patient_shift_m=(0.0, shift))
    region, info = fl.chest_from_look(pts, LAYOUT, seen_P_m=fl.seen_range_P(pts, LAYOUT))
    sc, xs = _levels(truth)
    assert abs(info["clavicle_P_m"] - sc) < 0.05 and abs(info["xiphoid_P_m"] - xs) < 0.06
    y0 = planning.chest_region(LAYOUT).center_B[1] - LAYOUT.T_B_bed[1, 3]
    lo, hi = (y0 + e for e in info["ends_m"])
    assert lo <= xs - planning.CHEST_BELOW_XIPHOID_M + 0.01
    assert hi >= min(sc + planning.CHEST_ABOVE_CLAVICLE_M, y0 + fl.head_limit(LAYOUT)) - 0.01
    assert "first look" in info["from"] and 0.15 < region.length_m < 0.5


def test_nothing_plausible_is_refused_with_the_reason():
    empty, _ = _look(phantom=None)  # an empty bed
    with pytest.raises(fl.FirstLookError, match="trunk|bed"):
        fl.chest_from_look(empty, LAYOUT, seen_P_m=fl.seen_range_P(empty, LAYOUT))
    with pytest.raises(fl.FirstLookError, match="returns over the bed"):
        fl.chest_from_look(np.zeros((10, 3)), LAYOUT)
    # a box 60 cm high on the bed: not a chest
    rng = np.random.default_rng(0)
    box = np.c_[rng.uniform(-0.7, -0.3, 8000), rng.uniform(-0.1, 0.4, 8000), np.full(8000, 0.40)]
    bed = np.c_[rng.uniform(-0.95, -0.05, 8000), rng.uniform(-0.3, 0.6, 8000), np.full(8000, -0.2)]
    with pytest.raises(fl.FirstLookError, match="stands"):
        fl.chest_from_look(np.vstack([box, bed]), LAYOUT)


def test_a_trunk_reaching_the_end_of_the_look_is_not_trusted():
    pts, _ = _look(phantom="male_thin", patient_shift_m=(0.0, 0.0))
    seen = fl.seen_range_P(pts, LAYOUT)
    _region, info = fl.chest_from_look(pts, LAYOUT, seen_P_m=seen)
    with pytest.raises(fl.FirstLookError, match="reaches the head end"):
        fl.chest_from_look(pts, LAYOUT, seen_P_m=(seen[0], info["trunk_head_end_P_m"] + 0.01))
