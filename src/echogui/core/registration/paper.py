"""'paper': II-C of the paper exactly.

For each template and each scale variant 1.0, 1.1, 0.9 about the template centroid: normals
+ FPFH, FGR (``decrease_mu=True``, seeded before every call), then point-to-plane ICP. A
variant with fitness >= 0.9 is accepted (the best one if several); otherwise the best
variant's side (larger or smaller than 1) sets the direction and the scale keeps growing or
shrinking in 10 % steps until the fitness reaches 0.9, a scale bound is hit or the step
budget runs out, in which case the best attempt is returned with ``converged=False`` and
the reason.
"""

from __future__ import annotations

import numpy as np

from echogui.core.registration import toolbox as tb
from echogui.core.registration.context import ScanContext
from echogui.core.registration.params import RegistrationParams
from echogui.core.registration.result import Attempt, RegistrationResult

UP = np.array([0.0, 0.0, 1.0])  # templates' anterior axis


def register_paper(name, tpl, ctx: ScanContext, params: RegistrationParams) -> RegistrationResult:
    fp, pp = params.fit, params.paper
    t_pts = np.asarray(tpl.points, float)
    c = t_pts.mean(axis=0)
    fs_scan = ctx.fpfh(pp.fpfh_radius_m)
    attempts: list[Attempt] = []
    fits: dict[float, tuple] = {}

    def fit(s):
        s = round(float(s), 4)
        if s in fits:
            return fits[s]
        S = tb.scale_about(c, s)
        src = tb.with_normals(tb.apply(S, t_pts), fp.voxel_m, fp.normal_radius_m, UP)
        T0 = tb.fgr(src, ctx.scan, tb.fpfh(src, pp.fpfh_radius_m), fs_scan, pp.fgr_distance_m, pp.fgr_iterations,
                    fp.seed)
        res = tb.icp(src, ctx.scan, T0, fp.icp_distance_m, fp.icp_iterations)
        T = np.asarray(res.transformation) @ S
        f, rmse = tb.fitness(tb.apply(T, t_pts), ctx.tree, fp.icp_distance_m)
        attempts.append(Attempt(name, "fgr+icp", s, f, rmse))
        fits[s] = (T, f, rmse, s)
        return fits[s]

    for s in pp.scales:
        fit(s)
    ok = [v for v in fits.values() if v[1] >= fp.fitness_threshold]
    reason = ""
    if not ok:
        best = max(fits.values(), key=lambda v: v[1])
        if best[3] > 1.0:
            direction = 1.0
        elif best[3] < 1.0:
            direction = -1.0
        else:  # the unscaled variant won: go toward the better of its neighbours
            up = fits.get(round(1.0 + pp.scale_step, 4), (None, -1))[1]
            down = fits.get(round(1.0 - pp.scale_step, 4), (None, -1))[1]
            direction = 1.0 if up >= down else -1.0
        s = max(v[3] for v in fits.values()) if direction > 0 else min(v[3] for v in fits.values())
        for _ in range(pp.max_scale_steps):
            s = s + direction * pp.scale_step
            if not (fp.scale_min - 1e-9 <= s <= fp.scale_max + 1e-9):
                reason = f"scale bound {fp.scale_min}–{fp.scale_max} reached without fitness ≥ {fp.fitness_threshold}"
                break
            v = fit(s)
            if v[1] >= fp.fitness_threshold:
                ok = [v]
                break
        else:
            reason = f"{pp.max_scale_steps} scale steps without fitness ≥ {fp.fitness_threshold}"
    pool = ok or list(fits.values())
    T, f, rmse, s = max(pool, key=lambda v: (v[1], -v[2]))
    aligned = tb.apply(T, t_pts)
    if not ok:
        reason = reason or "no scale variant reached the fitness threshold"
        reason += f" (best fitness {f:.3f} at scale {s:.2f}, template {name})"
    return RegistrationResult(T_B_template=T, scale=s, fitness=f, inlier_rmse_m=rmse, converged=bool(ok),
                              reason=reason, attempts=attempts,
                              template_point_B=tb.apply(T, np.asarray(tpl.p_T, float)[None])[0],
                              aligned_points=aligned)
