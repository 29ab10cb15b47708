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
    """The default pipeline ('ours') on a simulated two-sweep capture of a MakeHuman body the
    chest shape model never saw (its members are a family of their own)."""
    from echogui.core.reconstruction import reconstruct
    from echogui.devices.sim.capture import SimOptions, simulate_sweeps

    arr, truth = simulate_sweeps(SimOptions(phantom="female_muscular", seed=4, patient_shift_m=(-0.01, 0.02),
                                            patient_yaw_deg=-4.0, clearance_m=0.2))
    raw = np.asarray(reconstruct(arr, np.asarray(truth["T_C_L"])).points)
    seen = []
    res = estimate(raw, EstimateParams(), progress=lambda s, f: seen.append((s, f)))
    return res, seen, truth


def test_pose_has_the_contract_keys_and_a_valid_frame(run):
    res, _, _ = run
    pose = res.pose
    assert CONTRACT_KEYS <= set(pose)
    assert pose["converged"] is True and pose["reason"] == ""
    T = np.asarray(pose["probe_pose"])
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
    assert np.allclose(T[:3, 2], -np.asarray(pose["probe_normal"]))
    assert np.allclose(T[:3, 3], pose["probe_point_m"])
    assert pose["probe_normal"][2] > 0.7  # out of the body (anterior +z)
    assert pose["template"] == "female" and pose["scale"] == 1.0  # the model's sex; it has no scale loop


def test_pose_is_on_the_left_chest_near_the_pmi(run):
    res, _, truth = run
    p = np.asarray(res.pose["probe_point_m"])
    n = np.asarray(res.pose["probe_normal"])
    gt = np.asarray(truth["pmi_B"])
    d = gt - p
    assert np.linalg.norm(d - (d @ n) * n) < 0.012
    # the patient's left: +x of the patient frame, from the body's own midline
    T = np.asarray(truth["patient_T_B"])
    assert (T[:3, :3].T @ (p - T[:3, 3]))[0] > 0.04
    # the promise converged makes: the predicted error bounds this one
    u = res.pose["uncertainty_m"]
    assert u <= EstimateParams().registration.ours.converged_max_m and np.linalg.norm(d - (d @ n) * n) < 2 * u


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
    # 'ours' aligns its chest model: the drawn points are the model's vertices
    sm = res.pose["registration_info"]["shape_model"]
    assert len(res.registration.aligned_points) == len(sm["vertices_B"]) > 100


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


def test_default_method_records_its_search(run):
    pose = run[0].pose
    assert pose["method"] == "ours" and pose["converged"], pose["reason"]
    sm = pose["registration_info"]["shape_model"]
    assert sm["used"] and sm["members"] >= 200 and "female_muscular" not in sm["bodies"], sm["bodies"]
    for k in ("registration.torso_s", "registration.starts_s", "registration.fit_s"):
        assert pose["timings_s"][k] >= 0


def test_a_far_snap_is_a_predicted_error():
    from echogui.core.estimate import pose_confidence
    from echogui.core.probe_pose import ProbePose
    from echogui.core.registration import RegistrationResult

    reg = RegistrationResult(np.eye(4), 1.0, 1.0, 0.001, True, "", [], np.zeros(3), np.zeros((0, 3)),
                             method="ours", uncertainty_m=0.005)
    near = ProbePose(point_m=np.array([0.002, 0, 0.001]), normal=np.array([0, 0, 1.0]), T_B_probe=np.eye(4),
                     T_B_precontact=np.eye(4), neighbours=np.zeros((0, 3)), index=0)
    u, ok, why = pose_confidence(reg, near, EstimateParams().registration.ours.converged_max_m)
    assert ok and np.isclose(u, np.hypot(0.005, 0.002)) and why == ""
    far = ProbePose(point_m=np.array([0.03, 0, 0]), normal=np.array([0, 0, 1.0]), T_B_probe=np.eye(4),
                    T_B_precontact=np.eye(4), neighbours=np.zeros((0, 3)), index=0)
    u, ok, why = pose_confidence(reg, far, EstimateParams().registration.ours.converged_max_m)
    assert not ok and u > 0.03 and "nearest the target is 30 mm" in why
    # a method that predicts nothing keeps its own rule and says nothing it cannot know
    paper = RegistrationResult(np.eye(4), 1.0, 1.0, 0.001, True, "", [], np.zeros(3), np.zeros((0, 3)), method="paper")
    assert pose_confidence(paper, far, EstimateParams().registration.ours.converged_max_m) == (None, True, "")


def test_template_method_is_selectable(run):
    res, _, _ = run
    raw = np.vstack([s.points for s in res.preprocess.stages[:1]])
    r = estimate(raw, EstimateParams(template="male", method="template"), templates=TEMPLATES)
    assert r.pose["method"] == "template" and r.registration.method == "template"
