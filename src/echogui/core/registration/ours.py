"""'ours' (the default): the chest shape model (core/shape_model.py) fitted to the trunk the
scan shows, from starts the scan's own geometry gives.

1. The trunk (registration/torso.py): midline and yaw, the chest's height above the bed, its
   extent along the head axis. Nothing about where the sweeps were aimed is assumed.
2. Starts: the model's mean chest laid on the bed plane, its midline on the trunk's, turned
   by the yaw, at head-axis positions every ``start_step_m`` along the trunk and at lateral
   offsets, dropped onto the scan beneath it (a large build's chest is far higher above the
   bed than the members' median); each refined by a fit of the mean shape (``coarse_modes``
   directions) on a coarse copy of the scan and scored by the model's truncated distance to
   the scan. The starts, and step 3's stiff fits, run on ``threads`` threads.
3. The best ``refine`` distinct starts are fitted by a stiff model (``locate_modes``
   directions: it decides where the chest is); the best of those by score plus fit cost
   (``locate_cost_weight_m``) is given the full model
   (pose and shape, occluders in front of the skin left out), held near that pose.
4. The PMI is the fitted model's; ``probe_pose`` puts it on the scan.
5. The predicted error (``placement_uncertainty``): how far the point could as well be,
   from every placement the search scored; ``converged`` is that prediction within
   ``OursParams.converged_max_m`` (core.estimate adds the snap onto the scan).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.spatial import cKDTree

from echogui.core import shape_model as sm
from echogui.core.evaluation_trials import tangential_error
from echogui.core.registration import toolbox as tb
from echogui.core.registration.context import ScanContext
from echogui.core.registration.params import RegistrationParams
from echogui.core.registration.result import Attempt, RegistrationResult
from echogui.core.registration.torso import TorsoError, find_torso


def sexes_for(template) -> tuple:
    """'male'/'female' keeps the members of that sex (intermediate bodies belong to both);
    'auto' (or a Template object) keeps all."""
    return () if template == "auto" or not isinstance(template, str) else (template, "intermediate")


def _pose(frame, vc: float, height_m: float, lateral: float = 0.0) -> np.ndarray:
    """Model (chest-centred {P} axes) -> {B}: its centre on the trunk's midline at head
    coordinate vc, `height_m` above the bed, its y along the trunk's head direction."""
    b = frame.midline_b
    s = np.sqrt(1.0 + b * b)
    head = (frame.head + b * frame.left) / s
    left = (frame.left - b * frame.head) / s
    T = np.eye(4)
    T[:3, :3] = np.stack([left, head, frame.anterior], axis=1)
    T[:3, 3] = (frame.left * (frame.lateral_at(vc) + lateral * s) + frame.head * vc
                + frame.anterior * (frame.bed_offset_m + height_m))
    return T


def _score(Y, T, footprint, pts, nrm, tree, cap, occlusion_m) -> float:
    """Two-sided truncated rms point-to-plane distance (m, on the scan's normals): the model's
    vertices to the scan, and the scan's points inside the model's outline to the model
    (occluders, in front of it by more than `occlusion_m`, left out); no partner within `cap`
    counts as `cap`."""
    d, j = tree.query(Y, distance_upper_bound=cap)
    ok = np.isfinite(d)
    r1 = np.full(len(Y), cap)
    r1[ok] = np.minimum(np.abs(np.einsum("ij,ij->i", nrm[j[ok]], Y[ok] - pts[j[ok]])), cap)
    q = (pts - T[:3, 3]) @ T[:3, :3]           # scan into the fitted model frame
    inside = footprint.inside(q[:, :2])
    if inside.sum() < 20:
        return float(np.sqrt(np.mean(r1 ** 2) + cap ** 2))
    pi, ni = pts[inside], nrm[inside]
    d2, j2 = cKDTree(Y).query(pi, distance_upper_bound=cap)
    ok2 = np.isfinite(d2)
    r2 = np.full(len(pi), cap)
    r2[ok2] = np.einsum("ij,ij->i", ni[ok2], pi[ok2] - Y[j2[ok2]])
    seen = ~(ok2 & (r2 > occlusion_m))
    r2 = np.minimum(np.abs(r2[seen]), cap)
    return float(np.sqrt(np.mean(r1 ** 2) + (np.mean(r2 ** 2) if len(r2) else cap ** 2)))


