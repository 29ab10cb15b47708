"""Multi-atlas PMI transfer (core/atlas.py) on the shipped phantoms: atlas construction,
memoisation, leave-one-out exclusion, fusion, and the method='atlas' branch end to end."""

import time

import numpy as np
import pytest

from echogui.core import atlas as A
from echogui.core.phantoms import list_phantoms, load_phantom, load_template
from echogui.core.registration import RegistrationParams, multiatlas, register
from echogui.core.registration.atlas_fit import weighted_geometric_median
from echogui.core.registration.toolbox import apply, scaled_icp


def test_atlas_cloud_is_a_chest_front_with_its_pmi_on_a_ray():
    a = A.build_atlas("male_heavy")
    ph = load_phantom("male_heavy")
    assert 2000 < len(a.points) < 6000
    assert np.allclose(a.p_T, ph.pmi_m)
    # the grid is aligned with the PMI's ray: one atlas point sits on (or within mm of) it
    assert np.min(np.linalg.norm(a.points - ph.pmi_m, axis=1)) < 0.002
    assert np.all(a.normals[:, 2] > 0.2)
    lm = ph.landmarks_m
    assert a.points[:, 0].max() < lm["shoulder_joint_left"][0]
    assert a.points[:, 1].min() >= lm["xiphisternal_junction"][1] - 0.0801
    # the body itself, for the shape model: hm08 vertex order, its chest front marked
    assert np.array_equal(a.vertices, ph.vertices)
    chest = a.vertices[a.chest]
    assert 300 < len(chest) < 600
    assert chest[:, 1].min() >= lm["xiphisternal_junction"][1] - 0.0801
    assert chest[:, 0].max() < lm["shoulder_joint_left"][0] and chest[:, 2].min() > 0.5 * ph.pmi_m[2]


def test_memoised_and_exclusion():
    full = A.load_atlases()
    assert sorted(full) == list_phantoms()
    t0 = time.perf_counter()
    loo = A.load_atlases(exclude=("male_thin",))
    assert time.perf_counter() - t0 < 0.05  # built once per process
    assert "male_thin" not in loo and len(loo) == len(full) - 1
    assert "female_average" not in A.load_atlases(exclude="female_average")


def test_weighted_geometric_median_ignores_an_outlier():
    P = np.array([[0.0, 0, 0], [0.001, 0, 0], [-0.001, 0, 0], [0, 0.001, 0], [0.2, 0.2, 0]])
    m = weighted_geometric_median(P, np.ones(5))
    assert np.linalg.norm(m) < 0.002


def test_scaled_icp_start_equals_the_given_similarity():
    """With zero iterations' worth of motion (target = the moved source), the start is T."""
    import open3d as o3d

    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.1, 0.4, 0.2], [0.1, 0.6, 0.25], (400, 3))
    T = np.eye(4)
    T[:3, :3] *= 0.9
    T[:3, 3] = [-0.5, -0.3, -0.2]
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(apply(T, pts)))
    tgt.estimate_normals()
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    out = scaled_icp(src, tgt, T, 1.0, 0.01, 30, 0.005)
    assert np.abs(apply(out, pts) - apply(T, pts)).max() < 1e-3


