"""The chest shape model (core/shape_model.py): built from the shipped phantoms' shared hm08
topology, fitted to scans. The held-out end-to-end figures are in tests/core/test_registration.py."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from echogui.core import shape_model as sm
from echogui.core.atlas import load_atlases, template_atlas
from echogui.core.phantoms import load_template


@pytest.fixture(scope="module")
def atlases():
    return load_atlases()


def test_every_member_is_its_own_coefficients(atlases):
    model = sm.build(atlases)
    assert model.members == tuple(sorted(atlases))
    K = len(atlases) - 1
    assert model.modes.shape == (K, len(model.vertex_index), 3) and model.pmi_modes.shape == (K, 3)
    assert np.all(np.diff(model.sd) <= 0) and model.sd[-1] > 0
    for n, a in atlases.items():
        b = model.coefficients[n]
        assert np.allclose(model.shape(b), a.vertices[model.vertex_index], atol=1e-9)
        assert np.allclose(model.pmi(b), a.p_T, atol=1e-9)


def test_built_over_the_chest_every_member_shows_and_memoised(atlases):
    model = sm.build(atlases)
    for a in atlases.values():
        assert a.chest[model.vertex_index].all()
    assert len(model.vertex_index) > 250
    assert sm.build(dict(atlases)) is model  # same bodies: the same model
    loo = sm.build({n: a for n, a in atlases.items() if n != "male_thin"})
    assert "male_thin" not in loo.members and len(loo.sd) == len(atlases) - 2
    assert sm.build(atlases, sm.ShapeModelParams(modes=4)).sd.shape == (4,)


def test_templates_carry_no_mesh_and_too_few_bodies_make_no_model(atlases):
    tpl = {"template:male": template_atlas("male", load_template("male"))}
    assert sm.build(tpl) is None
    three = {n: atlases[n] for n in ("male_thin", "male_heavy", "female_muscular")}
    assert sm.build({**three, **tpl}) is None  # min_members = 4


def _scan_of(atlas, T):
    """A member's own chest cloud (ray-cast like the templates) placed by the rigid T."""
    pts = atlas.points @ T[:3, :3].T + T[:3, 3]
    return pts, atlas.normals @ T[:3, :3].T


def test_fit_finds_a_member_body_from_the_mean_shape_and_a_wrong_pose(atlases):
    model = sm.build(atlases)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 4, degrees=True).as_matrix()
    T[:3, 3] = (-0.5, -0.3, -0.2)
    a = atlases["male_heavy"]
    pts, nrm = _scan_of(a, T)
    T0 = T.copy()
    T0[:3, 3] += (0.008, -0.010, 0.004)  # 1.3 cm and the average body to start from
    T0[:3, :3] = Rotation.from_euler("x", 2, degrees=True).as_matrix() @ T0[:3, :3]
    f = sm.fit(model, pts, nrm, T0, None)
    truth = T[:3, :3] @ a.p_T + T[:3, 3]
    assert np.linalg.norm(f.point_B - truth) < 0.003
    start = T0[:3, :3] @ model.pmi(np.zeros(len(model.sd))) + T0[:3, 3]
    assert np.linalg.norm(start - truth) > 0.010  # the fit did the work
    assert f.rms_m < 0.002 and f.n_pairs > 1000
    assert np.allclose(f.T_B_P[:3, :3].T @ f.T_B_P[:3, :3], np.eye(3), atol=1e-9)  # rigid
    # deterministic
    g = sm.fit(model, pts, nrm, T0, None)
    assert np.array_equal(f.point_B, g.point_B) and np.array_equal(f.coefficients, g.coefficients)


def test_a_similarity_start_has_its_scale_taken_out(atlases):
    # the multi-atlas pose is a similarity: its scale must not shrink the model's body
    model = sm.build(atlases)
    a = atlases["female_muscular"]
    pts, nrm = _scan_of(a, np.eye(4))
    T0 = np.diag([0.92, 0.92, 0.92, 1.0])
    c = model.mean.mean(axis=0)
    T0[:3, 3] = c - 0.92 * c  # scaled about the chest centre: the same centre
    f = sm.fit(model, pts, nrm, T0, model.coefficients["female_average"])
    assert np.linalg.norm(f.point_B - a.p_T) < 0.003


def test_a_scan_with_nothing_near_the_model_is_a_fit_error(atlases):
    model = sm.build(atlases)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.1, 0.1, (2000, 3)) + (3.0, 0, 0)
    nrm = np.tile([0, 0, 1.0], (2000, 1))
    with pytest.raises(sm.FitError, match="pairs"):
        sm.fit(model, pts, nrm, np.eye(4))
