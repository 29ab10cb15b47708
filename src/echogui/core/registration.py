"""Template registration: where does the template's probe point p_T land on this body?

Five methods, chosen by ``RegistrationParams.method``:

``'paper'`` — II-C exactly. For each template (male, female, or both for ``auto``) and each
scale variant 1.0, 1.1, 0.9 about the template centroid: normals + FPFH, FGR
(``decrease_mu=True``, seeded before every call), then point-to-plane ICP. A variant with
fitness >= 0.9 is accepted (the best one if several); otherwise the best variant's side
(larger or smaller than 1) sets the direction and the scale keeps growing or shrinking in
10 % steps until the fitness reaches 0.9, a scale bound is hit or the step budget runs out,
in which case the best attempt is returned with ``converged=False`` and the reason.

**Fitness direction (fixed for every method): template -> scan**, i.e. the fraction of
template (or atlas) points that have a scan point within ``icp_distance_m``. The template is
a chest crop and the scan covers the whole front of the trunk, so this is the direction in
which "≥ 0.9" means "the template lies on this body"; scan -> template would be capped by
the scan's extra coverage (abdomen, sides, arms' remnants) and never reach 0.9.

``'ours'`` (the default) — ``'multiatlas'`` below, then the statistical shape model
(``core/shape_model.py``): a principal-component model of the phantoms' chest vertices and
PMIs (every phantom is the same hm08 mesh) fitted to the scan from the best atlas's pose and
shape; its PMI replaces the fused atlas point (a failed fit, or one more than
``max_shift_m`` from the atlas point, leaves that point; ``info['shape_model']`` says which
and why). It reaches bodies no single atlas resembles (a muscular male: 12 mm instead of
18-21 mm) and halves the mean error (benchmarks/accuracy.py).

``'multiatlas'`` — multi-start multi-atlas, ``core/atlas.py register_multistart``:
every shipped phantom and both templates are annotated chest atlases; each is placed on the
scan in the patient frame at 3 offsets along the head axis, each start refined by a coarse
robust ICP and ranked by a two-sided truncated cost (flipped/mirrored or implausibly scaled
results rejected); the best atlases get a fine robust ICP and a regularised affine fit, and
their mapped PMIs are fused by a weighted geometric median. Per-atlas jobs run on
``ms_threads`` threads (each Open3D call single-threaded, results combined in a fixed
order, so the pose does not depend on the thread count). ``template`` 'male'/'female'
keeps the atlas members of that sex (intermediate bodies belong to both). Without a
phantom set it falls back to ``'template'`` (recorded in ``info['fallback']``).

``'template'`` — the patient-frame template fit (what 'ours' was before the atlas):
1. Patient-frame initialisation: the template's axes (head +y, anterior +z, left +x, the
   contract's frame) are turned onto the given head/anterior axes, and a set of offsets
   along the head axis is tried, so no global feature matching is needed; an FGR result is
   added as one more hypothesis only if it passes the same patient-frame test.
2. Every hypothesis whose head or anterior axis ends more than ``max_axis_angle_deg`` from
   the patient's is rejected: this is what removes mirrored / head-to-foot flipped fits that
   put the target on the patient's right.
3. Similarity ICP (scale searched), then a regularised affine fit (anisotropic
   width/length/depth), then optionally a coherent point drift (CPD, Myronenko & Song 2010)
   non-rigid fit, written here in numpy, whose displacement field carries p_T.
4. ``template='auto'``: both templates run; the lower two-sided cost wins.

``'atlas'`` — 'template' first, then every phantom as an atlas started from that one fit
(``core/atlas.py register_atlas``); kept for comparison: one bad template fit misplaces
every atlas, which is what the multi-start of 'ours' removes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from echogui.core.geometry import parse_axis
from echogui.core.shape_model import ShapeModelParams


@dataclass(frozen=True)
class RegistrationParams:
    method: str = "ours"                 # 'paper' | 'ours' | 'multiatlas' | 'template' | 'atlas'
    voxel_m: float = 0.005               # template and scan downsampling for features / ICP
    fpfh_radius_m: float = 0.025
    normal_radius_m: float = 0.015
    fgr_distance_m: float = 0.0075
    fgr_iterations: int = 64
    icp_distance_m: float = 0.010        # also the fitness inlier distance
    icp_iterations: int = 50
    fitness_threshold: float = 0.90
    scales: tuple = (1.0, 1.1, 0.9)
    scale_step: float = 0.10
    scale_min: float = 0.5
    scale_max: float = 1.6
    max_scale_steps: int = 5
    seed: int = 0
    # ours
    max_axis_angle_deg: float = 30.0
    head_offsets_m: tuple = (-0.10, -0.05, 0.0, 0.05, 0.10)
    use_fgr_hypotheses: bool = False     # FGR guesses: same results on the phantoms, 2-3x slower
    coarse_voxel_m: float = 0.010
    coarse_distance_m: float = 0.03
    coarse_iterations: int = 30
    cost_cap_m: float = 0.015
    footprint_cell_m: float = 0.01
    refine_top: int = 2
    robust_kernel_m: float = 0.005     # Tukey: breasts that differ from the template's do not drag the fit
    project_along_anterior: bool = False  # p_T onto the skin along -anterior (PMI rule); measured: no gain
    projection_radius_m: float = 0.006
    ours_scales: tuple = (0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15)
    affine: bool = True
    affine_iterations: int = 15
    affine_regularisation: float = 0.2   # weight pulling the affine fit toward the similarity
    nonrigid: bool = False              # CPD; measured not to help on the phantoms (see report)
    cpd_beta_m: float = 0.06             # smoothness length of the displacement field
    cpd_lambda: float = 3.0
    cpd_w: float = 0.2                   # outlier / missing-data weight
    cpd_iterations: int = 30
    cpd_template_points: int = 400
    cpd_scan_points: int = 1200
    cpd_centres: int = 80
    cpd_margin_m: float = 0.012
    # atlas (core/atlas.py): 'ours' first, then every phantom as an atlas from its fit
    atlas_k: int = 5
    atlas_fusion: str = "median"
    atlas_exclude: tuple = ()            # leave-one-out in benchmarks; empty in real use
    atlas_scales: tuple = (1.0,)
    # ours = multi-start multi-atlas (core/atlas.py register_multistart); atlas_k / atlas_exclude shared
    ms_refine: int = 5
    ms_head_offsets_m: tuple = (-0.08, 0.0, 0.08)
    ms_start_voxel_m: float = 0.020
    ms_start_distance_m: float = 0.04
    ms_start_iterations: int = 25
    ms_scales: tuple = ()
    ms_threads: int = 2
    ms_templates_as_atlases: bool = True  # the male/female templates join the phantoms as members
    ms_refine_coarse: bool = True         # fine ICP + affine on the 1 cm copy: same accuracy, 3x less time
    ms_fine_iterations: int = 30
    # 'ours' ends with the statistical shape model (core/shape_model.py) fitted from the
    # multi-atlas result; 'multiatlas' is 'ours' without it
    shape_model_params: ShapeModelParams = field(default_factory=ShapeModelParams)


@dataclass
class Attempt:
    template: str
    stage: str
    scale: float
    fitness: float
    inlier_rmse_m: float
    note: str = ""


@dataclass
class RegistrationResult:
    T_B_template: np.ndarray          # similarity (rotation x scale, translation) template -> {B}
    scale: float
    fitness: float
    inlier_rmse_m: float
    converged: bool
    reason: str
    attempts: list[Attempt]
    template_point_B: np.ndarray
    aligned_points: np.ndarray        # template points mapped into {B} (non-rigid for 'ours')
    template: str = ""
    method: str = ""
    fitness_direction: str = "template->scan"
    info: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------
# Open3D helpers


def _pcd(points, normals=None):
    import open3d as o3d

    p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=float)))
    if normals is not None:
        p.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=float))
    return p


def _with_normals(points, params, toward):
    import open3d as o3d

    p = _pcd(points).voxel_down_sample(params.voxel_m)
    p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(params.normal_radius_m, 30))
    p.orient_normals_to_align_with_direction(np.asarray(toward, float))
    return p


def _fpfh(pcd, params):
    import open3d as o3d

    return o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(params.fpfh_radius_m, 100))


def _fgr(src, tgt, fs, ft, params):
    import open3d as o3d

    reg = o3d.pipelines.registration
    opt = reg.FastGlobalRegistrationOption(decrease_mu=True,
                                           maximum_correspondence_distance=params.fgr_distance_m,
                                           iteration_number=params.fgr_iterations)
    o3d.utility.random.seed(params.seed)  # FGR has no seed of its own (pitfalls.md)
    return reg.registration_fgr_based_on_feature_matching(src, tgt, fs, ft, opt).transformation


def _icp(src, tgt, init, dist, params, scaling=False, iterations=None, robust_m=0.0):
    import open3d as o3d

    reg = o3d.pipelines.registration
    if scaling:
        est = reg.TransformationEstimationPointToPoint(with_scaling=True)
    elif robust_m > 0:
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=robust_m))
    else:
        est = reg.TransformationEstimationPointToPlane()
    crit = reg.ICPConvergenceCriteria(max_iteration=iterations or params.icp_iterations)
    return reg.registration_icp(src, tgt, dist, init, est, crit)


def _fitness(points_B, tree: cKDTree, dist):
    d = tree.query(points_B, distance_upper_bound=dist)[0]
    ok = np.isfinite(d)
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("inf")
    return float(ok.mean()), rmse


def _apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


def _scale_about(c, s):
    S = np.eye(4)
    S[:3, :3] *= s
    S[:3, 3] = c - s * c
    return S


def _similarity_scale(T):
    return float(np.cbrt(np.linalg.det(T[:3, :3])))


# ---------------------------------------------------------------------------------------
# entry point


def register(points, normals, template, params: RegistrationParams = RegistrationParams(), head_axis="+y",
             anterior_axis="+z", templates: dict | None = None) -> RegistrationResult:
    """Register a template (or the better of several) to the preprocessed cloud.

    ``template`` is a Template-like object (``points``, ``p_T``, ``n_T``) or, with
    ``templates={'male': T1, 'female': T2}``, the name 'male' / 'female' / 'auto'."""
    if templates is not None:
        names = ["male", "female"] if template == "auto" else [template]
        cands = {n: templates[n] for n in names}
    else:
        cands = {getattr(template, "name", "template"): template}
    head = parse_axis(head_axis)
    anterior = parse_axis(anterior_axis)
    if abs(head @ anterior) > 1e-9:
        raise ValueError("head and anterior axes must be perpendicular")
    scan = _with_normals(points, params, anterior)
    scan_pts = np.asarray(scan.points)
    tree = cKDTree(scan_pts)
    ctx = dict(scan=scan, scan_pts=scan_pts, tree=tree, head=head, anterior=anterior, fpfh=None,
               points=points, normals=normals)
    import open3d as o3d

    results = []
    fallback = ""
    # One thread: Open3D's parallel reductions (FGR, ICP, FPFH) otherwise differ in the last
    # bits from run to run, and the scale loop can then branch differently.
    o3d.utility.set_max_threads(1)
    try:
        if params.method in ("ours", "multiatlas"):
            best = _register_multistart(template, cands, ctx, params)
            if best is not None:
                return best
            fallback = "no atlas available: the patient-frame template fit instead"
        for name, tpl in cands.items():
            fn = _register_paper if params.method == "paper" else _register_ours
            r = fn(name, tpl, ctx, params)
            r.template, r.method = name, ("paper" if params.method == "paper" else "template")
            results.append(r)
        best = _pick(results)
        if fallback:
            best.info["fallback"] = fallback
        if params.method == "atlas":
            from echogui.core.atlas import AtlasParams, register_atlas

            ap = AtlasParams(k=params.atlas_k, fusion=params.atlas_fusion, exclude=tuple(params.atlas_exclude),
                             scales=tuple(params.atlas_scales))
            best = register_atlas(points, normals, best, params, head_axis, anterior_axis, cands, ap, ctx)
    finally:
        o3d.utility.set_max_threads(0)
    return best


def multistart_params(params, template="auto"):
    """core.atlas.MultiStartParams from the flat RegistrationParams. `template`
    'male'/'female' keeps the atlas members of that sex (intermediate bodies belong to both);
    'auto' (or a Template object) keeps all."""
    from echogui.core.atlas import MultiStartParams

    sexes = () if template == "auto" or not isinstance(template, str) else (template, "intermediate")
    exclude = (params.atlas_exclude,) if isinstance(params.atlas_exclude, str) else tuple(params.atlas_exclude)
    return MultiStartParams(k=params.atlas_k, refine=params.ms_refine, head_offsets_m=tuple(params.ms_head_offsets_m),
                            start_voxel_m=params.ms_start_voxel_m, start_distance_m=params.ms_start_distance_m,
                            start_iterations=params.ms_start_iterations, scales=tuple(params.ms_scales),
                            fusion=params.atlas_fusion, exclude=exclude, sexes=sexes,
                            threads=params.ms_threads, refine_coarse=params.ms_refine_coarse,
                            fine_iterations=params.ms_fine_iterations)


def _register_multistart(template, cands, ctx, params):
    """'ours': core/atlas.py's multi-start multi-atlas fit (None: no atlas available, so the
    patient-frame template fit is used instead). `template` 'male'/'female' keeps the atlas
    members of that sex (intermediate bodies belong to both); 'auto' keeps all."""
    from echogui.core.atlas import prepare, register_multistart, template_atlas
    from echogui.core.errors import InputError

    mp = multistart_params(params, template)
    try:
        atlases = prepare(params, mp)
    except (OSError, InputError):  # no (readable) phantom set: the template fit stands in
        return None
    if params.ms_templates_as_atlases:  # the templates are annotated bodies too
        atlases = {**atlases, **{f"template:{n}": template_atlas(n, t) for n, t in cands.items()}}
    r = register_multistart(ctx, params, mp, atlases)
    if r is not None:
        if params.method == "multiatlas":
            r.method = "multiatlas"
        else:
            _shape_model_point(r, atlases, mp, ctx, params)
    return r


def _shape_model_point(r, atlases, mp, ctx, params):
    """'ours' last step: the shape model over the same members (leave-one-out and sex as the
    atlases), fitted from the best atlas's pose and its own coefficients, replaces the fused
    atlas point. Any failure, or a point implausibly far from the atlases' (``max_shift_m``),
    leaves the multi-atlas point in place with the reason in ``info['shape_model']``."""
    import time

    from echogui.core import shape_model as sm
    from echogui.core.atlas import members

    t0 = time.perf_counter()
    sp = params.shape_model_params
    info = {"used": False, "multiatlas_point_B": r.template_point_B}
    model = sm.build(members(atlases, mp), sp)
    if model is None:
        info["reason"] = f"fewer than {sp.min_members} bodies with a mesh"
    elif "best_atlas" not in r.info:
        info["reason"] = "no atlas fit to start from"
    else:
        info["members"] = list(model.members)
        best = atlases[r.info["best_atlas"]]
        # a template starts from the shape of the body it was cut from (its source phantom)
        body = (best.meta.get("source_phantoms") or [best.name])[0] if best.meta.get("template") else best.name
        b0 = model.coefficients.get(body)  # None (the mean body) for a body outside the model
        pts, nrm = ctx["points"], ctx["normals"]
        tree = None
        if nrm is None or len(nrm) != len(pts):
            pts, nrm, tree = ctx["scan_pts"], np.asarray(ctx["scan"].normals), ctx["tree"]
        try:
            f = sm.fit(model, pts, nrm, r.T_B_template, b0, sp, tree=tree)
        except sm.FitError as exc:
            info["reason"] = str(exc)
        else:
            shift = float(np.linalg.norm(f.point_B - r.template_point_B))
            info.update(start=body, coefficients=f.coefficients, n_pairs=f.n_pairs, rms_m=f.rms_m,
                        shift_m=shift, T_B_P=f.T_B_P, vertices_B=f.vertices_B)
            if shift > sp.max_shift_m:
                info["reason"] = (f"the model's point is {shift * 1000:.0f} mm from the atlases' "
                                  f"(> {sp.max_shift_m * 1000:.0f}): kept the atlases'")
            else:
                info["used"] = True
                r.template_point_B = f.point_B
    info["elapsed_s"] = time.perf_counter() - t0
    r.info["shape_model"] = info
    r.info.setdefault("timings_s", {})["shape_model_s"] = info["elapsed_s"]


def _pick(results):
    def key(r):
        if "selection_cost_m" in r.info:  # ours: the lower truncated cost wins
            return (r.converged, -r.info["selection_cost_m"])
        return (r.converged, r.fitness, -r.inlier_rmse_m)
    best = max(results, key=key)
    if len(results) > 1:
        best.attempts = [a for r in results for a in r.attempts]
        best.info["candidates"] = {r.template: {"fitness": r.fitness, "inlier_rmse_m": r.inlier_rmse_m,
                                                "converged": r.converged,
                                                "selection_cost_m": r.info.get("selection_cost_m")}
                                   for r in results}
    return best


def _scan_fpfh(ctx, params):
    if ctx["fpfh"] is None:
        ctx["fpfh"] = _fpfh(ctx["scan"], params)
    return ctx["fpfh"]


# ---------------------------------------------------------------------------------------
# the paper's method


def _register_paper(name, tpl, ctx, params) -> RegistrationResult:
    t_pts = np.asarray(tpl.points, float)
    c = t_pts.mean(axis=0)
    fs_scan = _scan_fpfh(ctx, params)
    attempts: list[Attempt] = []
    fits: dict[float, tuple] = {}

    def fit(s):
        s = round(float(s), 4)
        if s in fits:
            return fits[s]
        S = _scale_about(c, s)
        src = _with_normals(_apply(S, t_pts), params, np.array([0.0, 0.0, 1.0]))
        T0 = _fgr(src, ctx["scan"], _fpfh(src, params), fs_scan, params)
        icp = _icp(src, ctx["scan"], T0, params.icp_distance_m, params)
        T = np.asarray(icp.transformation) @ S
        f, rmse = _fitness(_apply(T, t_pts), ctx["tree"], params.icp_distance_m)
        attempts.append(Attempt(name, "fgr+icp", s, f, rmse))
        fits[s] = (T, f, rmse, s)
        return fits[s]

    for s in params.scales:
        fit(s)
    ok = [v for v in fits.values() if v[1] >= params.fitness_threshold]
    reason = ""
    if not ok:
        best = max(fits.values(), key=lambda v: v[1])
        if best[3] > 1.0:
            direction = 1.0
        elif best[3] < 1.0:
            direction = -1.0
        else:  # the unscaled variant won: go toward the better of its neighbours
            up = fits.get(round(1.0 + params.scale_step, 4), (None, -1))[1]
            down = fits.get(round(1.0 - params.scale_step, 4), (None, -1))[1]
            direction = 1.0 if up >= down else -1.0
        s = max(v[3] for v in fits.values()) if direction > 0 else min(v[3] for v in fits.values())
        for _ in range(params.max_scale_steps):
            s = s + direction * params.scale_step
            if not (params.scale_min - 1e-9 <= s <= params.scale_max + 1e-9):
                reason = f"scale bound {params.scale_min}–{params.scale_max} reached without fitness ≥ {params.fitness_threshold}"
                break
            v = fit(s)
            if v[1] >= params.fitness_threshold:
                ok = [v]
                break
        else:
            reason = f"{params.max_scale_steps} scale steps without fitness ≥ {params.fitness_threshold}"
    pool = ok or list(fits.values())
    T, f, rmse, s = max(pool, key=lambda v: (v[1], -v[2]))
    aligned = _apply(T, t_pts)
    if not ok:
        reason = reason or "no scale variant reached the fitness threshold"
        reason += f" (best fitness {f:.3f} at scale {s:.2f}, template {name})"
    return RegistrationResult(T_B_template=T, scale=s, fitness=f, inlier_rmse_m=rmse, converged=bool(ok),
                              reason=reason, attempts=attempts,
                              template_point_B=_apply(T, np.asarray(tpl.p_T, float)[None])[0],
                              aligned_points=aligned)


# ---------------------------------------------------------------------------------------
# ours


def _patient_rotation(head, anterior):
    """Rotation taking the template frame (left +x, head +y, anterior +z) onto {B}'s axes."""
    left = np.cross(head, anterior)
    return np.stack([left, head, anterior], axis=1)


