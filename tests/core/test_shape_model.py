"""The chest shape model (core/shape_model.py): built from its own seeded members
(resources/shape_model/, never a phantom of any benchmark), fitted to scans. End-to-end
figures of 'ours' are in tests/core/test_registration.py and benchmarks/accuracy.py."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from echogui.core import shape_model as sm
from echogui.core.atlas import load_atlases
from echogui.core.errors import InputError
from echogui.core.phantoms import list_phantoms


@pytest.fixture(scope="module")
def members():
    return sm.load_members()


@pytest.fixture(scope="module")
def model():
    return sm.chest_model(sm.ShapeModelParams())


def test_members_are_their_own_family_and_every_member_is_its_own_coefficients(members):
    assert len(members.names) >= 200 and len(set(members.names)) == len(members.names)
    bodies = {n.split("~")[0] for n in members.names}
    assert not bodies & set(list_phantoms())           # no shipped phantom is a member
    assert set(members.sex) <= {"male", "female", "intermediate"}
    full = sm.build(members.vectors, members.names, members.vertex_index, modes=0)
    m = len(members.vertex_index)
    for i in (0, 7, len(members.names) - 1):
        b = full.coefficients[members.names[i]]
        centred = members.vectors[i, :3 * m].reshape(m, 3)
        c = full.centre_P[i]
        assert np.allclose(full.shape(b), centred - c, atol=1e-9)
        assert np.allclose(full.pmi(b), members.vectors[i, 3 * m:] - c, atol=1e-9)


def test_model_is_memoised_filtered_and_truncated(model, members):
    assert sm.chest_model(sm.ShapeModelParams()) is model
    assert model.sd.shape == (30,) and np.all(np.diff(model.sd) <= 0) and model.sd[-1] > 0
    body = members.names[0].split("~")[0]
    loo = sm.chest_model(sm.ShapeModelParams(), exclude=(body,))
    assert not any(n.split("~")[0] == body for n in loo.members)      # its deformed copies go too
    assert len(loo.members) < len(model.members)
    women = sm.chest_model(sm.ShapeModelParams(), sexes=("female", "intermediate"))
    assert 0 < len(women.members) < len(model.members)
    six = model.truncated(6)
    assert six.sd.shape == (6,) and np.array_equal(six.mean, model.mean)


def test_gender_regression_tells_men_from_women(model, members):
    idx = {n: i for i, n in enumerate(members.names)}
    g = np.array([model.gender(model.coefficients[n]) for n in model.members])
    truth = np.array([members.gender[idx[n]] for n in model.members])
    assert np.corrcoef(g, truth)[0, 1] > 0.8


def test_missing_or_malformed_members_are_an_input_error(tmp_path):
    with pytest.raises(InputError, match="shape model"):
        sm.load_members(tmp_path)
    (tmp_path / "members.json").write_text('{"quantum_m": 1e-5}')
    np.savez(tmp_path / "members.npz", names=np.array(["a"]), sex=np.array(["male"]), gender=np.zeros(1),
             vertex_index=np.arange(3), quanta=np.zeros((1, 5), np.int32))
    with pytest.raises(InputError, match="malformed"):
        sm.load_members(tmp_path)


def _scan(name, T):
    a = load_atlases()[name]   # a shipped phantom's ray-cast chest: a body the model never saw
    return a.points @ T[:3, :3].T + T[:3, 3], a.normals @ T[:3, :3].T, T[:3, :3] @ a.p_T + T[:3, 3], a


def test_fit_finds_a_held_out_body_from_the_mean_shape_and_a_wrong_pose(model):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 4, degrees=True).as_matrix()
    T[:3, 3] = (-0.5, -0.3, -0.2)
    pts, nrm, truth, a = _scan("male_heavy", T)
    c = a.vertices[model.vertex_index].mean(axis=0)   # the same hm08 vertices: its chest centre
    T0 = np.eye(4)
    T0[:3, :3] = Rotation.from_euler("x", 2, degrees=True).as_matrix() @ T[:3, :3]
    T0[:3, 3] = T[:3, :3] @ c + T[:3, 3] + (0.008, -0.010, 0.004)
    f = sm.fit(model, pts, nrm, T0, None)
    start = T0[:3, :3] @ model.pmi(np.zeros(len(model.sd))) + T0[:3, 3]
    assert np.linalg.norm(f.point_B - truth) < 0.012          # a body outside the model's span
    assert np.linalg.norm(f.point_B - truth) < 0.5 * np.linalg.norm(start - truth)  # the fit did the work
    assert f.rms_m < 0.003 and f.n_pairs > 500 and 0.0 < f.coverage <= 1.0
    assert np.allclose(f.T_B_P[:3, :3].T @ f.T_B_P[:3, :3], np.eye(3), atol=1e-9)  # rigid
    assert f.pmi_cov_B.shape == (3, 3) and np.all(np.linalg.eigvalsh(f.pmi_cov_B) > 0)
    g = sm.fit(model, pts, nrm, T0, None)
    assert np.array_equal(f.point_B, g.point_B) and np.array_equal(f.coefficients, g.coefficients)


def test_an_occluder_in_front_of_the_chest_is_left_out(model):
    T = np.eye(4)
    pts, nrm, truth, a = _scan("female_average", T)
    c = a.vertices[model.vertex_index].mean(axis=0)
    T0 = np.eye(4)
    T0[:3, 3] = c
    clean = sm.fit(model, pts, nrm, T0, None)
    # a forearm lying across the lower chest: a slab 4 cm in front of the skin
    rng = np.random.default_rng(3)
    arm = np.c_[rng.uniform(c[0] - 0.12, c[0] + 0.12, 1500), rng.uniform(c[1] - 0.10, c[1] - 0.05, 1500),
                np.full(1500, pts[:, 2].max() + 0.04)]
    occluded = sm.fit(model, np.vstack([pts, arm]), np.vstack([nrm, np.tile([0, 0, 1.0], (1500, 1))]), T0, None)
    assert np.linalg.norm(occluded.point_B - clean.point_B) < 0.004


def test_a_scan_with_nothing_near_the_model_is_a_fit_error(model):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.1, 0.1, (2000, 3)) + (3.0, 0, 0)
    nrm = np.tile([0, 0, 1.0], (2000, 1))
    with pytest.raises(sm.FitError, match="pairs"):
        sm.fit(model, pts, nrm, np.eye(4))