def _drop_height(Y, pts, across_tree, frame, radius_m) -> float:
    """How far to move the model's vertices Y along the trunk's anterior axis to meet the scan
    beneath them (`across_tree`: the scan's points in the trunk's left / head plane):
    the median, over vertices with a scan point within `radius_m` across, of the nearest such
    point's height minus the vertex's (0 when fewer than a tenth of the vertices have one)."""
    d, j = across_tree.query(np.c_[Y @ frame.left, Y @ frame.head], distance_upper_bound=radius_m)
    ok = np.isfinite(d)
    if ok.sum() < 0.1 * len(Y):
        return 0.0
    return float(np.median((pts[j[ok]] - Y[ok]) @ frame.anterior))


def _plausible(T, frame, op, heights) -> str:
    """Why a fitted pose cannot be this patient lying on this bed ('' when it can): tilted off
    the bed, or its chest centre lower or higher above the bed than any member's allows."""
    z = T[:3, 2]
    tilt = np.degrees(np.arccos(np.clip(z @ frame.anterior, -1.0, 1.0)))
    if tilt > op.max_tilt_deg:
        return f"tilted {tilt:.0f} deg off the bed"
    h = float(T[:3, 3] @ frame.anterior) - frame.bed_offset_m
    if not (heights[0] - op.height_margin_m <= h <= heights[1] + op.height_margin_m):
        return f"its chest centre {h * 100:.0f} cm above the bed"
    return ""