def _axis_errors_deg(R, head, anterior):
    Rn = R / np.cbrt(np.linalg.det(R))
    h = np.degrees(np.arccos(np.clip(Rn[:, 1] @ head, -1, 1)))
    a = np.degrees(np.arccos(np.clip(Rn[:, 2] @ anterior, -1, 1)))
    return h, a


def _truncated_cost(points_B, tree: cKDTree, cap):
    """Mean of min(d, cap)² over template points: a smooth, outlier-proof fit score."""
    d = tree.query(points_B, distance_upper_bound=cap)[0]
    return float(np.mean(np.minimum(d, cap) ** 2))


class _Footprint:
    """The template's outline seen along its anterior axis (a 2D occupancy grid, eroded by
    one cell), used to make the fit score two-sided: scan points that fall inside the
    outline must lie on the template too. Template -> scan alone lets a chest template slide
    onto the abdomen or a smaller breast sit under a larger one at no cost."""

    def __init__(self, t_pts, cell):
        self.cell = cell
        self.lo = t_pts[:, :2].min(axis=0)
        ij = np.floor((t_pts[:, :2] - self.lo) / cell).astype(int)
        self.shape = tuple(ij.max(axis=0) + 1)
        occ = np.zeros(self.shape, bool)
        occ[ij[:, 0], ij[:, 1]] = True
        er = occ.copy()
        er[1:, :] &= occ[:-1, :]
        er[:-1, :] &= occ[1:, :]
        er[:, 1:] &= occ[:, :-1]
        er[:, :-1] &= occ[:, 1:]
        self.occ = er
        self.tree = cKDTree(t_pts)

    def cost(self, T, scan_pts, cap):
        """Mean min(d, cap)² of the scan points inside the outline, in the template frame."""
        s = _similarity_scale(T)
        R = T[:3, :3] / s
        q = (scan_pts - T[:3, 3]) @ R / s  # into the template frame (unscaled)
        ij = np.floor((q[:, :2] - self.lo) / self.cell).astype(int)
        ok = np.all((ij >= 0) & (ij < np.array(self.shape)), axis=1)
        ok[ok] = self.occ[ij[ok, 0], ij[ok, 1]]
        if ok.sum() < 10:
            return cap ** 2
        d = self.tree.query(q[ok], distance_upper_bound=cap / s)[0] * s
        return float(np.mean(np.minimum(d, cap) ** 2))


