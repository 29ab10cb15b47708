"""'atlas': the template fit first, then every phantom as an atlas started from that fit.

The atlas is put onto the template's chest (crop centroids and extents matched in {P},
which all bodies share) and refined by the same robust scaled ICP, a small scale search and
the regularised affine fit; the mapped PMIs of the ``k`` best (two-sided truncated cost) are
fused by a weighted geometric median. Kept for comparison: one bad template fit misplaces
every atlas, which the multi-start (multiatlas.py) removes."""

from __future__ import annotations

import threading

import numpy as np

from echogui.core.atlas import load_atlases
from echogui.core.registration import toolbox as tb
from echogui.core.registration.atlas_fit import fuse, refine_fit
from echogui.core.registration.context import ScanContext
from echogui.core.registration.params import RegistrationParams
from echogui.core.registration.result import RegistrationResult

_CACHE: dict = {}
_LOCK = threading.Lock()


def _crop_frame(pts):
    """Centre and extent (x, y) of a chest crop: used to put one body's crop onto another's."""
    lo, hi = np.percentile(pts[:, :2], [5, 95], axis=0)
    top = np.percentile(pts[:, 2], 95)
    return np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), top]), hi - lo


def _atlas_init(T_tpl, tpl_pts, atlas_pts):
    """Similarity atlas {P} -> {B}: the atlas crop scaled/shifted onto the template crop
    (both in the shared {P} convention), then the template's own fit."""
    c_t, e_t = _crop_frame(tpl_pts)
    c_a, e_a = _crop_frame(atlas_pts)
    s = float(np.sqrt(np.prod(e_t / e_a)))
    A = np.eye(4)
    A[:3, :3] *= s
    A[:3, 3] = c_t - s * c_a
    return T_tpl @ A


def _prepare(atlas, params: RegistrationParams):
    """Per-atlas clouds for the fit, memoised: normals and the coarse copy do not depend on the scan."""
    fp = params.fit
    key = (id(atlas), fp.voxel_m, fp.coarse_voxel_m, fp.normal_radius_m, fp.footprint_cell_m)
    with _LOCK:
        hit = _CACHE.get(key)
    if hit is None:
        src = tb.with_normals(atlas.points, fp.voxel_m, fp.normal_radius_m, np.array([0.0, 0.0, 1.0]))
        coarse = src.voxel_down_sample(fp.coarse_voxel_m)
        hit = (atlas, src, coarse, tb.Footprint(atlas.points, fp.footprint_cell_m))
        with _LOCK:
            _CACHE[key] = hit  # holds `atlas` so its id() is not reused
    return hit[1:]


def _coarse_fit(atlas, T0, ctx: ScanContext, params: RegistrationParams):
    """Stage 1, every atlas: one coarse robust ICP from the start and its two-sided cost."""
    fp = params.fit
    src, coarse, footprint = _prepare(atlas, params)
    Tc = tb.scaled_icp(coarse, ctx.scan, T0, 1.0, fp.coarse_distance_m, fp.coarse_iterations, fp.robust_kernel_m)
    eh, ea = tb.axis_errors_deg(Tc[:3, :3], ctx.head, ctx.anterior)
    if max(eh, ea) > fp.max_axis_angle_deg:
        return None
    cap = fp.cost_cap_m
    pts = np.asarray(coarse.points)
    c = tb.truncated_cost(tb.apply(Tc, pts), ctx.tree, cap) + footprint.cost(Tc, ctx.scan_pts, cap)
    return float(c), Tc


def register_atlas(base: RegistrationResult, ctx: ScanContext, params: RegistrationParams,
                   templates: dict) -> RegistrationResult:
    """`base` is the 'template' result (its similarity fit starts every atlas)."""
    ap = params.atlas
    atlases = load_atlases(params.excluded(), ap.pitch_m)
    tpl = templates[base.template]
    coarse = {}
    for name, a in atlases.items():
        T0 = _atlas_init(base.T_B_template, np.asarray(tpl.points, float), a.points)
        r = _coarse_fit(a, T0, ctx, params)
        if r is not None:
            coarse[name] = r
    fits = {}
    if ap.scales:  # 'atlas' always searches its scales: none given, nothing fitted
        for name in sorted(coarse, key=lambda n: (coarse[n][0], n))[: max(ap.refine, ap.k)]:
            src, c_cloud, footprint = _prepare(atlases[name], params)
            r = refine_fit(atlases[name], coarse[name][1], ctx, params, c_cloud, footprint, ap.scales, fine=src)
            if r is not None:
                fits[name] = r
    if not fits:
        base.info["atlas"] = {"reason": "no atlas fitted; kept the template's point"}
        return base
    names, c, w, P, p, aligned, f, rmse = fuse(fits, atlases, ap.k, ap.weight_sigma_m, ap.fusion, ctx, params)
    best = fits[names[0]]
    converged = bool(f >= params.fit.fitness_threshold)
    info = dict(base.info)
    info.update(template_point_B=base.template_point_B, atlas_used=names, atlas_weights=w.tolist(),
                atlas_points_B=P, atlas_costs_m={n: float(np.sqrt(fits[n]["cost"])) for n in fits},
                atlas_fitness={n: fits[n]["fitness"] for n in fits}, selection_cost_m=float(c.min()))
    reason = "" if converged else (f"best atlas {names[0]} reached fitness {f:.3f} < {params.fit.fitness_threshold}")
    return RegistrationResult(T_B_template=best["T_sim"], scale=best["scale"], fitness=f, inlier_rmse_m=rmse,
                              converged=converged, reason=reason, attempts=base.attempts, template_point_B=p,
                              aligned_points=aligned, template=base.template, method="atlas", info=info)