def register_ours(template, cands, ctx: ScanContext, params: RegistrationParams) -> RegistrationResult:
    op, sp = params.ours, params.shape_model
    t_start = time.perf_counter()
    attempts: list[Attempt] = []
    tm = {}
    pts, nrm, tree = ctx.surface()
    tree = tree or cKDTree(pts)
    try:
        frame = find_torso(pts, ctx.head, ctx.anterior, ctx.bed_plane)
    except TorsoError as exc:
        return _failed(ctx, f"no trunk found on the scan: {exc}", attempts)
    tm["torso_s"] = time.perf_counter() - t_start
    model = sm.chest_model(sp, exclude=params.excluded(), sexes=sexes_for(template))
    # the model chest's outline seen along its anterior axis ({P} x, y; 1 cm cells, one empty
    # around), so that the score is two-sided: scan points inside it must lie on the model
    # too (or in front of it: occluders), or a chest model slides along the trunk onto the
    # neck or the abdomen at no cost
    footprint = tb.OutlineGrid(model.mean[:, :2], 0.01, margin=1)
    # 2. starts along the trunk, coarse rigid fits of the mean shape
    t0 = time.perf_counter()
    coarse_pts, coarse_nrm = ctx.coarse_surface(op.coarse_voxel_m)
    coarse_tree = cKDTree(coarse_pts)
    height = float(np.median(model.centre_P[:, 2]))
    heights = (float(model.centre_P[:, 2].min()), float(model.centre_P[:, 2].max()))
    coarse_model = model.truncated(op.coarse_modes)
    lo, hi = frame.head_range_m
    centres = np.arange(lo + op.start_margin_m, hi - op.start_margin_m + 1e-9, op.start_step_m)
    if len(centres) == 0:
        centres = np.array([0.5 * (lo + hi)])
    scored = []
    # each start is dropped onto the scan along the anterior axis (the median height difference
    # between the mean chest's vertices and the scan beneath them): a chest far higher above
    # the bed than the members' median (a large build) is then still within the coarse fit's
    # reach, which it was not from the members' height (shipped female_heavy_large: 7 cm low;
    # mean e_par on tune / validate: 9.9 / 21.3 -> 10.5 / 21.0 mm; on the shipped phantoms, with
    # the bed-plane fix of core.preprocessing: 27.5 / 147 mm mean / worst -> 7.5 / 12.8 mm)
    across_tree = cKDTree(np.c_[coarse_pts @ frame.left, coarse_pts @ frame.head])

    def start(vc, lat):
        """One start's coarse fit: (its Attempt, its entry for `scored` or None)."""
        T0 = _pose(frame, vc, height, lat)
        T0[:3, 3] += frame.anterior * _drop_height(model.mean @ T0[:3, :3].T + T0[:3, 3], coarse_pts, across_tree,
                                                   frame, op.coarse_distance_m)
        where = f"chest at {vc * 100:+.0f} cm, lateral {lat * 100:+.0f} cm"
        try:
            f = sm.fit(coarse_model, coarse_pts, coarse_nrm, T0, None, sp, tree=coarse_tree,
                       rigid_only=op.coarse_modes == 0, iterations=op.coarse_iterations,
                       distance_start_m=op.coarse_distance_m)
        except sm.FitError as exc:
            return Attempt("model", "start", 1.0, 0.0, float("nan"), f"{where}: {exc}"), None
        why = _plausible(f.T_B_P, frame, op, heights)
        s = _score(f.vertices_B, f.T_B_P, footprint, coarse_pts, coarse_nrm, coarse_tree, op.score_cap_m,
                   sp.occlusion_m)
        attempt = Attempt("model", "start", 1.0, f.coverage, f.rms_m,
                          f"{where}: score {s * 1000:.1f} mm" + (f"; rejected: {why}" if why else ""))
        return attempt, (None if why else (s, vc, lat, f.T_B_P, f.point_B, s + op.locate_cost_weight_m * f.cost))

    # the starts are independent: on threads (the k-d tree queries release the GIL), their
    # results taken in the starts' order, so the same scan gives the same search
    grid = [(vc, lat) for vc in centres for lat in op.lateral_offsets_m]
    with ThreadPoolExecutor(max_workers=max(1, op.threads)) as pool:
        for attempt, entry in pool.map(lambda a: start(*a), grid):
            attempts.append(attempt)
            if entry is not None:
                scored.append(entry)
    tm["starts_s"] = time.perf_counter() - t0
    if not scored:
        return _failed(ctx, "the chest model could not be placed on the trunk", attempts, frame)
    scored.sort(key=lambda x: x[0])
    chosen = []
    for s, vc, lat, T, *_ in scored:
        if all(np.linalg.norm(T[:3, 3] - c[3][:3, 3]) > op.distinct_m for c in chosen):
            chosen.append((s, vc, lat, T))
        if len(chosen) >= op.refine:
            break
    # 3. the stiff model (few directions) decides where the chest is; the full model then
    # explains its shape, held near that pose: a flexible model fits a chest almost anywhere
    # along the trunk (measured: it made a 9 cm slide score better than the right place)
    t0 = time.perf_counter()
    stiff = model.truncated(op.locate_modes)

    def locate(vc, T):
        """One refined start's stiff fit: (its Attempt, its entry for `located` or None)."""
        try:
            f = sm.fit(stiff, pts, nrm, T, None, sp, tree=tree)
        except sm.FitError as exc:
            return Attempt("model", "locate", 1.0, 0.0, float("nan"), f"from chest at {vc * 100:+.0f} cm: {exc}"), None
        why = _plausible(f.T_B_P, frame, op, heights)
        s = _score(f.vertices_B, f.T_B_P, footprint, pts, nrm, tree, op.score_cap_m, sp.occlusion_m)
        attempt = Attempt("model", "locate", 1.0, f.coverage, f.rms_m,
                          f"from chest at {vc * 100:+.0f} cm: score {s * 1000:.1f} mm, fit cost {f.cost:.3f}"
                          + (f"; rejected: {why}" if why else ""))
        return attempt, (None if why else (s, f, vc, s + op.locate_cost_weight_m * f.cost))

    located = []
    with ThreadPoolExecutor(max_workers=max(1, op.threads)) as pool:
        for attempt, entry in pool.map(lambda c: locate(c[1], c[3]), chosen):
            attempts.append(attempt)
            if entry is not None:
                located.append(entry)
    best = None  # the full model's fit at the located chest
    if located:
        # the located chest is the one with the best surface score *and* fit objective (data +
        # the shape prior): a place the model explains only by bending far from every member
        # (the shape prior's share of the cost) is not where the chest is, however much of the
        # scan it covers (tune family: the surface score alone slid 12 of 80 chests > 20 mm,
        # most 5-7 cm headward, the wrong placement always the costlier fit)
        located.sort(key=lambda x: x[3])
        score, f_loc, _, _ = located[0]
        try:
            f = sm.fit(model, pts, nrm, f_loc.T_B_P, np.r_[f_loc.coefficients, np.zeros(len(model.sd) - len(stiff.sd))],
                       sp, tree=tree, pose_prior=(f_loc.T_B_P, op.pose_sigma_m, np.radians(op.pose_sigma_deg)))
        except sm.FitError as exc:
            attempts.append(Attempt("model", "fit", 1.0, 0.0, float("nan"), f"shape: {exc}"))
        else:
            s = _score(f.vertices_B, f.T_B_P, footprint, pts, nrm, tree, op.score_cap_m, sp.occlusion_m)
            attempts.append(Attempt("model", "fit", 1.0, f.coverage, f.rms_m, f"shape: score {s * 1000:.1f} mm"))
            best = f
    tm["fit_s"] = time.perf_counter() - t0
    if best is None:
        return _failed(ctx, "the chest model fit failed from every start", attempts, frame)
    # every placement weighed by the criterion that chose (score + cost), so that a place the
    # surface score alone prefers still counts as a doubt
    alternatives = [(x[3], x[1].point_B) for x in located] + [(x[5], x[4]) for x in scored]
    uncertainty, evidence = placement_uncertainty(best.point_B, f_loc.point_B, located[0][3], alternatives,
                                                  frame.anterior, op)
    converged = uncertainty <= op.converged_max_m
    reason = "" if converged else (
        f"predicted error {uncertainty * 1000:.0f} mm (more than {op.converged_max_m * 1000:.0f} mm): "
        + evidence["why"])
    gender = model.gender(best.coefficients)
    sex = "male" if gender >= 0.5 else "female"
    f_icp, rmse = tb.fitness(best.vertices_B, ctx.tree, params.fit.icp_distance_m)
    info = {"torso": {"midline_a_m": frame.midline_a_m, "yaw_deg": float(np.degrees(frame.yaw_rad)),
                      "top_m": frame.top_m, "head_range_m": list(frame.head_range_m), "width_m": frame.width_m},
            "shape_model": {"used": True, "members": len(model.members), "modes": len(model.sd),
                            "bodies": sorted({n.split("~")[0] for n in model.members}),
                            "excluded": list(params.excluded()),
                            "coefficients": best.coefficients, "rms_m": best.rms_m, "coverage": best.coverage,
                            "cost": best.cost, "T_B_P": best.T_B_P, "vertices_B": best.vertices_B,
                            "pmi_cov_B": best.pmi_cov_B, "n_pairs": best.n_pairs},
            "score_m": score, "scores_m": [x[3] for x in located], "surface_scores_m": [x[0] for x in located],
            "start_scores_m": [x[5] for x in scored], "start_surface_scores_m": [x[0] for x in scored], "start_points_B": [x[4] for x in scored], "fit_points_B": [x[1].point_B for x in located],
            "gender": gender, "timings_s": tm, "selection_cost_m": score, "evidence": evidence}
    tm["total_s"] = time.perf_counter() - t_start
    return RegistrationResult(T_B_template=best.T_B_P, scale=1.0, fitness=f_icp, inlier_rmse_m=rmse,
                              converged=bool(converged), reason=reason, attempts=attempts,
                              template_point_B=best.point_B, aligned_points=best.vertices_B, template=sex,
                              method="ours", info=info, uncertainty_m=float(uncertainty))