def patient_frame_starts(pts, scan_pts, head, anterior, offsets, label=""):
    """Placements of a template (or atlas) crop `pts` on the scan in the patient frame: axes
    along head / anterior, centred across the body and along the head axis, its top level
    with the scan's (98th percentiles: robust to stray points), then shifted by each head-axis
    offset. Returns [(label + offset, T)]; shared by 'template' and the multi-start atlas."""
    R0 = _patient_rotation(head, anterior)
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


def _register_ours(name, tpl, ctx, params) -> RegistrationResult:
    head, anterior = ctx["head"], ctx["anterior"]
    t_pts = np.asarray(tpl.points, float)
    p_T = np.asarray(tpl.p_T, float)
    src = _with_normals(t_pts, params, np.array([0.0, 0.0, 1.0]))
    coarse_src = src.voxel_down_sample(params.coarse_voxel_m)
    src_pts = np.asarray(src.points)
    coarse_pts = np.asarray(coarse_src.points)
    scan_pts, tree = ctx["scan_pts"], ctx["tree"]
    attempts: list[Attempt] = []

    # 1. hypotheses: the patient frame with offsets along the head axis ...
    hyps = patient_frame_starts(src_pts, scan_pts, head, anterior, params.head_offsets_m, "frame")
    # ... and the paper's global FGR guesses at its three scales, if anatomically plausible.
    if params.use_fgr_hypotheses:
        c = t_pts.mean(axis=0)
        for s in params.scales:
            S = _scale_about(c, s)
            sp = _with_normals(_apply(S, t_pts), params, np.array([0.0, 0.0, 1.0]))
            T0 = np.asarray(_fgr(sp, ctx["scan"], _fpfh(sp, params), _scan_fpfh(ctx, params), params))
            hyps.append((f"fgr{s:.1f}", T0 @ S))

    fp = _Footprint(t_pts, params.footprint_cell_m)

    def score(T, pts):
        return (_truncated_cost(_apply(T, pts), tree, params.cost_cap_m)
                + fp.cost(T, scan_pts, params.cost_cap_m))

    # 2. rigid point-to-plane ICP from each (point-to-point ICP with scaling collapses the
    # scale on a partial overlap), flip/mirror rejection, two-sided truncated-cost ranking.
    scored = []
    rejected = 0
    for kind, T in hyps:
        eh, ea = _axis_errors_deg(T[:3, :3], head, anterior)
        if eh > params.max_axis_angle_deg or ea > params.max_axis_angle_deg:
            rejected += 1
            attempts.append(Attempt(name, "hypothesis", _similarity_scale(T), 0.0, float("nan"),
                                    f"{kind}: head {eh:.0f}°, anterior {ea:.0f}° off; rejected (flipped/mirrored)"))
            continue
        Tc = _scaled_icp(coarse_src, ctx["scan"], T, 1.0, params.coarse_distance_m, params)
        s = _similarity_scale(Tc)
        eh, ea = _axis_errors_deg(Tc[:3, :3], head, anterior)
        cost = score(Tc, coarse_pts)
        ok = eh <= params.max_axis_angle_deg and ea <= params.max_axis_angle_deg and params.scale_min <= s <= params.scale_max
        note = f"{kind}: head {eh:.0f}°, anterior {ea:.0f}° off, cost {np.sqrt(cost) * 1000:.1f} mm"
        if not ok:
            rejected += 1
            note += "; rejected (flipped/mirrored or implausible scale)"
        attempts.append(Attempt(name, "rigid-icp", s, *_fitness(_apply(Tc, coarse_pts), tree,
                                                                params.icp_distance_m), note))
        if ok:
            scored.append((cost, kind, Tc))
    if not scored:
        T = np.eye(4)
        return RegistrationResult(T, 1.0, 0.0, float("inf"), False,
                                  f"every hypothesis ({rejected}) was flipped, mirrored or of implausible scale "
                                  f"(template {name})", attempts, _apply(T, p_T[None])[0], t_pts,
                                  info={"selection_cost_m": float("inf")})
    scored.sort(key=lambda v: v[0])
    # Scale: a bounded search (rigid ICP at each relative scale), scored by the same cost.
    best = None
    # The search runs on the coarse template; the winner is refined once at full resolution.
    for cost, kind, Tc in scored[: params.refine_top]:
        for rel in params.ours_scales:
            Tf = _scaled_icp(coarse_src, ctx["scan"], Tc, rel, params.icp_distance_m * 1.5, params)
            st = _similarity_scale(Tf)
            eh, ea = _axis_errors_deg(Tf[:3, :3], head, anterior)
            if not (params.scale_min <= st <= params.scale_max) or max(eh, ea) > params.max_axis_angle_deg:
                continue
            c2 = score(Tf, coarse_pts)
            f, rmse = _fitness(_apply(Tf, coarse_pts), tree, params.icp_distance_m)
            attempts.append(Attempt(name, "scaled-rigid-icp", st, f, rmse,
                                    f"{kind} x{rel:.2f}: cost {np.sqrt(c2) * 1000:.1f} mm (coarse)"))
            if best is None or c2 < best[0]:
                best = (c2, Tf, f, rmse)
    if best is not None:
        Tf = _scaled_icp(src, ctx["scan"], best[1], 1.0, params.icp_distance_m, params)
        best = (score(Tf, src_pts), Tf, *_fitness(_apply(Tf, t_pts), tree, params.icp_distance_m))
        attempts.append(Attempt(name, "rigid-icp-fine", _similarity_scale(Tf), best[2], best[3],
                                f"cost {np.sqrt(best[0]) * 1000:.1f} mm"))
    if best is None:
        best = (scored[0][0], scored[0][2], *_fitness(_apply(scored[0][2], t_pts), tree, params.icp_distance_m))
    cost_sim, T_sim, f_sim, rmse_sim = best
    s = _similarity_scale(T_sim)
    info = {"similarity_fitness": f_sim, "similarity_rmse_m": rmse_sim, "rejected_hypotheses": rejected,
            "similarity_point_B": _apply(T_sim, p_T[None])[0], "selection_cost_m": float(np.sqrt(cost_sim))}

    # 3. anisotropic (affine) refinement, regularised toward the similarity.
    T_fit = T_sim
    if params.affine:
        T_aff = _affine_refine(src_pts, T_sim, scan_pts, tree, params)
        c_aff = _truncated_cost(_apply(T_aff, src_pts), tree, params.cost_cap_m) + fp.cost(T_sim, scan_pts, params.cost_cap_m)
        f_aff, rmse_aff = _fitness(_apply(T_aff, t_pts), tree, params.icp_distance_m)
        attempts.append(Attempt(name, "affine", _similarity_scale(T_aff), f_aff, rmse_aff,
                                f"cost {np.sqrt(c_aff) * 1000:.1f} mm"))
        info.update(affine_fitness=f_aff, affine_rmse_m=rmse_aff, affine_point_B=_apply(T_aff, p_T[None])[0])
        if c_aff <= cost_sim:  # only if it fits better
            T_fit = T_aff
            info["selection_cost_m"] = float(np.sqrt(c_aff))
    aligned = _apply(T_fit, t_pts)
    p_B = _apply(T_fit, p_T[None])[0]
    f_final, rmse_final = _fitness(aligned, tree, params.icp_distance_m)

    # 4. non-rigid (CPD) on the overlap, the displacement field evaluated at p_T.
    if params.nonrigid:
        Y = _apply(T_fit, src_pts)
        Y = Y[:: max(1, int(np.ceil(len(Y) / params.cpd_template_points)))]
        # Only the scan's overlap with the template: scan points beyond the template's crop
        # would otherwise pull its border outward and slide the whole field (and p_T).
        d_near = cKDTree(Y).query(scan_pts, distance_upper_bound=params.cpd_margin_m)[0]
        X = scan_pts[np.isfinite(d_near)]
        X = X[:: max(1, int(np.ceil(len(X) / params.cpd_scan_points)))]
        C = Y[:: max(1, int(np.ceil(len(Y) / params.cpd_centres)))]
        W, sigma2, C = cpd_nonrigid(X, Y, params.cpd_beta_m, params.cpd_lambda, params.cpd_w,
                                    params.cpd_iterations, centres=C)
        shift = _gauss(p_B[None], C, params.cpd_beta_m) @ W
        aligned = aligned + _gauss(aligned, C, params.cpd_beta_m) @ W
        p_B = p_B + shift[0]
        f_final, rmse_final = _fitness(aligned, tree, params.icp_distance_m)
        attempts.append(Attempt(name, "cpd", s, f_final, rmse_final, f"σ={np.sqrt(sigma2) * 1000:.1f} mm"))
        info.update(nonrigid_shift_m=float(np.linalg.norm(shift)))
    info.update(final_fitness=f_final, final_rmse_m=rmse_final, mapped_point_B=p_B.copy())
    if params.project_along_anterior:
        p_B = _project_along(p_B, anterior, scan_pts, params.projection_radius_m)
    converged = f_final >= params.fitness_threshold
    reason = "" if converged else (f"final fit reached fitness {f_final:.3f} < {params.fitness_threshold} "
                                   f"(template {name}, similarity fitness {f_sim:.3f})")
    return RegistrationResult(T_B_template=T_sim, scale=s, fitness=f_final, inlier_rmse_m=rmse_final,
                              converged=converged, reason=reason, attempts=attempts, template_point_B=p_B,
                              aligned_points=aligned, info=info)


