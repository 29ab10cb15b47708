"""Template registration on stand-in bodies: the paper's method and the patient-frame
template fit ('template'), fitness direction, scale loop, flip rejection, CPD, determinism;
then 'ours' (the chest shape model from starts along the trunk) and 'multiatlas' on
held-out MakeHuman phantoms."""

from dataclasses import replace

import numpy as np
import pytest

import synthetic_body as sb
from echogui.core.preprocessing import preprocess
from echogui.core.registration import FitParams, MultiStartParams, RegistrationParams, cpd_nonrigid, register
from echogui.core.registration.cpd import gauss
from echogui.core.registration.toolbox import fitness
from scipy.spatial import cKDTree

TEMPLATES = {"male": sb.make_template(sb.MALE, "male"), "female": sb.make_template(sb.FEMALE, "female")}
PAPER = RegistrationParams(method="paper")
# The stand-in bodies are no MakeHuman body, so the atlas method ('ours') has nothing to
# match them with: these tests exercise the patient-frame template fit it grew out of.
TEMPLATE = RegistrationParams(method="template")


@pytest.fixture(scope="module")
def subject():
    """A new male-like subject (not a template source), shifted and turned on the bed."""
    body = sb.variant(sb.MALE, np.random.default_rng(11), amount=0.6)
    pose = sb.placement((0.02, -0.015), 5.0)
    raw = sb.simulate_raw_cloud(body, seed=5, pose=pose)
    pre = preprocess(raw)
    return pre, sb.transform(pose, body.pmi()[None])[0]


def _tangential(pre, q, gt):
    from echogui.core.probe_pose import probe_pose

    p = probe_pose(pre.points, q)
    d = gt - p.point_m
    return np.linalg.norm(d - (d @ p.normal) * p.normal)


@pytest.mark.parametrize("params", [PAPER, TEMPLATE], ids=["paper", "template"])
def test_both_methods_find_the_pmi(subject, params):
    pre, gt = subject
    r = register(pre.points, pre.normals, "male", params, templates=TEMPLATES)
    assert r.converged, r.reason
    assert r.fitness >= 0.9 and r.template == "male" and r.method == params.method
    assert _tangential(pre, r.template_point_B, gt) < 0.015
    assert r.template_point_B[0] > 0  # on the patient's left (+x)


def test_fitness_is_template_to_scan(subject):
    pre, _ = subject
    r = register(pre.points, pre.normals, "male", PAPER, templates=TEMPLATES)
    assert r.fitness_direction == "template->scan"
    scan = cKDTree(np.asarray(pre.points))
    # Recompute by hand from the aligned template: fraction of template points with a scan
    # point within the ICP distance (the scan is voxel-downsampled inside register()).
    d = scan.query(r.aligned_points)[0]
    f_manual = np.mean(d <= PAPER.fit.icp_distance_m)
    assert abs(f_manual - r.fitness) < 0.03
    # The other direction is capped by the scan's extra coverage and could never reach 0.9.
    d_back = cKDTree(r.aligned_points).query(pre.points)[0]
    assert np.mean(d_back <= PAPER.fit.icp_distance_m) < 0.8


def test_fitness_helper():
    tree = cKDTree(np.zeros((1, 3)))
    f, rmse = fitness(np.array([[0.0, 0, 0.005], [0, 0, 0.02]]), tree, 0.01)
    assert f == 0.5 and np.isclose(rmse, 0.005)


def test_paper_scale_loop_steps_toward_the_best_variant(subject):
    """A 0.75x template misses fitness 0.9 at 1.0/1.1/0.9; the loop then steps 10 % at a time
    in the direction of the best of those three variants, as the paper's Fig. 5 says."""
    pre, gt = subject
    small = sb.StandInTemplate(points=TEMPLATES["male"].points * 0.75, p_T=TEMPLATES["male"].p_T * 0.75,
                               n_T=TEMPLATES["male"].n_T)
    r = register(pre.points, pre.normals, small, PAPER)
    scales = [a.scale for a in r.attempts]
    assert scales[:3] == [1.0, 1.1, 0.9]
    assert len(scales) > 3
    fit = {round(a.scale, 4): a.fitness for a in r.attempts[:3]}
    best = max(fit, key=fit.get)
    up = best > 1.0 or (best == 1.0 and fit[1.1] >= fit[0.9])
    step = 0.1 if up else -0.1
    expected = (1.1 if up else 0.9) + step
    for k in range(3, len(scales)):  # 10 % steps onward from the variant on that side
        assert scales[k] == pytest.approx(expected)
        expected += step
    assert r.converged or r.reason


