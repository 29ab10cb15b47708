"""The whole pipeline on a stand-in capture: POSE.json content, progress, timings."""

import numpy as np
import pytest

import synthetic_body as sb
from echogui.core.errors import InputError
from echogui.core.estimate import EstimateParams, estimate, load_templates

TEMPLATES = {"male": sb.make_template(sb.MALE, "male"), "female": sb.make_template(sb.FEMALE, "female")}
CONTRACT_KEYS = {"probe_point_m", "probe_normal", "probe_pose", "template", "scale", "fitness",
                 "inlier_rmse_m", "converged", "elapsed_s"}


@pytest.fixture(scope="module")
def run():
    body = sb.variant(sb.FEMALE, np.random.default_rng(3), amount=0.5)
    pose = sb.placement((-0.02, 0.01), -4.0)
    raw = sb.simulate_raw_cloud(body, seed=8, pose=pose)
    seen = []
    res = estimate(raw, EstimateParams(template="auto"), progress=lambda s, f: seen.append((s, f)),
                   templates=TEMPLATES)
    return res, seen, sb.transform(pose, body.pmi()[None])[0]


def test_pose_has_the_contract_keys_and_a_valid_frame(run):
    res, _, gt = run
    pose = res.pose
    assert CONTRACT_KEYS <= set(pose)
    assert pose["converged"] is True and pose["reason"] == ""
    T = np.asarray(pose["probe_pose"])
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
    assert np.allclose(T[:3, 2], -np.asarray(pose["probe_normal"]))
    assert np.allclose(T[:3, 3], pose["probe_point_m"])
    assert pose["probe_normal"][2] > 0.7  # out of the body (anterior +z)
    assert pose["template"] in ("male", "female") and 0.5 < pose["scale"] < 1.6


def test_pose_is_on_the_left_chest_near_the_pmi(run):
    res, _, gt = run
    p = np.asarray(res.pose["probe_point_m"])
    n = np.asarray(res.pose["probe_normal"])
    d = gt - p
    assert np.linalg.norm(d - (d @ n) * n) < 0.02
    assert p[0] > 0.04  # patient's left


def test_progress_and_timings(run):
    res, seen, _ = run
    stages = [s for s, _ in seen]
    assert stages[0] == "templates" and stages[-1] == "done"
    assert [f for _, f in seen] == sorted(f for _, f in seen)
    for k in ("preprocess_s", "registration_s", "probe_pose_s", "total_s"):
        assert res.timings[k] >= 0
    assert res.timings["total_s"] >= res.timings["preprocess_s"] + res.timings["registration_s"]


def test_every_stage_is_kept_for_display(run):
    res, _, _ = run
    assert [s.name for s in res.preprocess.stages][-1] == "surface"
    assert res.pose["stage_counts"]["surface"] == len(res.preprocess.points)
    assert len(res.registration.aligned_points) == len(TEMPLATES[res.pose["template"]].points)


def test_bad_axes_and_templates_are_input_errors():
    with pytest.raises(InputError, match="perpendicular"):
        estimate(np.zeros((10, 3)), EstimateParams(head_axis="+z", anterior_axis="-z"), templates=TEMPLATES)
    with pytest.raises(InputError):
        load_templates("robot")


def test_method_shortcut_selects_the_paper_method():
    body = sb.variant(sb.MALE, np.random.default_rng(4), amount=0.4)
    raw = sb.simulate_raw_cloud(body, seed=9)
    res = estimate(raw, EstimateParams(template="male", method="paper"), templates=TEMPLATES)
    assert res.pose["method"] == "paper" and res.registration.method == "paper"
    assert [a.scale for a in res.registration.attempts][:3] == [1.0, 1.1, 0.9]
    with pytest.raises(InputError, match="method"):
        estimate(raw, EstimateParams(template="male", method="magic"), templates=TEMPLATES)


def test_default_method_on_a_held_out_phantom():
    """The default `estimate` ('ours': multi-atlas, then the shape model) on a simulated
    MakeHuman body, leave-one-out: the subject's own phantom is in neither the atlases nor
    the shape model."""
    from echogui.core.reconstruction import reconstruct
    from echogui.core.registration import RegistrationParams
    from echogui.devices.sim.capture import SimOptions, simulate_sweeps

    arr, truth = simulate_sweeps(SimOptions(phantom="female_muscular", seed=4, patient_shift_m=(-0.01, 0.02),
                                            patient_yaw_deg=-4.0, clearance_m=0.2))
    raw = np.asarray(reconstruct(arr, np.asarray(truth["T_C_L"])).points)
    params = EstimateParams(registration=RegistrationParams(atlas_exclude=("female_muscular",)))
    assert params.registration.method == "ours"
    res = estimate(raw, params)
    pose = res.pose
    assert pose["method"] == "ours" and pose["converged"], pose["reason"]
    assert "female_muscular" not in pose["registration_info"]["atlas_costs_m"]
    sm = pose["registration_info"]["shape_model"]
    assert sm["used"] and "female_muscular" not in sm["members"], sm
    p, n, gt = np.asarray(pose["probe_point_m"]), np.asarray(pose["probe_normal"]), np.asarray(truth["pmi_B"])
    d = gt - p
    assert np.linalg.norm(d - (d @ n) * n) < 0.010  # benchmark: 3.8-6.1 mm on this body
    for k in ("registration.atlases_s", "registration.starts_s", "registration.refine_s",
              "registration.shape_model_s"):
        assert pose["timings_s"][k] >= 0


def test_template_method_is_selectable(run):
    res, _, _ = run
    raw = np.vstack([s.points for s in res.preprocess.stages[:1]])
    r = estimate(raw, EstimateParams(template="male", method="template"), templates=TEMPLATES)
    assert r.pose["method"] == "template" and r.registration.method == "template"