@pytest.fixture(scope="module")
def male_thin_scan():
    """A clean LiDAR-like view of male_thin in {B} (first hits of rays straight down)."""
    import open3d as o3d

    ph = load_phantom("male_thin")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(ph.vertices.astype(np.float32)), o3d.core.Tensor(ph.faces.astype(np.uint32)))
    X, Y = np.meshgrid(np.arange(-0.22, 0.22, 0.004), np.arange(0.05, 0.75, 0.004), indexing="ij")
    rays = np.zeros((X.size, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = X.ravel(), Y.ravel(), 1.0, -1.0
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    ok = np.isfinite(t) & (t < 0.95)
    pts = rays[ok, :3].astype(float)
    pts[:, 2] -= t[ok]
    pts = pts @ ph.T_B_P[:3, :3].T + ph.T_B_P[:3, 3]
    return pts, ph.pmi_B_m


def test_atlas_method_leave_one_out(male_thin_scan):
    pts, gt = male_thin_scan
    tpl = {k: load_template(k) for k in ("male", "female")}
    p = RegistrationParams(method="atlas", atlas_exclude=("male_thin",))
    r = register(pts, np.zeros_like(pts), "auto", p, templates=tpl)
    assert r.method == "atlas" and r.converged, r.reason
    assert "male_thin" not in r.info["atlas_used"] and "male_thin" not in r.info["atlas_costs_m"]
    assert len(r.info["atlas_used"]) == p.atlas.k
    assert np.linalg.norm(r.template_point_B - gt) < 0.02
    # deterministic
    r2 = register(pts, np.zeros_like(pts), "auto", p, templates=tpl)
    assert np.array_equal(r.template_point_B, r2.template_point_B)


# --- 'ours': the multi-start multi-atlas method's pieces


def test_template_atlas_keeps_the_annotation_and_is_memoised():
    tpl = load_template("female")
    a = A.template_atlas("female", tpl)
    assert a.name == "template:female" and a.sex == "female"
    assert np.array_equal(a.points, tpl.points) and np.array_equal(a.p_T, tpl.p_T)
    assert A.template_atlas("female", tpl) is a


def test_map_keeps_the_order_of_its_items_on_threads():
    items = list(range(20))
    out = multiatlas.map_ordered(lambda i: (time.sleep(0.001 * (20 - i)), i * i)[1], items, 2)
    assert out == [i * i for i in items]


def test_prefetch_and_prepare_give_the_same_prepared_atlases():
    p = RegistrationParams()
    th = multiatlas.prefetch(p)
    assert multiatlas.prefetch(p) is th  # once per process
    th.join(timeout=60)
    atl = multiatlas.prepare(p)
    assert sorted(atl) == list_phantoms()
    src, coarse, start, fp = multiatlas._prepare_ms(atl["male_thin"], p)
    assert len(start.points) < len(coarse.points) < len(src.points) <= len(atl["male_thin"].points)
    assert multiatlas._prepare_ms(atl["male_thin"], p)[0] is src


def test_ours_leave_one_out_on_a_clean_scan(male_thin_scan):
    pts, gt = male_thin_scan
    tpl = {k: load_template(k) for k in ("male", "female")}
    p = RegistrationParams(method="ours", atlas_exclude=("male_thin",))
    r = register(pts, np.zeros_like(pts), "auto", p, templates=tpl)
    assert r.method == "ours" and r.converged, r.reason
    assert "male_thin" not in r.info["atlas_costs_m"] and "male_thin" not in r.info["atlas_starts"]
    assert "template:male" in r.info["atlas_starts"]  # the templates are members too
    assert np.linalg.norm(r.template_point_B - gt) < 0.02
    r2 = register(pts, np.zeros_like(pts), "auto", p, templates=tpl)
    assert np.array_equal(r.template_point_B, r2.template_point_B)


def test_disk_cache_round_trip_and_a_corrupt_file_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("ECHOGUI_CACHE_DIR", str(tmp_path))
    names = ["male_thin", "female_muscular"]
    built = {n: A.build_atlas(n) for n in names}
    stale = tmp_path / "atlases-0123456789abcdef01234567.npz"  # left by an earlier version
    stale.write_bytes(b"old")
    (tmp_path / "other.txt").write_text("not ours")
    A._write_disk_cache(built, 0.005, None)
    files = list(tmp_path.glob("atlases-*.npz"))
    assert len(files) == 1 and files[0] == A._cache_path(names, 0.005, None)
    assert not stale.exists() and (tmp_path / "other.txt").exists()
    back = A._read_disk_cache(names, 0.005, None)
    for n in names:
        for k in ("points", "normals", "p_T", "n_T", "vertices", "chest"):
            assert np.array_equal(getattr(back[n], k), getattr(built[n], k))
        assert back[n].sex == built[n].sex and back[n].meta == built[n].meta
    assert A._read_disk_cache(["male_thin"], 0.005, None) is None  # another set: another file
    files[0].write_bytes(b"not a zip")
    assert A._read_disk_cache(names, 0.005, None) is None
