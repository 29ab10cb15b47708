"""'template': the patient-frame template fit (the default before the atlases).

1. Patient-frame initialisation: the template's axes (head +y, anterior +z, left +x, the
   contract's frame) are turned onto the given head/anterior axes, and a set of offsets
   along the head axis is tried, so no global feature matching is needed; an FGR result is
   added as one more hypothesis only if it passes the same patient-frame test.
2. Every hypothesis whose head or anterior axis ends more than ``max_axis_angle_deg`` from
   the patient's is rejected: this is what removes mirrored / head-to-foot flipped fits that
   put the target on the patient's right.
3. Similarity ICP (scale searched), then a regularised affine fit (anisotropic
   width/length/depth), then optionally a coherent point drift (CPD) non-rigid fit whose
   displacement field carries p_T.
4. ``template='auto'``: both templates run; the lower two-sided cost wins (registration.register).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from echogui.core.registration import toolbox as tb
from echogui.core.registration.context import ScanContext
from echogui.core.registration.cpd import cpd_nonrigid, gauss
from echogui.core.registration.params import RegistrationParams
from echogui.core.registration.result import Attempt, RegistrationResult

UP = np.array([0.0, 0.0, 1.0])  # templates' anterior axis


def plausible(T, ctx: ScanContext, params: RegistrationParams, check_scale: bool = True) -> bool:
    """A fit whose axes stay near the patient's (not flipped/mirrored) and, optionally, of a
    plausible scale."""
    fp = params.fit
    eh, ea = tb.axis_errors_deg(T[:3, :3], ctx.head, ctx.anterior)
    if max(eh, ea) > fp.max_axis_angle_deg:
        return False
    return not check_scale or fp.scale_min <= tb.similarity_scale(T) <= fp.scale_max


def register_template(name, tpl, ctx: ScanContext, params: RegistrationParams) -> RegistrationResult:
    fp, tp = params.fit, params.template
    head, anterior = ctx.head, ctx.anterior
    t_pts = np.asarray(tpl.points, float)
    p_T = np.asarray(tpl.p_T, float)
    src = tb.with_normals(t_pts, fp.voxel_m, fp.normal_radius_m, UP)
    coarse_src = src.voxel_down_sample(fp.coarse_voxel_m)
    src_pts = np.asarray(src.points)
    coarse_pts = np.asarray(coarse_src.points)
    scan_pts, tree = ctx.scan_pts, ctx.tree
    attempts: list[Attempt] = []

    def sicp(source, T, rel, dist, iterations=None):
        return tb.scaled_icp(source, ctx.scan, T, rel, dist, iterations or fp.coarse_iterations, fp.robust_kernel_m)

    # 1. hypotheses: the patient frame with offsets along the head axis ...
    hyps = tb.patient_frame_starts(src_pts, scan_pts, head, anterior, tp.head_offsets_m, "frame")
    # ... and the paper's global FGR guesses at its three scales, if anatomically plausible.
    if tp.use_fgr_hypotheses:
        pp = params.paper
        c = t_pts.mean(axis=0)
        for s in pp.scales:
            S = tb.scale_about(c, s)
            sp = tb.with_normals(tb.apply(S, t_pts), fp.voxel_m, fp.normal_radius_m, UP)
            T0 = np.asarray(tb.fgr(sp, ctx.scan, tb.fpfh(sp, pp.fpfh_radius_m), ctx.fpfh(pp.fpfh_radius_m),
                                   pp.fgr_distance_m, pp.fgr_iterations, fp.seed))
            hyps.append((f"fgr{s:.1f}", T0 @ S))

    footprint = tb.Footprint(t_pts, fp.footprint_cell_m)

    def score(T, pts):
        return (tb.truncated_cost(tb.apply(T, pts), tree, fp.cost_cap_m)
                + footprint.cost(T, scan_pts, fp.cost_cap_m))

    # 2. rigid point-to-plane ICP from each (point-to-point ICP with scaling collapses the
    # scale on a partial overlap), flip/mirror rejection, two-sided truncated-cost ranking.
    scored = []
    rejected = 0
    for kind, T in hyps:
        eh, ea = tb.axis_errors_deg(T[:3, :3], head, anterior)
        if eh > fp.max_axis_angle_deg or ea > fp.max_axis_angle_deg:
            rejected += 1
            attempts.append(Attempt(name, "hypothesis", tb.similarity_scale(T), 0.0, float("nan"),
                                    f"{kind}: head {eh:.0f}°, anterior {ea:.0f}° off; rejected (flipped/mirrored)"))
            continue
        Tc = sicp(coarse_src, T, 1.0, fp.coarse_distance_m)
        s = tb.similarity_scale(Tc)
        eh, ea = tb.axis_errors_deg(Tc[:3, :3], head, anterior)
        cost = score(Tc, coarse_pts)
        ok = plausible(Tc, ctx, params)
        note = f"{kind}: head {eh:.0f}°, anterior {ea:.0f}° off, cost {np.sqrt(cost) * 1000:.1f} mm"
        if not ok:
            rejected += 1
            note += "; rejected (flipped/mirrored or implausible scale)"
        attempts.append(Attempt(name, "rigid-icp", s, *tb.fitness(tb.apply(Tc, coarse_pts), tree,
                                                                  fp.icp_distance_m), note))
        if ok:
            scored.append((cost, kind, Tc))
    if not scored:
        T = np.eye(4)
        return RegistrationResult(T, 1.0, 0.0, float("inf"), False,
                                  f"every hypothesis ({rejected}) was flipped, mirrored or of implausible scale "
                                  f"(template {name})", attempts, tb.apply(T, p_T[None])[0], t_pts,
                                  info={"selection_cost_m": float("inf")})
    scored.sort(key=lambda v: v[0])
    # Scale: a bounded search (rigid ICP at each relative scale), scored by the same cost.
    best = None
    # The search runs on the coarse template; the winner is refined once at full resolution.
    for cost, kind, Tc in scored[: tp.refine_top]:
        for rel in tp.scales:
            Tf = sicp(coarse_src, Tc, rel, fp.icp_distance_m * 1.5)
            st = tb.similarity_scale(Tf)
            if not plausible(Tf, ctx, params):
                continue
            c2 = score(Tf, coarse_pts)
            f, rmse = tb.fitness(tb.apply(Tf, coarse_pts), tree, fp.icp_distance_m)
            attempts.append(Attempt(name, "scaled-rigid-icp", st, f, rmse,
                                    f"{kind} x{rel:.2f}: cost {np.sqrt(c2) * 1000:.1f} mm (coarse)"))
            if best is None or c2 < best[0]:
                best = (c2, Tf, f, rmse)
    if best is not None:
        Tf = sicp(src, best[1], 1.0, fp.icp_distance_m)
        best = (score(Tf, src_pts), Tf, *tb.fitness(tb.apply(Tf, t_pts), tree, fp.icp_distance_m))
        attempts.append(Attempt(name, "rigid-icp-fine", tb.similarity_scale(Tf), best[2], best[3],
                                f"cost {np.sqrt(best[0]) * 1000:.1f} mm"))
    if best is None:
        best = (scored[0][0], scored[0][2], *tb.fitness(tb.apply(scored[0][2], t_pts), tree, fp.icp_distance_m))
    cost_sim, T_sim, f_sim, rmse_sim = best
    s = tb.similarity_scale(T_sim)
    info = {"similarity_fitness": f_sim, "similarity_rmse_m": rmse_sim, "rejected_hypotheses": rejected,
            "similarity_point_B": tb.apply(T_sim, p_T[None])[0], "selection_cost_m": float(np.sqrt(cost_sim))}

    # 3. anisotropic (affine) refinement, regularised toward the similarity.
    T_fit = T_sim
    ap = params.affine
    if ap.enabled:
        T_aff = tb.affine_refine(src_pts, T_sim, scan_pts, tree, fp.icp_distance_m, ap.iterations, ap.regularisation)
        c_aff = (tb.truncated_cost(tb.apply(T_aff, src_pts), tree, fp.cost_cap_m)
                 + footprint.cost(T_sim, scan_pts, fp.cost_cap_m))
        f_aff, rmse_aff = tb.fitness(tb.apply(T_aff, t_pts), tree, fp.icp_distance_m)
        attempts.append(Attempt(name, "affine", tb.similarity_scale(T_aff), f_aff, rmse_aff,
                                f"cost {np.sqrt(c_aff) * 1000:.1f} mm"))
        info.update(affine_fitness=f_aff, affine_rmse_m=rmse_aff, affine_point_B=tb.apply(T_aff, p_T[None])[0])
        if c_aff <= cost_sim:  # only if it fits better
            T_fit = T_aff
            info["selection_cost_m"] = float(np.sqrt(c_aff))
    aligned = tb.apply(T_fit, t_pts)
    p_B = tb.apply(T_fit, p_T[None])[0]
    f_final, rmse_final = tb.fitness(aligned, tree, fp.icp_distance_m)

    # 4. non-rigid (CPD) on the overlap, the displacement field evaluated at p_T.
    if tp.nonrigid:
        cp = tp.cpd
        Y = tb.apply(T_fit, src_pts)
        Y = Y[:: max(1, int(np.ceil(len(Y) / cp.template_points)))]
        # Only the scan's overlap with the template: scan points beyond the template's crop
        # would otherwise pull its border outward and slide the whole field (and p_T).
        d_near = cKDTree(Y).query(scan_pts, distance_upper_bound=cp.margin_m)[0]
        X = scan_pts[np.isfinite(d_near)]
        X = X[:: max(1, int(np.ceil(len(X) / cp.scan_points)))]
        C = Y[:: max(1, int(np.ceil(len(Y) / cp.centres)))]
        W, sigma2, C = cpd_nonrigid(X, Y, cp.beta_m, cp.lam, cp.w, cp.iterations, centres=C)
        shift = gauss(p_B[None], C, cp.beta_m) @ W
        aligned = aligned + gauss(aligned, C, cp.beta_m) @ W
        p_B = p_B + shift[0]
        f_final, rmse_final = tb.fitness(aligned, tree, fp.icp_distance_m)
        attempts.append(Attempt(name, "cpd", s, f_final, rmse_final, f"σ={np.sqrt(sigma2) * 1000:.1f} mm"))
        info.update(nonrigid_shift_m=float(np.linalg.norm(shift)))
    info.update(final_fitness=f_final, final_rmse_m=rmse_final, mapped_point_B=p_B.copy())
    if tp.project_along_anterior:
        p_B = project_along(p_B, anterior, scan_pts, tp.projection_radius_m)
    converged = f_final >= fp.fitness_threshold
    reason = "" if converged else (f"final fit reached fitness {f_final:.3f} < {fp.fitness_threshold} "
                                   f"(template {name}, similarity fitness {f_sim:.3f})")
    return RegistrationResult(T_B_template=T_sim, scale=s, fitness=f_final, inlier_rmse_m=rmse_final,
                              converged=converged, reason=reason, attempts=attempts, template_point_B=p_B,
                              aligned_points=aligned, info=info)


def project_along(p, axis, pts, radius):
    """First skin hit of the line through p along -axis (the PMI rule's own projection);
    p itself when no scan point lies within `radius` of the line."""
    d = pts - p
    along = d @ axis
    off = np.linalg.norm(d - np.outer(along, axis), axis=1)
    near = off <= radius
    if not near.any():
        return p
    return pts[np.flatnonzero(near)[np.argmax(along[near])]]
