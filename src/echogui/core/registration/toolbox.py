"""The shared pieces every registration method is built from: Open3D clouds, features and
ICP, similarity transforms, fit scores, the patient-frame placement and the regularised
affine refinement. Public so that the methods (and core/atlas.py's store) share one
implementation; each is a small function of arrays and explicit settings."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

# ---------------------------------------------------------------------------------------
# Open3D clouds, features, global and local registration


def pcd(points, normals=None):
    import open3d as o3d

    p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=float)))
    if normals is not None:
        p.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=float))
    return p


def with_normals(points, voxel_m, normal_radius_m, toward):
    """Voxel copy of `points` with normals turned toward `toward`."""
    import open3d as o3d

    p = pcd(points).voxel_down_sample(voxel_m)
    p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(normal_radius_m, 30))
    p.orient_normals_to_align_with_direction(np.asarray(toward, float))
    return p


def fpfh(cloud, radius_m):
    import open3d as o3d

    return o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius_m, 100))


def fgr(src, tgt, fs, ft, distance_m, iterations, seed):
    """Fast global registration (decrease_mu as pitfalls.md says), seeded before the call."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    opt = reg.FastGlobalRegistrationOption(decrease_mu=True, maximum_correspondence_distance=distance_m,
                                           iteration_number=iterations)
    o3d.utility.random.seed(seed)  # FGR has no seed of its own (pitfalls.md)
    return reg.registration_fgr_based_on_feature_matching(src, tgt, fs, ft, opt).transformation


