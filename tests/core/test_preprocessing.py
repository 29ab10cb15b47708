"""Preprocessing on ray-cast stand-in captures: what is kept, what is removed, how accurate."""

import numpy as np
import open3d as o3d
import pytest

import synthetic_body as sb
from echogui.core.errors import InputError
from echogui.core.preprocessing import PreprocessParams, find_bed_plane, preprocess


def _distance_to(mesh, pts):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


@pytest.fixture(scope="module")
def male_raw():
    return sb.simulate_raw_cloud(sb.MALE, seed=3)


@pytest.fixture(scope="module")
def male_result(male_raw):
    return preprocess(male_raw)


def test_stages_are_recorded_in_order_with_counts(male_result):
    names = [s.name for s in male_result.stages]
    assert names == ["input", "voxel", "bed", "sor", "ror", "body", "surface"]
    for s in male_result.stages:
        assert s.count == len(s.points) and s.elapsed_s >= 0
    c = male_result.counts()
    assert c["voxel"] <= c["input"] and c["bed"] < c["voxel"] and c["body"] <= c["ror"] <= c["sor"] <= c["bed"]
    assert len(male_result.points) == len(male_result.normals) == c["surface"]


def test_the_bed_not_the_floor_is_removed(male_raw, male_result):
    # The floor has more returns than the visible bed here; the bed must still be chosen.
    assert np.sum(male_raw[:, 2] < sb.FLOOR_Z + 0.02) > np.sum(np.abs(male_raw[:, 2] - sb.BED_TOP_Z) < 0.005)
    plane = male_result.bed_plane
    assert plane[2] > 0.97 and abs(plane[3] + sb.BED_TOP_Z) < 0.006


def test_only_the_trunk_is_kept_and_it_is_accurate(male_result):
    torso = sb.torso_mesh(sb.MALE, step=0.002)
    d_body = _distance_to(torso, male_result.stage("body").points)
    # No arm, bed or floor cluster survives: every body point is on the trunk (noise aside).
    assert np.percentile(d_body, 99.5) < 0.012
    d = _distance_to(torso, male_result.points)
    rmse, e95 = np.sqrt(np.mean(d ** 2)), np.percentile(d, 95)
    assert rmse <= 0.002 and e95 <= 0.004, (rmse, e95)
    # Cleaning improves on the raw body points (range noise sigma ~2.8 mm).
    assert rmse < 0.7 * np.sqrt(np.mean(d_body ** 2))
    # The chest is covered: the PMI has surface points within 5 mm.
    assert np.min(np.linalg.norm(male_result.points - sb.MALE.pmi(), axis=1)) < 0.005


def test_normals_point_anterior(male_result):
    assert np.all(male_result.normals[:, 2] >= 0)
    assert np.allclose(np.linalg.norm(male_result.normals, axis=1), 1.0)


def test_same_input_same_output(male_raw, male_result):
    again = preprocess(male_raw)
    assert np.array_equal(again.points, male_result.points)


def test_other_patient_frame():
    # Head along -x_B, anterior along +y_B: rotate the capture and say so.
    raw = sb.simulate_raw_cloud(sb.FEMALE, seed=4)
    R = np.array([[0, -1, 0], [0, 0, 1], [-1, 0, 0]], float)  # (x,y,z) -> (-y, z, -x)
    res = preprocess(raw @ R.T, head_axis="-x", anterior_axis="+y")
    back = res.points @ R  # into the stand-in's frame
    d = _distance_to(sb.torso_mesh(sb.FEMALE, step=0.002), back)
    assert np.sqrt(np.mean(d ** 2)) <= 0.002


def test_millimetres_are_refused(male_raw):
    with pytest.raises(InputError, match="millimetres"):
        preprocess(male_raw * 1000.0)


def test_tiny_and_nan_clouds_are_refused():
    with pytest.raises(InputError, match="only"):
        preprocess(np.random.default_rng(0).normal(size=(50, 3)))
    with pytest.raises(InputError, match="only 0 finite"):
        preprocess(np.full((1000, 3), np.nan))