def placement_uncertainty(point, located_point, best_score, alternatives, normal, op) -> tuple[float, dict]:
    """The predicted error of the PMI along the skin (m) and the evidence it rests on.

    Three parts, added in quadrature: the model's own error on a chest it sees whole
    (``floor_m``); how far the full shape fit moved the point from where the stiff model had
    located it (a shape the stiff model could not explain); and how far the point could as
    well be: every other placement the search found (the refined starts and the coarse
    ones) weighted by how nearly it scored as well, exp(-(s - s_best)/T), its distance along
    the skin averaged in quadrature. A chest that two places explain equally well is not
    found, however good either fit is: that is the failure the fit's own statistics cannot
    see (its Gauss-Newton covariance was 1.1-1.4 mm on every tune trial, right or 10 cm off)."""
    n = normal / np.linalg.norm(normal)
    shift = float(tangential_error(point, n, located_point))
    w = np.array([np.exp(-max(s - best_score, 0.0) / op.score_temperature_m) for s, _ in alternatives])
    d2 = (np.atleast_1d(tangential_error(point, n, np.array([p for _, p in alternatives]))) ** 2
          if alternatives else np.zeros(0))
    spread = float(np.sqrt(np.sum(w * d2) / (1.0 + np.sum(w)))) if len(w) else 0.0
    total = float(np.sqrt(op.floor_m ** 2 + shift ** 2 + spread ** 2))
    parts = {"floor": op.floor_m, "shape shift": shift, "other placements": spread}
    main = max(("shape shift", "other placements"), key=lambda k: parts[k])
    why = {"shape shift": f"the full shape moved the point {shift * 1000:.0f} mm from where the chest was located",
           "other placements": f"the chest fits about as well {spread * 1000:.0f} mm away along the skin"}[main]
    return total, {"floor_m": op.floor_m, "shape_shift_m": shift, "placement_spread_m": spread,
                   "alternatives": int(len(w)), "normal_B": n, "why": why}


def _failed(ctx, reason, attempts, frame=None) -> RegistrationResult:
    p = np.median(ctx.scan_pts, axis=0)
    return RegistrationResult(np.eye(4), 1.0, 0.0, float("inf"), False, reason, attempts, p, np.zeros((0, 3)),
                              template="male", method="ours", info={"selection_cost_m": float("inf")})
