"""Surface accuracy as the paper's mannequin evaluation (Section III-A, Table II, Fig. 7).

The cloud is aligned to the ground truth with FGR (decrease_mu=True, seeded, one thread)
followed by point-to-plane ICP, cloud -> ground truth (so ``f_icp`` is the fraction of cloud
points with a ground-truth point within the ICP distance, as Open3D's fitness of the
source). Then, on nearest-neighbour distances cloud -> ground truth:
``c_l`` = fraction within 8 mm, ``e_rmse_m``, ``e95_m``. The same distances without any
alignment go under ``unaligned`` (what matters for the robot: the cloud is used where it is).

When the ground truth is a mesh (PLY with faces), distances are to the surface; for a point
cloud they are to the nearest ground-truth point (biased up by about half its spacing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

C_L_TOLERANCE_M = 0.008
BINS_M = (0.002, 0.008)  # Fig. 7: blue < 2 mm, green 2-8 mm, red > 8 mm


@dataclass(frozen=True)
class SurfaceMetricParams:
    voxel_m: float = 0.005
    fpfh_radius_m: float = 0.025
    fgr_distance_m: float = 0.0075
    icp_distance_m: float = 0.010
    icp_iterations: int = 60
    seed: int = 0


class _Truth:
    def __init__(self, points, triangles=None):
        import open3d as o3d

        self.points = np.asarray(points, float)
        self.scene = None
        if triangles is not None and len(triangles):
            m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.points),
                                          o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)))
            self.scene = o3d.t.geometry.RaycastingScene()
            self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
            o3d.utility.random.seed(0)  # the sampling is random: same mesh, same samples
            self.sample = np.asarray(m.sample_points_uniformly(max(20000, 4 * len(self.points))).points)
        else:
            self.sample = self.points
        from scipy.spatial import cKDTree

        self.tree = cKDTree(self.sample if self.scene is None else self.points)

    def distances(self, q):
        import open3d as o3d

        if self.scene is not None:
            return self.scene.compute_distance(o3d.core.Tensor(np.asarray(q, np.float32))).numpy().astype(float)
        return self.tree.query(q)[0]


def _pcd(points):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, float)))


def _distance_stats(d):
    return {"c_l": float(np.mean(d <= C_L_TOLERANCE_M)), "e_rmse_m": float(np.sqrt(np.mean(d ** 2))),
            "e95_m": float(np.percentile(d, 95)), "e_mean_m": float(np.mean(d)), "e_max_m": float(np.max(d)),
            "n_points": int(len(d))}


def align_fgr_icp(cloud, gt_points, params: SurfaceMetricParams = SurfaceMetricParams()):
    """FGR + point-to-plane ICP, cloud -> gt. Returns (T (4,4), icp result)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = _pcd(cloud).voxel_down_sample(params.voxel_m)
    tgt = _pcd(gt_points).voxel_down_sample(params.voxel_m)
    kd = o3d.geometry.KDTreeSearchParamHybrid(3 * params.voxel_m, 30)
    for p in (src, tgt):
        p.estimate_normals(kd)
        p.orient_normals_to_align_with_direction(np.array([0.0, 0.0, 1.0]))
    feat = o3d.geometry.KDTreeSearchParamHybrid(params.fpfh_radius_m, 100)
    fs, ft = reg.compute_fpfh_feature(src, feat), reg.compute_fpfh_feature(tgt, feat)
    opt = reg.FastGlobalRegistrationOption(decrease_mu=True, maximum_correspondence_distance=params.fgr_distance_m)
    o3d.utility.set_max_threads(1)
    try:
        o3d.utility.random.seed(params.seed)
        T0 = reg.registration_fgr_based_on_feature_matching(src, tgt, fs, ft, opt).transformation
        # FGR can lose to no motion at all when the cloud is already nearly in place.
        cands = [np.asarray(T0), np.eye(4)]
        best = None
        full = _pcd(cloud)
        # ICP against the full-resolution truth: e_icp is then not inflated by voxel spacing.
        tgt_full = _pcd(gt_points)
        tgt_full.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(2 * params.voxel_m, 30))
        for T in cands:
            icp = reg.registration_icp(full, tgt_full, params.icp_distance_m, T,
                                       reg.TransformationEstimationPointToPlane(),
                                       reg.ICPConvergenceCriteria(max_iteration=params.icp_iterations))
            if best is None or (icp.fitness, -icp.inlier_rmse) > (best.fitness, -best.inlier_rmse):
                best = icp
    finally:
        o3d.utility.set_max_threads(0)
    return np.asarray(best.transformation), best


def surface_metrics(cloud: np.ndarray, gt_points: np.ndarray, gt_triangles: np.ndarray | None = None,
                    params: SurfaceMetricParams = SurfaceMetricParams()) -> dict:
    """METRICS.json of `evaluate-surface`."""
    return surface_metrics_detailed(cloud, gt_points, gt_triangles, params)[0]


def surface_metrics_detailed(cloud: np.ndarray, gt_points: np.ndarray, gt_triangles: np.ndarray | None = None,
                             params: SurfaceMetricParams = SurfaceMetricParams()) -> tuple[dict, dict]:
    """(METRICS dict, {'aligned', 'd_aligned', 'd_unaligned'} per-point arrays for figures)."""
    cloud = np.asarray(cloud, float)
    truth = _Truth(gt_points, gt_triangles)
    T, icp = align_fgr_icp(cloud, truth.sample, params)
    aligned = cloud @ T[:3, :3].T + T[:3, 3]
    d_al = truth.distances(aligned)
    d_un = truth.distances(cloud)
    out = {"f_icp": float(icp.fitness), "e_icp_m": float(icp.inlier_rmse), **_distance_stats(d_al),
           "T_gt_cloud": T, "icp_distance_m": params.icp_distance_m, "c_l_tolerance_m": C_L_TOLERANCE_M,
           "ground_truth": "mesh" if truth.scene is not None else "points",
           "unaligned": _distance_stats(d_un)}
    return out, {"aligned": aligned, "d_aligned": d_al, "d_unaligned": d_un}