def test_nan_points_are_dropped(male_raw):
    raw = male_raw.copy()
    raw[::50] = np.nan
    res = preprocess(raw)
    assert res.stage("input").count == np.all(np.isfinite(raw), axis=1).sum()


def test_a_cloud_without_a_body_is_refused():
    rng = np.random.default_rng(1)
    bed = np.c_[rng.uniform(-0.35, 0.35, 6000), rng.uniform(-0.3, 0.3, 6000), rng.normal(0, 0.002, 6000)]
    floor = np.c_[rng.uniform(-1, 1, 6000), rng.uniform(-0.3, 0.3, 6000), rng.normal(-0.7, 0.002, 6000)]
    with pytest.raises(InputError, match="body"):
        preprocess(np.vstack([bed, floor]))


def test_parameters_are_one_frozen_dataclass():
    p = PreprocessParams()
    with pytest.raises(Exception):
        p.voxel_m = 0.01  # type: ignore[misc]


def _arms_on_a_bed(rng):
    """Bed top z = 0 with a trunk-like ridge on it and two 5 cm thick arm slabs beside it:
    the arms' tops form a plane above the bed that also has the trunk above it."""
    x, y = rng.uniform(-0.45, 0.45, 40000), rng.uniform(-0.3, 0.3, 40000)
    trunk = np.abs(x) < 0.17
    arms = (np.abs(x) > 0.19) & (np.abs(x) < 0.29)
    z = np.where(trunk, 0.2 * np.sqrt(np.clip(1 - (x / 0.17) ** 2, 0, 1)), np.where(arms, 0.05, 0.0))
    return np.c_[x, y, z + rng.normal(0, 0.002, len(x))]


def test_the_bed_not_the_tops_of_the_arms_is_taken():
    # A "highest plane with a body above" rule takes the arms' tops (5 cm up) and cuts the
    # trunk's sides away with them; the bed is the plane with nothing facing up just below it.
    pts = _arms_on_a_bed(np.random.default_rng(5))
    plane, idx = find_bed_plane(pts, np.array([0.0, 0.0, 1.0]), PreprocessParams())
    assert plane[2] > 0.999 and abs(plane[3]) < 0.002, plane
    assert np.all(np.abs(pts[idx, 2]) < 0.01)


def test_a_tilted_bed_is_found():
    # Back rest raised by 15°: the bed plane is no longer normal to the anterior axis.
    pts = _arms_on_a_bed(np.random.default_rng(6))
    a = np.radians(15.0)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    plane, _ = find_bed_plane(pts @ R.T, np.array([0.0, 0.0, 1.0]), PreprocessParams())
    assert np.degrees(np.arccos(plane[:3] @ R[:, 2])) < 1.0 and abs(plane[3]) < 0.003, plane


def test_a_tilted_flank_beneath_the_bed_does_not_make_the_floor_the_bed():
    # A flank's plane tilted 24 deg (facing up within the bed's angle) passes 5 cm beneath the
    # bed's plane near the origin: it is no support under the bed, which only a parallel plane
    # (the bed under the tops of the arms) is. Counting it made the floor the bed of a
    # shipped phantom's capture (female_thin_small, trial 3).
    from dataclasses import replace

    rng = np.random.default_rng(7)
    x, y = rng.uniform(-0.45, 0.1, 30000), rng.uniform(-0.3, 0.3, 30000)
    trunk = np.abs(x + 0.2) < 0.17
    z = np.where(trunk, 0.2 * np.sqrt(np.clip(1 - ((x + 0.2) / 0.17) ** 2, 0, 1)), 0.0)
    xf = rng.uniform(0.12, 0.3, 6000)
    flank = np.c_[xf, rng.uniform(-0.3, 0.3, 6000), np.tan(np.radians(24.0)) * (xf - 0.12)]
    floor = np.c_[rng.uniform(-0.8, 0.8, 12000), rng.uniform(-0.6, 0.6, 12000), np.full(12000, -0.55)]
    pts = np.r_[np.c_[x, y, z], flank, floor]
    pts = pts + rng.normal(0, 0.002, pts.shape)
    up = np.array([0.0, 0.0, 1.0])
    plane, _ = find_bed_plane(pts, up, PreprocessParams())
    assert plane[2] > 0.999 and abs(plane[3]) < 0.003, plane
    # counting any plane beneath (the rule before) rejects the bed for another plane
    old, _ = find_bed_plane(pts, up, replace(PreprocessParams(), bed_parallel_deg=90.0))
    assert not (old[2] > 0.999 and abs(old[3]) < 0.003), old