def test_paper_gives_up_with_a_reason(subject):
    pre, _ = subject
    # A fist-sized dome is no chest: no scale makes it fit.
    g = np.linspace(-0.05, 0.05, 30)
    X, Y = np.meshgrid(g, g)
    dome = np.c_[X.ravel(), Y.ravel(), np.sqrt(np.maximum(0.06 ** 2 - X.ravel() ** 2 - Y.ravel() ** 2, 0))]
    dome = dome[dome[:, 2] > 0.02]
    r = register(pre.points, pre.normals, sb.StandInTemplate(dome, dome[0], np.array([0, 0, 1.0])),
                 replace(PAPER, fit=replace(PAPER.fit, scale_max=1.3, fitness_threshold=0.99),
                         paper=replace(PAPER.paper, max_scale_steps=2)))
    assert not r.converged
    assert "scale" in r.reason and "best fitness" in r.reason


def test_template_fit_rejects_flipped_solutions(subject):
    pre, gt = subject
    r = register(pre.points, pre.normals, "male", TEMPLATE, templates=TEMPLATES)
    for a in r.attempts:
        if "rejected" in a.note:
            assert "flipped" in a.note
    # The accepted similarity keeps the head and anterior axes.
    R = r.T_B_template[:3, :3] / r.scale
    assert R[:, 1] @ np.array([0, 1.0, 0]) > np.cos(np.radians(30))
    assert R[:, 2] @ np.array([0, 0, 1.0]) > np.cos(np.radians(30))


def test_template_fit_with_a_rotated_patient_frame(subject):
    pre, gt = subject
    Rb = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])  # head now along -x_B, left along +y_B
    pts = pre.points @ Rb.T
    r = register(pts, pre.normals @ Rb.T, "male", TEMPLATE, head_axis="-x", anterior_axis="+z", templates=TEMPLATES)
    assert r.converged
    assert np.linalg.norm(r.template_point_B - Rb @ gt) < 0.03


def test_auto_picks_a_template_and_records_both(subject):
    pre, _ = subject
    r = register(pre.points, pre.normals, "auto", TEMPLATE, templates=TEMPLATES)
    assert set(r.info["candidates"]) == {"male", "female"}
    assert r.template in ("male", "female")


def test_same_input_same_result(subject):
    pre, _ = subject
    a = register(pre.points, pre.normals, "male", TEMPLATE, templates=TEMPLATES)
    b = register(pre.points, pre.normals, "male", TEMPLATE, templates=TEMPLATES)
    assert np.array_equal(a.template_point_B, b.template_point_B)
    c = register(pre.points, pre.normals, "male", PAPER, templates=TEMPLATES)
    d = register(pre.points, pre.normals, "male", PAPER, templates=TEMPLATES)
    assert np.array_equal(c.T_B_template, d.T_B_template)


def test_cpd_recovers_a_smooth_deformation():
    g = np.linspace(-0.1, 0.1, 15)
    X, Y = np.meshgrid(g, g)
    Yp = np.c_[X.ravel(), Y.ravel(), 0.02 * np.cos(5 * X.ravel())]
    bump = lambda p: np.c_[np.zeros(len(p)), 0.01 * np.exp(-((p[:, 0] ** 2 + p[:, 1] ** 2) / 0.05 ** 2)),  # noqa: E731
                           0.015 * np.exp(-((p[:, 0] ** 2 + p[:, 1] ** 2) / 0.05 ** 2))]
    Xs = Yp + bump(Yp)
    W, sigma2, C = cpd_nonrigid(Xs, Yp, beta=0.05, lam=1.0, w=0.0, iterations=100, centres=Yp[::3])
    moved = Yp + gauss(Yp, C, 0.05) @ W
    err_before = np.sqrt(np.mean(np.sum((Xs - Yp) ** 2, axis=1)))
    err_after = np.sqrt(np.mean(np.sum((Xs - moved) ** 2, axis=1)))
    assert err_after < 0.3 * err_before


