"""Template registration on stand-in bodies: the paper's method and the patient-frame
template fit ('template'), fitness direction, scale loop, flip rejection, CPD, determinism;
then 'ours' (multi-start multi-atlas, leave-one-out) on held-out MakeHuman phantoms."""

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


def test_ours_on_a_held_out_phantom_leave_one_out():
    pre, r, gt = _held_out("male_tall_slim", 3)
    assert r.method == "ours" and r.converged, r.reason
    used = r.info["atlas_used"]
    assert "male_tall_slim" not in used and "male_tall_slim" not in r.info["atlas_costs_m"]
    assert len(used) == RegistrationParams().multistart.k
    assert r.template == "male"  # the best atlas's sex
    assert _tangential(pre, r.template_point_B, gt) < 0.012  # benchmark: 6.6-7.6 mm on this body
    mid = 0.5 * sum(np.percentile(pre.points[:, 0], [2, 98]))
    assert r.template_point_B[0] > mid + 0.05  # on the patient's left (+x), not mirrored


def test_ours_on_a_large_cup():
    # The average-female template alone does not fit a cup-size-1.0 body (34-46 mm off, and
    # rightly not converged); the other large-cup bodies of the atlas do.
    pre, r, gt = _held_out("female_short_large", 4)
    assert r.converged, r.reason
    assert _tangential(pre, r.template_point_B, gt) < 0.008  # measured 4.0 mm (12.6 without the shape model)
    # the template fit must not claim success when it is not good
    pre, rt, gt = _held_out("female_short_large", 4, TEMPLATE)
    if rt.converged:
        assert _tangential(pre, rt.template_point_B, gt) < 0.020
    else:
        assert "fitness" in rt.reason


def test_ours_shape_model_reaches_a_body_no_atlas_fits():
    # male_muscular: no shipped body has both its sex and its build, so the fused atlas
    # point stays high and medial of its PMI; the shape model combines the bodies
    p = RegistrationParams(method="multiatlas", atlas_exclude=("male_muscular",))
    pre, rm, gt = _held_out("male_muscular", 5, p)
    _, r, _ = _held_out("male_muscular", 5)
    e, e_multi = _tangential(pre, r.template_point_B, gt), _tangential(pre, rm.template_point_B, gt)
    assert rm.method == "multiatlas" and "shape_model" not in rm.info
    assert r.method == "ours" and r.converged, r.reason
    sm = r.info["shape_model"]
    assert sm["used"] and "male_muscular" not in sm["members"] and sm["start"] in sm["members"]
    assert np.array_equal(sm["multiatlas_point_B"], rm.template_point_B)  # the same fit before it
    assert e < 0.016 and e < e_multi - 0.003  # measured 13.6 mm against 18.0
    assert sm["shift_m"] < 0.030 and sm["rms_m"] < 0.004 and "shape_model_s" in r.info["timings_s"]


def test_a_failed_shape_model_fit_leaves_the_atlas_point():
    from echogui.core.shape_model import ShapeModelParams

    name = "male_tall_slim"
    pre, rm, _ = _held_out(name, 3, RegistrationParams(method="multiatlas", atlas_exclude=(name,)))
    for sp, why in ((ShapeModelParams(max_shift_m=0.0005), "kept the atlases'"),
                    (ShapeModelParams(min_pairs=10 ** 6), "pairs"),
                    (ShapeModelParams(min_members=20), "fewer than 20 bodies")):
        _, r, _ = _held_out(name, 3, RegistrationParams(atlas_exclude=(name,), shape_model=sp))
        assert not r.info["shape_model"]["used"] and why in r.info["shape_model"]["reason"]
        assert np.array_equal(r.template_point_B, rm.template_point_B) and r.converged


def test_ours_is_deterministic_whatever_the_thread_count():
    pre, r1, _ = _held_out("male_tall_slim", 3, RegistrationParams(method="ours", atlas_exclude=("male_tall_slim",),
                                                                    multistart=MultiStartParams(threads=1)))
    _, r2, _ = _held_out("male_tall_slim", 3)
    _, r3, _ = _held_out("male_tall_slim", 3)
    assert np.array_equal(r1.template_point_B, r2.template_point_B)
    assert np.array_equal(r2.template_point_B, r3.template_point_B)
    assert np.array_equal(r1.T_B_template, r3.T_B_template)


def test_ours_records_every_start_and_keeps_the_patient_frame():
    pre, r, _ = _held_out("male_tall_slim", 3)
    starts = [a for a in r.attempts if a.stage == "start"]
    n_atlases = len(r.info["atlas_starts"])
    assert len(starts) == r.info["n_starts"] == n_atlases * len(RegistrationParams().multistart.head_offsets_m)
    assert {a.template for a in r.attempts if a.stage == "atlas-fit"} <= set(r.info["atlas_costs_m"])
    R = r.T_B_template[:3, :3] / r.scale
    assert R[:, 1] @ np.array([0, 1.0, 0]) > np.cos(np.radians(30))
    assert R[:, 2] @ np.array([0, 0, 1.0]) > np.cos(np.radians(30))
    assert set(r.info["timings_s"]) == {"atlases_s", "starts_s", "refine_s", "shape_model_s"}


def test_ours_template_choice_restricts_the_atlas_by_sex():
    from echogui.core.atlas import load_atlases

    sex = {n: a.sex for n, a in load_atlases().items()}
    _, r, _ = _held_out("male_tall_slim", 3, template="female")
    members = set(r.info["atlas_starts"])
    assert "template:female" in members and "template:male" not in members
    assert all(sex[n] in ("female", "intermediate") for n in members - {"template:female"})
    assert r.template == "female"


def test_ours_without_phantoms_uses_the_templates_then_falls_back(monkeypatch):
    from echogui.core.registration import multiatlas

    monkeypatch.setattr(multiatlas, "prepare", lambda *a, **k: {})
    pre, r, gt = _held_out("male_tall_slim", 3)
    assert r.method == "ours" and set(r.info["atlas_starts"]) == {"template:male", "template:female"}
    assert r.converged and _tangential(pre, r.template_point_B, gt) < 0.015
    # no member at all: the patient-frame template fit, said so
    p = RegistrationParams(method="ours", atlas_exclude=("male_tall_slim",), multistart=MultiStartParams(templates_as_atlases=False))
    pre, r, gt = _held_out("male_tall_slim", 3, p)
    assert r.method == "template" and "no atlas" in r.info["fallback"]
    assert r.converged and _tangential(pre, r.template_point_B, gt) < 0.010


def test_ours_with_every_start_rejected_does_not_converge_and_says_why():
    p = RegistrationParams(method="ours", atlas_exclude=("male_tall_slim",), fit=FitParams(max_axis_angle_deg=0.0))
    pre, r, _ = _held_out("male_tall_slim", 3, p)
    assert not r.converged and "flipped" in r.reason
    assert np.all(np.isfinite(r.template_point_B))  # still a point to show, never to move to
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

