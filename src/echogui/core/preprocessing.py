"""Raw two-sweep cloud -> cleaned chest surface (the paper's II-C preprocessing).

Stages, each kept with its output and count so the GUI can show every step:

1. ``input``      finite points only; a cloud whose extent says millimetres is refused.
2. ``voxel``      voxel downsampling for a uniform density.
3. ``bed``        the bed is found as the highest plane whose normal is near the anterior
                  axis *and* that has a body's worth of points above it (so neither the
                  floor nor a flat patch of chest is taken for it); its inliers and everything
                  below it (floor, bed sides) are removed. Planes are proposed by points and
                  their normals (see `find_bed_plane`), not by random sampling.
4. ``sor``/``ror`` statistical, then radius outlier removal (floating returns, outliers).
5. ``body``       DBSCAN; the body is the cluster with the largest count x anterior extent
                  (arms on the bed are low and smaller; leftovers of the bed are flat).
6. ``surface``    the denoised chest surface (core.surface_fit): robust local quadrics
                  fitted to the body points, every point moved onto them along the
                  surface normal, its normal from the fit; returns off the surface (the veil
                  of mixed pixels behind the body's outline, residual outliers) dropped. One
                  output point per kept measured point: the LiDAR's sampling and coverage
                  stay, nothing is invented beyond the data, and the range noise (sigma
                  2-4 mm for the C1 at these stand-offs) is replaced by the fit's (< 1 mm).

With ``surface_method="poisson"`` (the paper's II-C) stage 6 is instead ``poisson``:
screened Poisson reconstruction (n_threads=1 for bit-identical output), trimmed twice
(vertices below a density quantile, then vertices farther than ``trim_distance_m`` from any
body point), then ``surface``: the body points within ``surface_max_distance_m`` of the mesh,
projected onto it, with its facets' normals.

Everything is deterministic: no stage draws random numbers, Poisson runs on one thread and
open3d's other stages used here are per-point (normals, outlier removal) or order-independent.
Times (wall and process CPU) are kept per stage (`Stage.elapsed_s`, `Stage.cpu_s`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from echogui.core.errors import InputError
from echogui.core.geometry import parse_axis
from echogui.core.surface_fit import SurfaceFitParams, fit_surface


@dataclass(frozen=True)
class PreprocessParams:
    """All preprocessing parameters; defaults work on simulated RPLIDAR C1 sweeps at 0.3–0.5 m."""

    min_points: int = 500
    max_extent_m: float = 20.0             # larger than any room: the cloud is in millimetres
    voxel_m: float = 0.004
    # bed plane
    plane_distance_m: float = 0.006
    plane_search_voxel_m: float = 0.010
    plane_normal_radius_m: float = 0.04    # local normals of the coarse copy that propose planes
    plane_hypotheses: int = 200            # anterior-facing seed points (one plane each)
    plane_hypothesis_band_m: float = 0.015  # support band of a seed's plane before the refit
    plane_max_angle_deg: float = 25.0      # normal vs anterior axis
    plane_max_candidates: int = 4
    plane_min_fraction: float = 0.03    # of the coarse cloud
    bed_min_body_fraction: float = 0.15    # of points >= body_min_height_m above the plane
    body_min_height_m: float = 0.04
    bed_support_depth_m: float = 0.15      # no upward-facing surface this close below the bed ...
    bed_max_below_fraction: float = 0.02   # ... beyond this fraction of the coarse cloud
    bed_sink_m: float = 0.04               # ... except a soft mattress's dip around the body
    bed_parallel_deg: float = 5.0          # another plane beneath counts as the bed's support only
                                           # this near parallel (a flank's tilted plane is none)
    bed_margin_m: float = 0.010            # keep points this far above the bed
    # outliers
    sor_neighbours: int = 20
    sor_std_ratio: float = 2.0
    ror_radius_m: float = 0.012
    ror_min_points: int = 6
    # clustering
    dbscan_eps_m: float = 0.015
    dbscan_min_points: int = 10
    min_body_points: int = 300
    # The surface: "quadrics" (core.surface_fit: robust local quadrics, every body point moved
    # onto them) or "poisson" (the paper's screened Poisson mesh, points projected onto it).
    # On Table II (benchmarks/accuracy.py; chest region, unaligned, 1.5x the C1's noise at
    # the farthest stand-off) quadrics: RMSE 0.9-1.0 mm, e95 1.9-2.0 mm, normal at the PMI
    # 3 deg median, 0.15 s CPU; Poisson: 1.4-1.5 mm, 2.7-3.1 mm, 15 deg (its facets), 0.45 s.
    surface_method: str = "quadrics"
    surface_fit: SurfaceFitParams = SurfaceFitParams()
    # Poisson (surface_method "poisson")
    normal_radius_m: float = 0.02
    normal_max_nn: int = 30
    # The Poisson surface is the denoiser: its finest cells set how far it averages. Depth 6
    # gives ~10 mm cells on a chest's 0.6 m bounding cube. `poisson_cell_m` sets the cell
    # size instead (depth from the cloud's extent, rounded, clamped to 4..8): 0.02 (depth 5)
    # measured a better surface and 0.2 s less CPU (chest RMSE 0.60-0.79 mm against
    # 0.64-0.96 at the C1 noise of rplidar-c1.md, 0.68-0.98 against 0.96-1.52 at 1.5x it)
    # but a worse estimate: the registration, tuned on this surface, went from 4.2 to 11.6 mm
    # mean e_par on 9 trials of trial set 0 (issue 11's note). Not the default for that.
    poisson_depth: int = 6                 # 8 cost ~0.2 s more CPU and left more range noise (RMSE 1.5 vs 1.3 mm)
    poisson_cell_m: float | None = None
    poisson_scale: float = 1.1
    poisson_samples_per_node: float = 4.0  # > default 1.5: smoother and ~2x faster on C1 noise
    density_quantile: float = 0.05
    trim_distance_m: float = 0.010
    surface_max_distance_m: float = 0.008
    project_to_surface: bool = True
    # Normals of the output: the triangle's each point lands on (marching-cubes facets: 10 deg
    # median from the true normal at the PMI), or with `interpolate_normals` the mesh's vertex
    # normals interpolated there (5 deg). The registration was tuned on the triangle normals:
    # interpolated ones took its mean e_par on 9 trials from 4.2 to 5.4 mm (issue 11's note).
    interpolate_normals: bool = False


@dataclass
class Stage:
    name: str
    points: np.ndarray
    count: int
    elapsed_s: float
    info: dict = field(default_factory=dict)
    cpu_s: float = 0.0      # process CPU time: wall time alone misleads on a shared machine


@dataclass
class PreprocessResult:
    stages: list[Stage]
    points: np.ndarray                  # cleaned surface points (N,3), {B}
    normals: np.ndarray                 # unit normals pointing anterior (out of the body)
    mesh_vertices: np.ndarray | None = None
    mesh_triangles: np.ndarray | None = None
    bed_plane: np.ndarray | None = None  # (a,b,c,d), n·x + d = 0, n toward anterior
    # "quadrics": the fit's nodes (K,3) and each output point's signed distance before it
    # was moved onto the surface (its range noise, as the fit saw it)
    surface_nodes: np.ndarray | None = None
    surface_residual_m: np.ndarray | None = None

    def stage(self, name: str) -> Stage:
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(name)

    def counts(self) -> dict[str, int]:
        return {s.name: s.count for s in self.stages}


def check_cloud(points: np.ndarray, params: PreprocessParams = PreprocessParams(), source=None) -> np.ndarray:
    """Finite (N,3) float64 points in metres, or InputError saying what is wrong."""
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"point cloud must be (N, 3), got shape {p.shape}", source)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < params.min_points:
        raise InputError(f"point cloud has only {len(p)} finite points (need at least {params.min_points})", source)
    lo, hi = np.percentile(p, [1, 99], axis=0)
    extent = float(np.max(hi - lo))
    if extent > params.max_extent_m:
        raise InputError(f"point cloud spans {extent:.0f} units: it looks like millimetres, "
                         "but clouds must be in metres (divide by 1000)", source)
    if extent < 0.05:
        raise InputError(f"point cloud spans only {extent * 1000:.1f} mm: no body in it", source)
    return p


def _pcd(points, normals=None):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=float)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=float))
    return pcd


def find_bed_plane(points: np.ndarray, anterior: np.ndarray, params: PreprocessParams):
    """The bed: the highest anterior-facing plane with a body above it and no upward-facing
    surface just beneath it -> ((a,b,c,d), inlier indices) or None.

    The bed is known to face roughly along the anterior axis, so plane hypotheses are not
    drawn at random: anterior-facing points of a coarse (``plane_search_voxel_m``) copy,
    taken at a fixed stride, each propose the plane through them with their local normal
    (a point and its normal fix a plane, so ~200 hypotheses cover bed and floor many times,
    where three-point RANSAC needed 500 draws per plane). The best-supported one is refined
    by least squares, its inliers removed, and so on: no random numbers, no threads to pin,
    and ~0.09 s of CPU instead of ~0.24 s for open3d's RANSAC on a 20,000-point cloud. The
    chosen plane is refitted on the full cloud, and its inliers are taken there by distance.
    "Nothing facing up beneath" is what tells the bed from the tops of arms lying on it,
    which the highest-plane rule alone took for the bed in most simulated captures."""
    import open3d as o3d

    anterior = np.asarray(anterior, float)
    pcd = _pcd(points).voxel_down_sample(params.plane_search_voxel_m)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(params.plane_normal_radius_m, 30))
    sub = np.asarray(pcd.points)
    nrm = np.asarray(pcd.normals)
    nrm = nrm * np.sign(nrm @ anterior + 1e-12)[:, None]
    cos_max = np.cos(np.radians(params.plane_max_angle_deg))
    facing = nrm @ anterior >= cos_max
    seeds = np.flatnonzero(facing)
    seeds = seeds[:: max(1, int(np.ceil(len(seeds) / params.plane_hypotheses)))]
    min_inliers = max(30, int(params.plane_min_fraction * len(sub)))
    # Local normals are a few degrees off on noisy data, so hypotheses are scored with a
    # looser band; the least-squares refit then tightens the plane to plane_distance_m.
    band = params.plane_hypothesis_band_m
    offsets = np.einsum("hk,hk->h", nrm[seeds], sub[seeds])
    inside = np.abs(sub @ nrm[seeds].T - offsets) <= band        # (points, hypotheses)
    alive = np.ones(len(sub), bool)
    candidates = []
    for _ in range(params.plane_max_candidates * 3):
        if len(candidates) >= params.plane_max_candidates or alive.sum() < min_inliers:
            break
        counts = inside[alive].sum(axis=0)
        h = int(np.argmax(counts))
        if counts[h] < min_inliers:
            break
        plane = _refit_plane(sub[alive], np.append(nrm[seeds[h]], -offsets[h]), band, params.plane_distance_m)
        if plane is None:
            inside[:, h] = False
            continue
        if plane[:3] @ anterior < 0:
            plane = -plane
        on = np.abs(sub @ plane[:3] + plane[3]) <= params.plane_distance_m
        n_on = int(np.count_nonzero(on & alive))
        alive &= ~on
        inside[:, h] = False  # this hypothesis is used up even if its refit removed nothing
        if n_on >= min_inliers and plane[:3] @ anterior >= cos_max:
            candidates.append(plane)
    best = None
    cos_parallel = np.cos(np.radians(params.bed_parallel_deg))
    for plane in candidates:
        height = points @ plane[:3] + plane[3]
        above = np.count_nonzero(height > params.body_min_height_m)
        if above < params.bed_min_body_fraction * len(points):
            continue  # a flat patch of chest or the top of something: no body above it
        # Nothing may face up just beneath the bed: that is the bed itself under the top of
        # the arms, or the chest under a plane cut through the body. (The bed's sides lie
        # beneath it too, but they face sideways.) A soft mattress dips by up to 3 cm where
        # the body lies, and the dip faces up just beneath the bed's plane (measured: that dip
        # alone made the floor the bed in 6 of 60 widened trials). So within the dip's depth
        # only another *plane* beneath counts (the bed under the flat tops of the arms); a
        # curved dip does not.
        h_sub = sub @ plane[:3] + plane[3]
        below = (h_sub < -params.bed_sink_m) & (h_sub > -params.bed_support_depth_m) & facing
        if np.count_nonzero(below) > params.bed_max_below_fraction * len(sub):
            continue
        # (a tilted plane, a flank's, crosses beneath the bed somewhere whatever its offset:
        # only a parallel one is the bed under the tops of the arms; measured: a flank's plane
        # tilted 24 deg made the floor the bed of a shipped phantom's capture)
        if any(2.0 * params.plane_distance_m < _offset(plane, anterior) - _offset(other, anterior)
               < params.bed_support_depth_m and abs(plane[:3] @ other[:3]) >= cos_parallel for other in candidates):
            continue
        if best is None or _offset(plane, anterior) > _offset(best, anterior):
            best = plane
    if best is None:
        return None
    refined = _refit_plane(points, best, params.plane_distance_m, params.plane_distance_m)
    if refined is not None:
        best = refined if refined[:3] @ anterior >= 0 else -refined
    return best, np.flatnonzero(np.abs(points @ best[:3] + best[3]) <= params.plane_distance_m)


def _refit_plane(points, plane, band, distance, iterations=3):
    """Least-squares plane (unit normal, n·x + d = 0) through the points within `band` of
    `plane`, re-selected with `distance` after each fit; None if too few points support it."""
    thr = band
    for _ in range(iterations):
        sel = points[np.abs(points @ plane[:3] + plane[3]) <= thr]
        if len(sel) < 3:
            return None
        c = sel.mean(axis=0)
        w, v = np.linalg.eigh(np.cov((sel - c).T))
        n = v[:, 0] * (1.0 if v[:, 0] @ plane[:3] >= 0 else -1.0)
        plane = np.append(n, -n @ c)
        thr = distance
    return plane


def _offset(plane, anterior):
    # Position of the plane along the anterior axis (higher = larger).
    return -plane[3] * (plane[:3] @ anterior)


def preprocess(points: np.ndarray, params: PreprocessParams = PreprocessParams(), head_axis: str = "+y",
               anterior_axis: str = "+z", source=None) -> PreprocessResult:
    import open3d as o3d

    anterior = parse_axis(anterior_axis)
    parse_axis(head_axis)
    stages: list[Stage] = []

    c0 = time.process_time()

    def record(name, pts, t0, **info):
        nonlocal c0
        c1 = time.process_time()
        stages.append(Stage(name, pts, len(pts), time.perf_counter() - t0, info, cpu_s=c1 - c0))
        c0 = c1

    t0 = time.perf_counter()
    p = check_cloud(points, params, source)
    record("input", p, t0, dropped_nonfinite=int(len(points) - len(p)))

    t0 = time.perf_counter()
    p = np.asarray(_pcd(p).voxel_down_sample(params.voxel_m).points)
    record("voxel", p, t0, voxel_m=params.voxel_m)

    t0 = time.perf_counter()
    bed = find_bed_plane(p, anterior, params)
    if bed is None:
        raise InputError("no bed plane with a body above it was found (is the anterior axis right?)", source)
    plane, idx = bed
    height = p @ plane[:3] + plane[3]
    keep = height > params.bed_margin_m
    keep[idx] = False
    p = p[keep]
    record("bed", p, t0, plane=plane.tolist(), bed_inliers=int(len(idx)))

    t0 = time.perf_counter()
    pcd = _pcd(p)
    pcd, _ = pcd.remove_statistical_outlier(params.sor_neighbours, params.sor_std_ratio)
    record("sor", np.asarray(pcd.points), t0)
    t0 = time.perf_counter()
    pcd, _ = pcd.remove_radius_outlier(params.ror_min_points, params.ror_radius_m)
    p = np.asarray(pcd.points)
    record("ror", p, t0)

    t0 = time.perf_counter()
    if len(p) < params.min_body_points:
        raise InputError(f"only {len(p)} points above the bed: no body in the cloud", source)
    labels = np.asarray(pcd.cluster_dbscan(params.dbscan_eps_m, params.dbscan_min_points, print_progress=False))
    best, best_score = -1, -1.0
    h = p @ plane[:3] + plane[3]
    for lab in np.unique(labels[labels >= 0]):
        m = labels == lab
        score = m.sum() * float(np.percentile(h[m], 95))
        if score > best_score:
            best, best_score = lab, score
    if best < 0:
        raise InputError("no point cluster above the bed: no body in the cloud", source)
    p = p[labels == best]
    if len(p) < params.min_body_points or np.percentile(p @ plane[:3] + plane[3], 95) < params.body_min_height_m:
        raise InputError(f"the largest cluster above the bed ({len(p)} points) is not a body", source)
    record("body", p, t0, n_clusters=int(labels.max() + 1))

    t0 = time.perf_counter()
    if params.surface_method == "poisson":
        out, nrm, mesh = _poisson_surface(p, anterior, params, record, source)
        return PreprocessResult(stages=stages, points=out, normals=nrm, mesh_vertices=np.asarray(mesh.vertices),
                                mesh_triangles=np.asarray(mesh.triangles), bed_plane=plane)
    if params.surface_method != "quadrics":
        raise ValueError(f"unknown surface method {params.surface_method!r} (quadrics, poisson)")
    fit = fit_surface(p, anterior, params.surface_fit)
    if len(fit.points) < params.min_body_points:
        raise InputError(f"only {len(fit.points)} body points lie on a fitted surface: no body in the cloud", source)
    res = np.abs(fit.residual_m[fit.keep])
    record("surface", fit.points, t0, nodes=int(len(fit.nodes)), dropped=int((~fit.keep).sum()),
           median_distance_m=float(np.median(res)), median_sigma_m=float(np.median(fit.sigma_m[fit.keep])))
    return PreprocessResult(stages=stages, points=fit.points, normals=fit.normals, bed_plane=plane,
                            surface_nodes=fit.nodes, surface_residual_m=fit.residual_m[fit.keep])


def _poisson_surface(p, anterior, params, record, source):
    """The paper's surface: screened Poisson, trimmed, the body points projected onto it."""
    import open3d as o3d

    t0 = time.perf_counter()
    body = _pcd(p)
    body.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(params.normal_radius_m, params.normal_max_nn))
    body.orient_normals_to_align_with_direction(anterior)
    depth = params.poisson_depth
    if params.poisson_cell_m:
        extent = float(np.max(p.max(axis=0) - p.min(axis=0))) * params.poisson_scale
        depth = int(np.clip(np.round(np.log2(extent / params.poisson_cell_m)), 4, 8))
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        body, depth=depth, scale=params.poisson_scale,
        samples_per_node=params.poisson_samples_per_node, n_threads=1)
    dens = np.asarray(dens)
    mesh.remove_vertices_by_mask(dens < np.quantile(dens, params.density_quantile))
    far = cKDTree(p).query(np.asarray(mesh.vertices), distance_upper_bound=params.trim_distance_m)[0] > params.trim_distance_m
    mesh.remove_vertices_by_mask(far)
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        raise InputError("surface reconstruction produced no surface: too few body points", source)
    record("poisson", np.asarray(mesh.vertices), t0, triangles=int(len(mesh.triangles)), depth=depth)

    t0 = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    q = scene.compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
    cp = q["points"].numpy().astype(float)
    tri_n = q["primitive_normals"].numpy().astype(float)
    if params.interpolate_normals:
        mesh.compute_vertex_normals()
        vn = np.asarray(mesh.vertex_normals)
        tri = np.asarray(mesh.triangles)[q["primitive_ids"].numpy().astype(np.int64)]
        uv = q["primitive_uvs"].numpy().astype(float)
        w = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        tri_n = np.einsum("nk,nkd->nd", w, vn[tri])
    dist = np.linalg.norm(cp - p, axis=1)
    near = dist <= params.surface_max_distance_m
    out = cp[near] if params.project_to_surface else p[near]
    nrm = tri_n[near]
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    nrm[nrm @ anterior < 0] *= -1
    record("surface", out, t0, median_distance_m=float(np.median(dist)), dropped=int((~near).sum()))
    return out, nrm, mesh