# --- held-out MakeHuman phantoms through the simulator (templates come from the *_average
# bodies; these are never template sources). 'ours' always runs leave-one-out here: the
# subject's own phantom is excluded from the atlas. Bounds from benchmarks/accuracy.py.

_CAPTURES = {}


def _held_out_scan(name, seed):
    from echogui.core.phantoms import load_phantom
    from echogui.core.reconstruction import reconstruct
    from echogui.devices.sim.capture import SimOptions, simulate_sweeps

    if (name, seed) not in _CAPTURES:
        assert not load_phantom(name).is_template_source
        arr, truth = simulate_sweeps(SimOptions(phantom=name, seed=seed, patient_shift_m=(0.01, -0.01),
                                                patient_yaw_deg=3.0, clearance_m=0.2))
        pre = preprocess(np.asarray(reconstruct(arr, np.asarray(truth["T_C_L"])).points))
        _CAPTURES[name, seed] = (pre, np.asarray(truth["pmi_B"]))
    return _CAPTURES[name, seed]


def _held_out(name, seed, params=None, template="auto"):
    from echogui.core.phantoms import load_template

    pre, gt = _held_out_scan(name, seed)
    params = params or RegistrationParams(method="ours", atlas_exclude=(name,))
    tpls = {k: load_template(k) for k in ("male", "female")}
    r = register(pre.points, pre.normals, template, params, templates=tpls)
    return pre, r, gt


def test_template_fit_on_a_held_out_phantom():
    pre, r, gt = _held_out("male_tall_slim", 3, TEMPLATE)
    assert r.converged, r.reason
    assert r.template == "male" and r.method == "template"
    assert _tangential(pre, r.template_point_B, gt) < 0.010  # measured 3-5 mm


