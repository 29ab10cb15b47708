"""Sweeps planned over the chest a previous examination found (core.planning.chest_from_body,
workflow.sweeps.chest_from_session): shorter than over the layout's envelope, never sent away
by a misregistered look, never lower than the envelope's chest top."""

from __future__ import annotations

import numpy as np
import pytest

from echogui.core import planning
from echogui.core.errors import InputError
from echogui.core.phantoms import phantom_landmarks
from echogui.core.session import Session
from echogui.workflow.sweeps import chest_from_session

NOMINAL = planning.chest_region(planning.DEFAULT_LAYOUT)
T_BED = planning.DEFAULT_LAYOUT.T_B_bed


def landmarks_B(name="male_thin", shift_m=0.0):
    return {k: T_BED[:3, :3] @ v + T_BED[:3, 3] + [0.0, shift_m, 0.0] for k, v in phantom_landmarks(name).items()}


def test_the_found_chest_spans_the_atlas_crop_and_its_sweeps_are_shorter():
    lm = landmarks_B()
    region, info = planning.chest_from_body(NOMINAL, lm)
    head = NOMINAL.head_axis
    c0 = NOMINAL.center_B
    lo = (lm["xiphisternal_junction"] - c0) @ head - planning.CHEST_BELOW_XIPHOID_M
    hi = max((lm[k] - c0) @ head for k in ("sternoclavicular_joint_left", "sternoclavicular_joint_right")) \
        + planning.CHEST_ABOVE_CLAVICLE_M
    assert info["ends_m"] == pytest.approx([lo, hi])
    assert region.length_m == pytest.approx(hi - lo) and region.length_m < NOMINAL.length_m - 0.05
    assert info["top_raised_m"] == 0.0 and info["from"] == ["landmarks"]
    env = planning.sweep_paths(NOMINAL, speed_m_s=planning.BEDSIDE_SWEEP_SPEED_M_S)
    found = planning.sweep_paths(region, speed_m_s=planning.BEDSIDE_SWEEP_SPEED_M_S)
    for a, b in zip(env, found):
        assert b.length_m == pytest.approx(a.length_m - (NOMINAL.length_m - region.length_m))
        assert np.allclose(a.T_start[:3, :3], b.T_start[:3, :3])  # same tool orientation
        assert a.T_start[2, 3] == pytest.approx(b.T_start[2, 3])  # same height


def test_a_misregistered_look_moves_no_end_more_than_the_limit():
    region, info = planning.chest_from_body(NOMINAL, landmarks_B(shift_m=0.20))
    lo, hi = info["ends_m"]
    assert lo == pytest.approx(-0.5 * NOMINAL.length_m + 0.05)
    assert hi == pytest.approx(0.5 * NOMINAL.length_m + 0.05)
    with pytest.raises(ValueError, match="not a chest"):
        planning.chest_from_body(NOMINAL, {"xiphisternal_junction": NOMINAL.center_B + [0, 0.2, 0],
                                           "sternoclavicular_joint_left": NOMINAL.center_B - [0, 0.2, 0]})


def test_a_body_above_the_envelope_raises_the_chest_top_and_a_lower_one_never_lowers_it():
    rng = np.random.default_rng(0)
    pts = NOMINAL.center_B + rng.uniform([-0.15, -0.15, -0.25], [0.15, 0.15, -0.02], (2000, 3))
    _, info = planning.chest_from_body(NOMINAL, landmarks_B(), pts)
    assert info["top_raised_m"] == 0.0 and "body points" in info["from"]
    high = pts + [0.0, 0.0, 0.06]
    region, info = planning.chest_from_body(NOMINAL, landmarks_B(), high)
    assert 0.04 < info["top_raised_m"] < 0.06
    assert region.center_B[2] == pytest.approx(NOMINAL.center_B[2] + info["top_raised_m"])