def _project_along(p, axis, pts, radius):
    """First skin hit of the line through p along -axis (the PMI rule's own projection);
    p itself when no scan point lies within `radius` of the line."""
    d = pts - p
    along = d @ axis
    off = np.linalg.norm(d - np.outer(along, axis), axis=1)
    near = off <= radius
    if not near.any():
        return p
    return pts[np.flatnonzero(near)[np.argmax(along[near])]]


def _scaled_icp(src, tgt, T, rel_scale, dist, params, iterations=None):
    """Rigid point-to-plane ICP of the template scaled by `rel_scale` (about its centroid,
    on top of T's own scale); returns the resulting similarity template -> {B}."""
    import open3d as o3d

    pts = np.asarray(src.points)
    c = pts.mean(axis=0)
    s0 = _similarity_scale(T)
    S = _scale_about(c, s0 * rel_scale)
    R0 = np.eye(4)
    R0[:3, :3] = T[:3, :3] / s0
    # S fixes c, so R0 @ S maps c to R0 c; put that where T maps c (T c = A c + t).
    R0[:3, 3] = T[:3, 3] + T[:3, :3] @ c - R0[:3, :3] @ c
    sp = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_apply(S, pts)))
    icp = _icp(sp, tgt, R0, dist, params, iterations=iterations or params.coarse_iterations,
               robust_m=params.robust_kernel_m)
    return np.asarray(icp.transformation) @ S