def _scene_distance(meshes, pts):
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


def test_the_surface_is_denoised_in_the_chest_region_without_losing_coverage():
    """Issue 11's measure on a known surface: in the chest region and without alignment,
    the preprocessed points lie on the true skin far closer than the raw samples do, the
    visible chest stays as covered (5 mm), and the veil of mixed pixels behind the body's
    outline (every footprint on a depth edge mixed here) is gone."""
    from dataclasses import replace

    from echogui.core.evaluation_surface import in_region_P, region_surface_metrics, visible_surface_samples

    raw = sb.simulate_raw_cloud(sb.MALE, seed=5, cfg=replace(sb.SweepConfig(), mixed_pixel_prob=1.0))
    res = preprocess(raw)
    torso = sb.torso_mesh(sb.MALE, step=0.002)
    V, F = np.asarray(torso.vertices), np.asarray(torso.triangles)
    region = (0.13, -0.06, 0.20)  # |x| <= 13 cm, from 6 cm below the xiphoid to the shoulders
    cover = visible_surface_samples(V, F, np.eye(4), region)
    before = region_surface_metrics(raw, in_region_P(raw, np.eye(4), region), V, F, cover)
    after = region_surface_metrics(res.points, in_region_P(res.points, np.eye(4), region), V, F, cover)
    assert after["e_rmse_m"] < 0.35 * before["e_rmse_m"] and after["e_rmse_m"] < 0.0015, (before, after)
    assert after["e95_m"] < 0.003 and after["e95_m"] < 0.5 * before["e95_m"]
    assert after["coverage"] >= 0.95 * before["coverage"] and before["coverage"] > 0.9
    # The veil: raw returns far (> 1 cm) from every surface of the scene, above the bed.
    d_scene = _scene_distance(sb.scene_meshes(sb.MALE), raw)
    veil = (d_scene > 0.010) & (raw[:, 2] > sb.BED_TOP_Z + 0.015)
    assert veil.sum() > 200
    assert np.max(_scene_distance([torso], res.points)) < 0.006


def test_the_paper_s_poisson_surface_is_still_available(male_raw, male_result):
    res = preprocess(male_raw, PreprocessParams(surface_method="poisson"))
    assert [s.name for s in res.stages][-2:] == ["poisson", "surface"]
    assert res.mesh_triangles is not None and len(res.mesh_triangles) > 100
    torso = sb.torso_mesh(sb.MALE, step=0.002)
    rmse = lambda pts: float(np.sqrt(np.mean(_distance_to(torso, pts) ** 2)))  # noqa: E731
    # the fitted quadrics are the closer surface of the two
    assert rmse(male_result.points) < rmse(res.points) < 0.002
    with pytest.raises(ValueError, match="surface method"):
        preprocess(male_raw, PreprocessParams(surface_method="spline"))


def test_the_surface_stage_reports_what_the_fit_did(male_result):
    info = male_result.stage("surface").info
    assert 0.0005 < info["median_distance_m"] < 0.005 and 0.001 <= info["median_sigma_m"] < 0.006
    assert info["nodes"] > 100 and info["dropped"] >= 0
    assert male_result.surface_residual_m.shape == (len(male_result.points),)