def icp(src, tgt, init, dist, iterations, scaling=False, robust_m=0.0):
    """Open3D ICP: point-to-point with scale, or point-to-plane (Tukey-robust when robust_m > 0)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    if scaling:
        est = reg.TransformationEstimationPointToPoint(with_scaling=True)
    elif robust_m > 0:
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=robust_m))
    else:
        est = reg.TransformationEstimationPointToPlane()
    crit = reg.ICPConvergenceCriteria(max_iteration=iterations)
    return reg.registration_icp(src, tgt, dist, init, est, crit)


def scaled_icp(src, tgt, T, rel_scale, dist, iterations, robust_m):
    """Rigid robust point-to-plane ICP of `src` scaled by `rel_scale` (about its centroid, on
    top of T's own scale); returns the resulting similarity src -> target frame. The start
    is exactly T for rel_scale 1 (tests/core/test_atlas.py)."""
    import open3d as o3d

    pts = np.asarray(src.points)
    c = pts.mean(axis=0)
    s0 = similarity_scale(T)
    S = scale_about(c, s0 * rel_scale)
    R0 = np.eye(4)
    R0[:3, :3] = T[:3, :3] / s0
    # S fixes c, so R0 @ S maps c to R0 c; put that where T maps c (T c = A c + t).
    R0[:3, 3] = T[:3, 3] + T[:3, :3] @ c - R0[:3, :3] @ c
    sp = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(apply(S, pts)))
    res = icp(sp, tgt, R0, dist, iterations, robust_m=robust_m)
    return np.asarray(res.transformation) @ S


# ---------------------------------------------------------------------------------------
# transforms and scores


def apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


def scale_about(c, s):
    S = np.eye(4)
    S[:3, :3] *= s
    S[:3, 3] = c - s * c
    return S


def similarity_scale(T):
    return float(np.cbrt(np.linalg.det(T[:3, :3])))


def fitness(points_B, tree: cKDTree, dist):
    """(fraction of points with a tree point within `dist`, rms of those distances)."""
    d = tree.query(points_B, distance_upper_bound=dist)[0]
    ok = np.isfinite(d)
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("inf")
    return float(ok.mean()), rmse


def truncated_cost(points_B, tree: cKDTree, cap):
    """Mean of min(d, cap)² over the points: a smooth, outlier-proof fit score."""
    d = tree.query(points_B, distance_upper_bound=cap)[0]
    return float(np.mean(np.minimum(d, cap) ** 2))


class OutlineGrid:
    """Where points lie, seen from above: the 2D cells of `cell` m that hold a point of `xy`,
    eroded by one cell (the outline's interior, no ragged rim), with `margin` empty cells
    around; `inside(xy)` asks it of other points."""

    def __init__(self, xy, cell, margin: int = 0):
        self.cell = cell
        self.lo = xy.min(axis=0) - margin * cell
        ij = np.floor((xy - self.lo) / cell).astype(int)
        occ = np.zeros(tuple(ij.max(axis=0) + 1 + margin), bool)
        occ[ij[:, 0], ij[:, 1]] = True
        er = occ.copy()
        er[1:, :] &= occ[:-1, :]
        er[:-1, :] &= occ[1:, :]
        er[:, 1:] &= occ[:, :-1]
        er[:, :-1] &= occ[:, 1:]
        self.occ = er

    def inside(self, xy) -> np.ndarray:
        ij = np.floor((xy - self.lo) / self.cell).astype(int)
        ok = np.all((ij >= 0) & (ij < np.array(self.occ.shape)), axis=1)
        ok[ok] = self.occ[ij[ok, 0], ij[ok, 1]]
        return ok


class Footprint:
    """A crop's outline seen along its anterior axis (an `OutlineGrid`), used to make the fit
    score two-sided: scan points that fall inside the outline must lie on the crop too.
    Crop -> scan alone lets a chest template slide onto the abdomen or a smaller breast sit
    under a larger one at no cost."""

    def __init__(self, t_pts, cell):
        self.grid = OutlineGrid(t_pts[:, :2], cell)
        self.tree = cKDTree(t_pts)

    def cost(self, T, scan_pts, cap):
        """Mean min(d, cap)² of the scan points inside the outline, in the crop's frame."""
        s = similarity_scale(T)
        R = T[:3, :3] / s
        q = (scan_pts - T[:3, 3]) @ R / s  # into the crop frame (unscaled)
        ok = self.grid.inside(q[:, :2])
        if ok.sum() < 10:
            return cap ** 2
        d = self.tree.query(q[ok], distance_upper_bound=cap / s)[0] * s
        return float(np.mean(np.minimum(d, cap) ** 2))


# ---------------------------------------------------------------------------------------
# the patient frame


def patient_rotation(head, anterior):
    """Rotation taking the template frame (left +x, head +y, anterior +z) onto {B}'s axes."""
    left = np.cross(head, anterior)
    return np.stack([left, head, anterior], axis=1)


def axis_errors_deg(R, head, anterior):
    """Angles (deg) between a fit's head / anterior axes and the patient's."""
    Rn = R / np.cbrt(np.linalg.det(R))
    h = np.degrees(np.arccos(np.clip(Rn[:, 1] @ head, -1, 1)))
    a = np.degrees(np.arccos(np.clip(Rn[:, 2] @ anterior, -1, 1)))
    return h, a


def patient_frame_starts(pts, scan_pts, head, anterior, offsets, label=""):
    """Placements of a crop `pts` (template or atlas, in the template frame) on the scan in
    the patient frame: axes along head / anterior, centred across the body and along the
    head axis, its top level with the scan's (98th percentiles: robust to stray points),
    then shifted by each head-axis offset. Returns [(label + offset, T)]."""
    R0 = patient_rotation(head, anterior)
    left = np.cross(head, anterior)
    tr = pts @ R0.T
    mid_lat = 0.5 * sum(np.percentile(scan_pts @ left, [2, 98]))
    top_scan = np.percentile(scan_pts @ anterior, 98)
    top_tpl = np.percentile(tr @ anterior, 98)
    head_c = 0.5 * sum(np.percentile(scan_pts @ head, [5, 95]))
    base = (left * (mid_lat - (tr @ left).mean()) + anterior * (top_scan - top_tpl)
            + head * (head_c - (tr @ head).mean()))
    out = []
    for off in offsets:
        T = np.eye(4)
        T[:3, :3] = R0
        T[:3, 3] = base + head * off
        out.append((f"{label}{off * 100:+.0f}cm", T))
    return out


# ---------------------------------------------------------------------------------------
# anisotropic refinement


def affine_refine(X, T_sim, scan_pts, tree, distance_m, iterations, regularisation):
    """Closest-point affine fit: min Σ‖A x + b − z‖² + λ‖A − A_sim‖²_F, λ scaled by the spread."""
    A = T_sim[:3, :3].copy()
    b = T_sim[:3, 3].copy()
    Xc = X - X.mean(axis=0)
    lam = regularisation * float(np.sum(Xc ** 2)) / 3.0
    prev = None
    for _ in range(iterations):
        d, j = tree.query(X @ A.T + b, distance_upper_bound=distance_m)
        ok = np.isfinite(d)
        if ok.sum() < 12:
            break
        if prev is not None and np.array_equal(prev, np.where(ok, j, -1)):
            break  # same correspondences: the next solve would give the same A, b
        prev = np.where(ok, j, -1)
        H = np.hstack([X[ok], np.ones((ok.sum(), 1))])
        Reg = np.zeros((4, 4))
        Reg[:3, :3] = lam * np.eye(3)
        rhs = H.T @ scan_pts[j[ok]]
        rhs[:3] += lam * T_sim[:3, :3].T
        M = np.linalg.solve(H.T @ H + Reg, rhs)
        A, b = M[:3].T, M[3]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = A, b
    return T