def test_a_previous_session_gives_the_chest_its_atlas_found(tmp_path):
    s = Session.create(tmp_path)
    pose = {"probe_point_m": [0, 0, 0], "probe_normal": [0, 0, 1], "probe_pose": np.eye(4).tolist(),
            "template": "male", "scale": 1.0, "fitness": 0.9, "inlier_rmse_m": 0.003, "elapsed_s": 1.0,
            "converged": True, "method": "ours", "T_B_template": T_BED.tolist(),
            "registration_info": {"best_atlas": "female_average"}}
    s.save_pose(pose)
    found = chest_from_session(s.path, planning.DEFAULT_LAYOUT)
    want, _ = planning.chest_from_body(NOMINAL, landmarks_B("female_average"))
    assert found.region.length_m == pytest.approx(want.length_m)
    assert np.allclose(found.region.center_B, want.center_B)
    assert "female_average" in found.summary() and found.info["session"] == str(s.path)
    s2 = Session.create(tmp_path, name="paper")
    s2.save_pose({**pose, "method": "paper", "registration_info": {}})
    with pytest.raises(InputError, match="no atlas or chest model fit"):
        chest_from_session(s2.path, planning.DEFAULT_LAYOUT)


def test_a_previous_session_of_ours_gives_the_chest_its_model_fit(tmp_path):
    # the default method names no atlas: the fitted chest model's region (cut 12 cm below the
    # xiphisternal junction and 4 cm above the sternoclavicular joints) gives their levels
    from echogui.core import shape_model

    region = shape_model.load_members().region
    assert region["below_xiphoid_m"] == 0.12 and region["above_clavicle_m"] == 0.04
    T = np.eye(4)
    T[:3, 3] = NOMINAL.center_B + [0.0, 0.02, 0.0]
    v = np.c_[np.zeros(50), np.linspace(-0.20, 0.16, 50), np.zeros(50)] + T[:3, 3]   # head axis = {B} y here
    s = Session.create(tmp_path)
    s.save_pose({"probe_point_m": [0, 0, 0], "probe_normal": [0, 0, 1], "probe_pose": np.eye(4).tolist(),
                 "template": "male", "scale": 1.0, "fitness": 0.9, "inlier_rmse_m": 0.003, "elapsed_s": 1.0,
                 "converged": True, "method": "ours", "T_B_template": T.tolist(),
                 "registration_info": {"shape_model": {"used": True, "vertices_B": v.tolist(), "T_B_P": T.tolist()}}})
    found = chest_from_session(s.path, planning.DEFAULT_LAYOUT)
    xs, sc = T[:3, 3] + [0, -0.20 + 0.12, 0], T[:3, 3] + [0, 0.16 - 0.04, 0]
    want, _ = planning.chest_from_body(NOMINAL, {"xiphisternal_junction": xs, "sternoclavicular_joint_left": sc})
    assert found.region.length_m == pytest.approx(want.length_m)
    assert np.allclose(found.region.center_B, want.center_B)
    assert "chest model fit" in found.summary()


def test_the_gate_approves_the_shorter_sweeps_planned_over_a_previous_chest(tmp_path):
    from types import SimpleNamespace

    from echogui.devices.safety import SafetyConfig, SafetyEnvelope
    from echogui.workflow.sweeps import FoundChest, plan_sweeps

    region, info = planning.chest_from_body(NOMINAL, landmarks_B())
    devices = SimpleNamespace(layout=planning.DEFAULT_LAYOUT,
                              envelope=SafetyEnvelope(SafetyConfig(**planning.DEFAULT_LAYOUT.safety_hints())))
    kw = dict(clearance_m=0.10, speed_m_s=planning.BEDSIDE_SWEEP_SPEED_M_S)
    env = plan_sweeps(devices, planning.NOMINAL_T_C_L, **kw)
    found = plan_sweeps(devices, planning.NOMINAL_T_C_L, chest=FoundChest(region, {**info, "session": "s", "atlas": "a"}),
                        **kw)
    assert env.all_approved and found.all_approved, found.verdicts
    assert env.chest is None and found.chest is not None
    assert sum(p.length_m for p in found.paths) < sum(p.length_m for p in env.paths) - 0.08
