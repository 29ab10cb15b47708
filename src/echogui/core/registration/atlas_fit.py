"""Fitting one atlas from a start, and fusing the mapped PMIs of the best fits: the pieces
'atlas' (atlas_method.py) and the multi-start (multiatlas.py) share."""

from __future__ import annotations

import numpy as np

from echogui.core.registration import toolbox as tb
from echogui.core.registration.context import ScanContext
from echogui.core.registration.params import RegistrationParams
from echogui.core.registration.template import plausible


def refine_fit(atlas, Tc, ctx: ScanContext, params: RegistrationParams, coarse, footprint, scales, fine,
               iterations=None):
    """From the start fit Tc: the relative `scales` searched by ICP on `coarse` (none: Tc as
    it is), robust ICP on `fine`, then the regularised affine where it lowers the two-sided
    cost (scored with the similarity's footprint). None when no scale gave a plausible fit."""
    fp, ap = params.fit, params.affine
    coarse_pts, fine_pts = np.asarray(coarse.points), np.asarray(fine.points)
    scan_pts, tree = ctx.scan_pts, ctx.tree
    cap = fp.cost_cap_m
    best = None if scales else (None, Tc)
    for rel in scales:
        Tf = tb.scaled_icp(coarse, ctx.scan, Tc, rel, fp.icp_distance_m * 1.5, fp.coarse_iterations,
                           fp.robust_kernel_m)
        if not plausible(Tf, ctx, params):
            continue
        c = tb.truncated_cost(tb.apply(Tf, coarse_pts), tree, cap) + footprint.cost(Tf, scan_pts, cap)
        if best is None or c < best[0]:
            best = (c, Tf)
    if best is None:
        return None
    T_sim = tb.scaled_icp(fine, ctx.scan, best[1], 1.0, fp.icp_distance_m, iterations or fp.coarse_iterations,
                          fp.robust_kernel_m)
    c_fp = footprint.cost(T_sim, scan_pts, cap)
    c_sim = tb.truncated_cost(tb.apply(T_sim, fine_pts), tree, cap) + c_fp
    T_fit, c_fit = T_sim, c_sim
    if ap.enabled:
        T_aff = tb.affine_refine(fine_pts, T_sim, scan_pts, tree, fp.icp_distance_m, ap.iterations, ap.regularisation)
        c_aff = tb.truncated_cost(tb.apply(T_aff, fine_pts), tree, cap) + c_fp
        if c_aff <= c_sim:
            T_fit, c_fit = T_aff, c_aff
    f, rmse = tb.fitness(tb.apply(T_fit, atlas.points), tree, fp.icp_distance_m)
    return dict(T_sim=T_sim, T_fit=T_fit, cost=float(c_fit), fitness=f, rmse=rmse,
                point=tb.apply(T_fit, atlas.p_T[None])[0], scale=tb.similarity_scale(T_sim))


def fuse(fits, atlases, k, weight_sigma_m, fusion, ctx: ScanContext, params: RegistrationParams):
    """The ``k`` best fits by two-sided cost, their mapped PMIs fused (weights
    exp(-(c - c_min)² / 2σ²) on the rms cost; weighted geometric median or mean), and the
    best atlas's cloud as aligned with its fitness.
    Returns (names, rms costs, weights, points, fused point, aligned, fitness, inlier rmse)."""
    names = sorted(fits, key=lambda n: (fits[n]["cost"], n))[:k]
    c = np.sqrt([fits[n]["cost"] for n in names])
    w = np.exp(-((c - c.min()) ** 2) / (2 * weight_sigma_m ** 2))
    P = np.array([fits[n]["point"] for n in names])
    p = weighted_geometric_median(P, w) if fusion == "median" else (w / w.sum()) @ P
    aligned = tb.apply(fits[names[0]]["T_fit"], atlases[names[0]].points)
    f, rmse = tb.fitness(aligned, ctx.tree, params.fit.icp_distance_m)
    return names, c, w, P, p, aligned, f, rmse


def weighted_geometric_median(P, w, iterations=50, eps=1e-7):
    """Weiszfeld's algorithm: robust to one or two atlases that fitted somewhere else."""
    P = np.asarray(P, float)
    w = np.asarray(w, float) / np.sum(w)
    x = w @ P
    for _ in range(iterations):
        d = np.maximum(np.linalg.norm(P - x, axis=1), eps)
        x_new = (w / d) @ P / np.sum(w / d)
        if np.linalg.norm(x_new - x) < 1e-7:
            return x_new
        x = x_new
    return x