def test_ours_on_a_held_out_phantom():
    # the shape model's members are bodies of their own seeded family: no shipped phantom is one
    pre, r, gt = _held_out("male_tall_slim", 3)
    assert r.method == "ours" and r.converged, r.reason
    assert r.template == "male"  # the fitted shape's gender
    assert _tangential(pre, r.template_point_B, gt) < 0.012  # benchmark: see benchmarks/accuracy.py
    mid = 0.5 * sum(np.percentile(pre.points[:, 0], [2, 98]))
    assert r.template_point_B[0] > mid + 0.05  # on the patient's left (+x), not mirrored
    assert 0.003 < r.uncertainty_m <= RegistrationParams().ours.converged_max_m
    ev = r.info["evidence"]
    assert np.isclose(np.sqrt(ev["floor_m"] ** 2 + ev["shape_shift_m"] ** 2 + ev["placement_spread_m"] ** 2),
                      r.uncertainty_m)
    torso = r.info["torso"]
    assert abs(torso["yaw_deg"]) < 8 and torso["width_m"] > 0.2
    R = r.T_B_template[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and r.scale == 1.0  # rigid: size is a shape direction
    assert R[:, 1] @ np.array([0, 1.0, 0]) > np.cos(np.radians(20))


def test_ours_on_a_large_cup():
    # The average-female template alone does not fit a cup-size-1.0 body (34-46 mm off, and
    # rightly not converged); the chest model's shape directions do.
    from echogui.core.registration.params import OursParams

    pre, r, gt = _held_out("female_short_large", 4)
    assert r.template == "female"
    assert _tangential(pre, r.template_point_B, gt) < 0.012
    # converged is the prediction within the bound (here 12-13 mm: a large build the model is
    # less sure of, and says so)
    assert r.converged == (r.uncertainty_m <= OursParams().converged_max_m)
    assert r.converged or "predicted error" in r.reason
    # the template fit must not claim success when it is not good
    pre, rt, gt = _held_out("female_short_large", 4, TEMPLATE)
    if rt.converged:
        assert _tangential(pre, rt.template_point_B, gt) < 0.020
    else:
        assert "fitness" in rt.reason


def test_ours_is_deterministic_and_records_its_search():
    pre, r1, _ = _held_out("male_tall_slim", 3)
    _, r2, _ = _held_out("male_tall_slim", 3)
    assert np.array_equal(r1.template_point_B, r2.template_point_B)
    assert np.array_equal(r1.T_B_template, r2.T_B_template) and r1.uncertainty_m == r2.uncertainty_m
    stages = [a.stage for a in r1.attempts]
    assert stages.count("start") >= 9 and "locate" in stages and stages[-1] == "fit"
    kept = [a for a in r1.attempts if a.stage == "start" and "rejected" not in a.note and "score" in a.note]
    assert len(kept) == len(r1.info["start_scores_m"]) == len(r1.info["start_points_B"])
    assert set(r1.info["timings_s"]) == {"torso_s", "starts_s", "fit_s", "total_s"}


def test_ours_on_threads_searches_as_on_one():
    # the starts and the stiff fits run on threads; their results are taken in order
    from echogui.core.registration.params import OursParams

    one = RegistrationParams(method="ours", atlas_exclude=("male_tall_slim",), ours=replace(OursParams(), threads=1))
    _, r1, _ = _held_out("male_tall_slim", 3, one)
    _, r2, _ = _held_out("male_tall_slim", 3)
    assert RegistrationParams().ours.threads == 2
    assert np.array_equal(r1.template_point_B, r2.template_point_B) and r1.uncertainty_m == r2.uncertainty_m
    assert [a.note for a in r1.attempts] == [a.note for a in r2.attempts]


def test_ours_template_choice_restricts_the_shape_model_by_sex():
    from echogui.core.shape_model import load_members

    sex = dict(zip(load_members().names, load_members().sex))
    _, r, _ = _held_out("male_tall_slim", 3, template="female")
    assert r.info["shape_model"]["members"] < len(sex)
    assert r.template == "female"


def test_ours_says_why_when_no_trunk_is_found():
    rng = np.random.default_rng(2)
    flat = np.c_[rng.uniform(-0.5, 0.5, (4000, 2)), rng.normal(0, 0.001, 4000)]
    nrm = np.tile([0, 0, 1.0], (4000, 1))
    r = register(flat, nrm, "auto", RegistrationParams(), templates=TEMPLATES)
    assert r.method == "ours" and not r.converged and r.reason
    assert np.all(np.isfinite(r.template_point_B))  # still a point to show, never to move to


def test_uncertainty_is_the_ambiguity_the_search_found():
    from echogui.core.registration.ours import placement_uncertainty

    op = RegistrationParams().ours
    p, n = np.zeros(3), np.array([0, 0, 1.0])
    alone, ev = placement_uncertainty(p, p, 0.004, [(0.004, p)], n, op)
    assert np.isclose(alone, op.floor_m) and ev["placement_spread_m"] == 0.0
    # an equally good placement 8 cm along the body: not found, whatever the fit's residual
    tie, ev = placement_uncertainty(p, p, 0.004, [(0.004, p), (0.004, np.array([0, 0.08, 0.0]))], n, op)
    assert tie > 0.03 and "about as well" in ev["why"] and tie > op.converged_max_m
    # the same placement much worse: it hardly counts
    far, _ = placement_uncertainty(p, p, 0.004, [(0.004, p), (0.004 + 10 * op.score_temperature_m, np.array([0, 0.08, 0]))], n, op)
    assert far < op.converged_max_m
    # depth is not along the skin; the shape's own shift is
    deep, _ = placement_uncertainty(p, p, 0.004, [(0.004, p), (0.004, np.array([0, 0, 0.05]))], n, op)
    assert np.isclose(deep, op.floor_m)
    shifted, ev = placement_uncertainty(p, np.array([0.01, 0, 0]), 0.004, [(0.004, p)], n, op)
    assert np.isclose(shifted, np.hypot(op.floor_m, 0.01)) and "moved the point" in ev["why"]


def test_multiatlas_without_phantoms_uses_the_templates_then_falls_back(monkeypatch):
    from echogui.core.registration import multiatlas

    monkeypatch.setattr(multiatlas, "prepare", lambda *a, **k: {})
    p = RegistrationParams(method="multiatlas", atlas_exclude=("male_tall_slim",))
    pre, r, gt = _held_out("male_tall_slim", 3, p)
    assert r.method == "multiatlas" and set(r.info["atlas_starts"]) == {"template:male", "template:female"}
    assert r.converged and _tangential(pre, r.template_point_B, gt) < 0.015
    # no member at all: the patient-frame template fit, said so
    p = replace(p, multistart=MultiStartParams(templates_as_atlases=False))
    pre, r, gt = _held_out("male_tall_slim", 3, p)
    assert r.method == "template" and "no atlas" in r.info["fallback"]
    assert r.converged and _tangential(pre, r.template_point_B, gt) < 0.010


def test_multiatlas_with_every_start_rejected_does_not_converge_and_says_why():
    p = RegistrationParams(method="multiatlas", atlas_exclude=("male_tall_slim",), fit=FitParams(max_axis_angle_deg=0.0))
    pre, r, _ = _held_out("male_tall_slim", 3, p)
    assert not r.converged and "flipped" in r.reason
    assert np.all(np.isfinite(r.template_point_B))
    assert all("rejected" in a.note for a in r.attempts if a.stage == "start")


def test_patient_frame_starts_follow_the_patient_frame():
    from echogui.core.registration.toolbox import patient_frame_starts, patient_rotation

    rng = np.random.default_rng(1)
    atlas_pts = rng.uniform([-0.15, 0.0, 0.0], [0.15, 0.3, 0.05], (500, 3))
    head, anterior = np.array([-1.0, 0, 0]), np.array([0, 0, 1.0])
    scan = rng.uniform([-0.6, -0.2, 0.0], [0.0, 0.2, 0.1], (2000, 3))
    poses = patient_frame_starts(atlas_pts, scan, head, anterior, (-0.05, 0.0, 0.05), "frame")
    assert [k for k, _ in poses] == ["frame-5cm", "frame+0cm", "frame+5cm"]
    for _, T in poses:
        assert np.allclose(T[:3, :3], patient_rotation(head, anterior))
    # successive starts are 5 cm apart along the head axis
    assert np.allclose(poses[2][1][:3, 3] - poses[1][1][:3, 3], 0.05 * head)
    # the centred start: top levels agree, and it sits mid-body across and along
    placed = atlas_pts @ poses[1][1][:3, :3].T + poses[1][1][:3, 3]
    assert np.percentile(placed[:, 2], 98) == pytest.approx(np.percentile(scan[:, 2], 98))
    assert placed[:, 0].mean() == pytest.approx(0.5 * sum(np.percentile(scan[:, 0], [5, 95])))



def test_ours_locates_the_chest_by_score_and_fit_cost():
    # tune-03 trial 6 (an arm abducted): the surface score alone prefers the chest 7-10 cm
    # footward, where the model bends far from every member to fit; score + fit cost does not
    from echogui.core.estimate import ESTIMATE_PREPROCESS
    from echogui.core.evaluation import tangential_error
    from echogui.core.reconstruction import reconstruct
    from echogui.core.registration.params import OursParams
    from echogui.devices.sim.capture import simulate_sweeps
    from echogui.devices.sim.trials import draw_trial

    arr, truth = simulate_sweeps(draw_trial("tune", 3, 6).sim_options())
    pre = preprocess(np.asarray(reconstruct(arr, np.asarray(truth["T_C_L"])).points), ESTIMATE_PREPROCESS)
    gt = np.asarray(truth["pmi_B"])
    err = {}
    for w in (0.0, OursParams().locate_cost_weight_m):
        p = RegistrationParams(ours=replace(OursParams(), locate_cost_weight_m=w))
        r = register(pre.points, pre.normals, "auto", p, bed_plane=pre.bed_plane)
        err[w] = float(tangential_error(r.template_point_B, np.array([0, 0, 1.0]), gt))
        info = r.info
        # the located chest is the best by the criterion, recorded beside the surface score alone
        assert info["scores_m"][0] == min(info["scores_m"])
        assert len(info["surface_scores_m"]) == len(info["scores_m"])
        assert info["score_m"] == info["surface_scores_m"][0]
    assert err[0.0] > 0.040
    assert err[OursParams().locate_cost_weight_m] < 0.020