# ---------------------------------------------------------------------------------------
# the chest region, unaligned: what the robot uses (issue 11)

COVERAGE_TOLERANCE_M = 0.005


def chest_region_P(landmarks: dict) -> tuple[float, float, float]:
    """The anterior chest wall of a phantom in its own frame {P} (+x left, +y head, +z
    anterior): (half width, y_low, y_high). From the jugular notch down to 6 cm below the
    xiphisternal junction (the PMI's level and the ribs under it), between the shoulder
    joints less 3 cm (the flanks and armpits, which the sweeps see obliquely, are out)."""
    y_hi = float(landmarks["jugular_notch"][1])
    y_lo = float(landmarks["xiphisternal_junction"][1]) - 0.06
    half = float(abs(landmarks["shoulder_joint_left"][0])) - 0.03
    return half, y_lo, y_hi


def in_region_P(points_B: np.ndarray, T_B_P: np.ndarray, region) -> np.ndarray:
    """Points (in {B}) whose projection onto the {P} x-y plane lies in `region`."""
    half, y_lo, y_hi = region
    q = (np.asarray(points_B, float) - T_B_P[:3, 3]) @ T_B_P[:3, :3]
    return (np.abs(q[:, 0]) <= half) & (q[:, 1] >= y_lo) & (q[:, 1] <= y_hi)


def visible_surface_samples(vertices_B: np.ndarray, triangles: np.ndarray, T_B_P: np.ndarray, region,
                            spacing_m: float = 0.002, min_cos: float = 0.5, seed: int = 0) -> np.ndarray:
    """The true surface a scan of the region can see: first hits of rays along -anterior
    ({P}'s -z) on a jittered grid over `region`, where the surface faces up (cos of its
    normal to anterior >= `min_cos`). The reference for coverage: what is under the sweeps,
    not the undersides and flanks no sweep sees."""
    import open3d as o3d

    half, y_lo, y_hi = region
    rng = np.random.default_rng([seed, 11])
    X, Y = np.meshgrid(np.arange(-half, half, spacing_m), np.arange(y_lo, y_hi, spacing_m))
    g = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 1.5)], axis=1)
    g[:, :2] += rng.uniform(-0.5, 0.5, (len(g), 2)) * spacing_m
    o = g @ T_B_P[:3, :3].T + T_B_P[:3, 3]
    d = np.broadcast_to(-T_B_P[:3, 2], o.shape)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices_B, np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    ans = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], axis=1).astype(np.float32)))
    t = ans["t_hit"].numpy().astype(float)
    n = ans["primitive_normals"].numpy().astype(float)
    ok = np.isfinite(t) & (np.abs(n @ T_B_P[:3, 2]) >= min_cos)
    return o[ok] + d[ok] * t[ok, None]


def region_surface_metrics(cloud: np.ndarray, in_region: np.ndarray, vertices: np.ndarray,
                           triangles: np.ndarray, coverage_points: np.ndarray,
                           coverage_tol_m: float = COVERAGE_TOLERANCE_M) -> dict:
    """Unaligned surface metrics of a cloud over a region: distances of its points in the
    region (`in_region` mask) to the true surface mesh (point-to-triangle, so not biased by a
    reference point set's spacing), and the share of the true visible surface
    (`coverage_points`) that has a cloud point within `coverage_tol_m`."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    cloud = np.asarray(cloud, float)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    d = (scene.compute_distance(o3d.core.Tensor(cloud[in_region].astype(np.float32))).numpy().astype(float)
         if np.any(in_region) else np.full(1, np.nan))
    near = cKDTree(cloud).query(coverage_points, distance_upper_bound=coverage_tol_m)[0] if len(cloud) else np.inf
    return {"e_rmse_m": float(np.sqrt(np.mean(d ** 2))), "e95_m": float(np.percentile(d, 95)),
            "e_median_m": float(np.median(d)), "n_points": int(np.count_nonzero(in_region)),
            "coverage": float(np.mean(np.isfinite(near))), "coverage_tol_m": coverage_tol_m}


def error_figure(path, points, distances, gt_points=None, title=""):
    """Fig. 7 style: cloud coloured by distance to ground truth (blue < 2, green 2–8, red > 8 mm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = np.where(distances < BINS_M[0], 0, np.where(distances <= BINS_M[1], 1, 2))
    palette = np.array([[0.12, 0.35, 0.9], [0.1, 0.7, 0.2], [0.9, 0.1, 0.1]])
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(111, projection="3d")
    if gt_points is not None and len(gt_points):
        g = gt_points[:: max(1, len(gt_points) // 6000)]
        ax.scatter(g[:, 0], g[:, 1], g[:, 2], s=0.3, c=[[0.95, 0.85, 0.2]], alpha=0.25)
    p = points[:: max(1, len(points) // 15000)]
    c = colours[:: max(1, len(points) // 15000)]
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=1.0, c=palette[c])
    for k, lab in enumerate(["< 2 mm", "2–8 mm", "> 8 mm"]):
        ax.scatter([], [], [], c=[palette[k]], label=f"{lab} ({np.mean(colours == k) * 100:.1f} %)")
    ax.legend(loc="upper left")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_box_aspect(np.ptp(p, axis=0) + 1e-6)
    ax.view_init(elev=60, azim=-60)
    ax.set_title(title or "distance to ground truth")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