def _affine_refine(X, T_sim, scan_pts, tree, params):
    """Closest-point affine fit: min Σ‖A x + b − z‖² + λ‖A − A_sim‖²_F, λ scaled by the spread."""
    A = T_sim[:3, :3].copy()
    b = T_sim[:3, 3].copy()
    Xc = X - X.mean(axis=0)
    lam = params.affine_regularisation * float(np.sum(Xc ** 2)) / 3.0
    prev = None
    for _ in range(params.affine_iterations):
        d, j = tree.query(X @ A.T + b, distance_upper_bound=params.icp_distance_m)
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


# ---------------------------------------------------------------------------------------
# coherent point drift (non-rigid), Myronenko & Song, IEEE TPAMI 2010


def _sqdist(A, B):
    return np.maximum((A * A).sum(1)[:, None] + (B * B).sum(1)[None, :] - 2.0 * A @ B.T, 0.0)


def _gauss(A, B, beta):
    return np.exp(-_sqdist(A, B) / (2.0 * beta ** 2))


def cpd_nonrigid(X: np.ndarray, Y: np.ndarray, beta: float, lam: float, w: float = 0.1, iterations: int = 40,
                 centres: np.ndarray | None = None, tol: float = 1e-5):
    """Move the points Y (M,3) onto X (N,3) by T(y) = y + Σ_k g(y, c_k) w_k.

    The displacement is spanned by Gaussians (width ``beta``) at ``centres`` (K,3) — the
    low-rank form of CPD — with CPD's regulariser λ tr(Wᵀ G_KK W); with centres = Y this is
    the original method. Returns (W (K,3), sigma², centres). Deterministic.
    ``w`` absorbs scan points the template does not cover."""
    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    C = Y if centres is None else np.asarray(centres, float)
    N, D = X.shape
    M = len(Y)
    G = _gauss(Y, C, beta)          # (M, K)
    Gkk = _gauss(C, C, beta)        # (K, K)
    W = np.zeros((len(C), D))
    TY = Y.copy()
    sigma2 = float(_sqdist(Y, X).sum() / (D * M * N))
    prev = np.inf
    for _ in range(iterations):
        P = np.exp(-_sqdist(TY, X) / (2 * sigma2))
        c = (2 * np.pi * sigma2) ** (D / 2) * w / (1 - w) * M / N
        P /= P.sum(0, keepdims=True) + c
        Pt1, P1 = P.sum(0), P.sum(1)
        Np = P1.sum()
        PX = P @ X
        A = G.T @ (G * P1[:, None]) + lam * sigma2 * Gkk + 1e-9 * np.eye(len(C))
        W = np.linalg.solve(A, G.T @ (PX - P1[:, None] * Y))
        TY = Y + G @ W
        sigma2 = float((Pt1 @ (X ** 2).sum(1) - 2 * np.sum(PX * TY) + P1 @ (TY ** 2).sum(1)) / (Np * D))
        sigma2 = max(sigma2, 1e-8)
        if abs(prev - sigma2) < tol * sigma2:
            break
        prev = sigma2
    return W, sigma2, C
