"""'multiatlas': multi-start multi-atlas transfer of the PMI (no template stage).

Every shipped phantom (and both templates, as members) is an annotated atlas
(core/atlas.py). Each is placed on the scan in the patient frame at 3 offsets 8 cm apart
along the head axis on 2 cm voxel copies of atlas and scan, one coarse robust ICP each (~3 ms
each); the best start of each atlas is kept, the ``refine`` best atlases get a robust ICP +
regularised affine on their 1 cm copies, and the mapped PMIs of the ``k`` best by two-sided
cost are fused by a weighted geometric median (fitness: every atlas point). The per-atlas
jobs run on ``threads`` threads in a fixed order, so the result does not depend on the
thread count. Atlas clouds (and their voxel copies) depend only on the phantom set:
``estimate()`` builds them on a background thread (``prefetch``) while the scan is
preprocessed.

Measured on the held-out phantoms (benchmarks/accuracy.py), not adopted: a scale search per
atlas, CPD non-rigid transfer of p_T, a rigid patch ICP around p_T, a locally weighted
affine, projecting p_T along -anterior, ranking by the local cost near p_T (each within
±0.5 mm of the mean or worse; CPD and the patch ICP much worse, 10.4 mm mean); fusing 3 or 7
atlases, 5 starts 5 cm apart, 1.2 or 1.6 cm start clouds, refining at 5 mm: within ±0.4 mm,
only slower.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from echogui.core.atlas import load_atlases, members, sex_of
from echogui.core.registration import toolbox as tb
from echogui.core.registration.atlas_fit import fuse, refine_fit
from echogui.core.registration.context import ScanContext
from echogui.core.registration.params import RegistrationParams
from echogui.core.registration.result import Attempt, RegistrationResult

_CACHE: dict = {}
_LOCK = threading.Lock()


def _prepare_ms(atlas, params: RegistrationParams):
    """An atlas's clouds for the multi-start fit, memoised per process (they do not depend on
    the scan): 5 mm (fine ICP, affine, cost), ``coarse_voxel_m`` (scale search), and
    ``start_voxel_m`` (starts), plus its footprint. Source normals are not needed:
    point-to-plane ICP uses the scan's."""
    fp, mp = params.fit, params.multistart
    key = (atlas.name, atlas.meta.get("pitch_m"), len(atlas.points), fp.voxel_m, fp.coarse_voxel_m,
           mp.start_voxel_m, fp.footprint_cell_m)
    with _LOCK:
        hit = _CACHE.get(key)
    if hit is None or hit[0] is not atlas:
        src = tb.pcd(atlas.points).voxel_down_sample(fp.voxel_m)
        coarse = src.voxel_down_sample(fp.coarse_voxel_m)
        start = src.voxel_down_sample(mp.start_voxel_m)
        hit = (atlas, src, coarse, start, tb.Footprint(atlas.points, fp.footprint_cell_m))
        with _LOCK:
            _CACHE[key] = hit
    return hit[1:]


def prepare(params: RegistrationParams, directory: Path | None = None) -> dict:
    """Build (or fetch) every atlas and its multi-start clouds; returns the atlases by name."""
    atlases = load_atlases((), params.multistart.pitch_m, directory)
    for a in atlases.values():
        _prepare_ms(a, params)
    return atlases


_PREFETCH: dict = {}


def prefetch(params: RegistrationParams) -> threading.Thread:
    """Start `prepare` on a background thread (once per process): `estimate()` calls this
    before preprocessing, so the atlases are ready on the second core when registration
    starts. Any error is left for the foreground call to raise."""
    fp, mp = params.fit, params.multistart
    key = (fp.voxel_m, fp.coarse_voxel_m, mp.start_voxel_m, fp.footprint_cell_m, mp.pitch_m)
    with _LOCK:
        th = _PREFETCH.get(key)
        if th is None:
            def run():
                try:
                    prepare(params)
                except Exception:  # noqa: BLE001 - the foreground call reports it
                    pass
            th = threading.Thread(target=run, name="atlas-prefetch", daemon=True)
            _PREFETCH[key] = th
            th.start()
    return th


def _start_atlas(atlas, ctx: ScanContext, params: RegistrationParams):
    """Every start of one atlas: a coarse robust ICP each, ranked by the two-sided cost."""
    fp, mp = params.fit, params.multistart
    src, coarse, start, footprint = _prepare_ms(atlas, params)
    scan_start, scan_start_pts = ctx.start_copy(mp.start_voxel_m)
    pts = np.asarray(start.points)
    cap = fp.cost_cap_m
    best = None
    tried = []
    starts = tb.patient_frame_starts(np.asarray(coarse.points), ctx.scan_pts, ctx.head, ctx.anterior,
                                     mp.head_offsets_m)
    for kind, T0 in starts:
        Tc = tb.scaled_icp(start, scan_start, T0, 1.0, mp.start_distance_m, mp.start_iterations, fp.robust_kernel_m)
        s = tb.similarity_scale(Tc)
        eh, ea = tb.axis_errors_deg(Tc[:3, :3], ctx.head, ctx.anterior)
        if max(eh, ea) > fp.max_axis_angle_deg or not (fp.scale_min <= s <= fp.scale_max):
            tried.append((kind, None))
            continue
        c = tb.truncated_cost(tb.apply(Tc, pts), ctx.tree, cap) + footprint.cost(Tc, scan_start_pts, cap)
        tried.append((kind, float(c)))
        if best is None or c < best[0]:
            best = (float(c), kind, Tc)
    return best, tried


def _refine_atlas(atlas, Tc, ctx: ScanContext, params: RegistrationParams):
    """refine_fit on the multi-start clouds (the fine stage on the 1 cm copy by default)."""
    mp = params.multistart
    src, coarse, start, footprint = _prepare_ms(atlas, params)
    fine = coarse if mp.refine_coarse else src
    return refine_fit(atlas, Tc, ctx, params, coarse, footprint, mp.scales, fine, iterations=mp.fine_iterations)


def map_ordered(fn, items, threads):
    """fn over items, results in the items' order (so the outcome never depends on scheduling)."""
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=threads) as ex:
        return list(ex.map(fn, items))


def register_multistart(ctx: ScanContext, params: RegistrationParams, atlases: dict, sexes=()) -> RegistrationResult | None:
    """Every member atlas from several patient-frame starts, the best fits fused. None when
    no atlas is a member (after leave-one-out and the sex filter)."""
    mp = params.multistart
    tm = {}
    t0 = time.perf_counter()
    atlases = members(atlases, params.excluded(), sexes)
    if not atlases:
        return None
    ctx.start_copy(mp.start_voxel_m)
    names = sorted(atlases)
    tm["atlases_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    started = map_ordered(lambda n: _start_atlas(atlases[n], ctx, params), names, mp.threads)
    attempts = []
    starts = {}
    for n, (best, tried) in zip(names, started):
        for kind, c in tried:
            attempts.append(Attempt(n, "start", 1.0, 0.0, float("nan"),
                                    f"{kind}: " + ("rejected (flipped/mirrored or implausible scale)" if c is None
                                                   else f"cost {np.sqrt(c) * 1000:.1f} mm")))
        if best is not None:
            starts[n] = best
    if not starts:
        T = np.eye(4)
        return RegistrationResult(T, 1.0, 0.0, float("inf"), False,
                                  "every start of every atlas was flipped, mirrored or of implausible scale",
                                  attempts, np.median(ctx.scan_pts, axis=0), np.zeros((0, 3)),
                                  template=sexes[0] if sexes else "male", method="multiatlas",
                                  info={"selection_cost_m": float("inf")})
    chosen = sorted(starts, key=lambda n: (starts[n][0], n))[: max(mp.refine, mp.k)]
    tm["starts_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    refined = map_ordered(lambda n: _refine_atlas(atlases[n], starts[n][2], ctx, params), chosen, mp.threads)
    fits = {n: r for n, r in zip(chosen, refined) if r is not None}
    for n in chosen:
        if n in fits:
            attempts.append(Attempt(n, "atlas-fit", fits[n]["scale"], fits[n]["fitness"], fits[n]["rmse"],
                                    f"start {starts[n][1]}, cost {np.sqrt(fits[n]['cost']) * 1000:.1f} mm"))
    if not fits:
        n = chosen[0]
        T = starts[n][2]
        return RegistrationResult(T, tb.similarity_scale(T), 0.0, float("inf"), False,
                                  "no atlas could be refined", attempts,
                                  tb.apply(T, atlases[n].p_T[None])[0], tb.apply(T, atlases[n].points),
                                  template=sex_of(atlases[n]), method="multiatlas")
    tm["refine_s"] = time.perf_counter() - t0
    used, c, w, P, p, aligned, f, rmse = fuse(fits, atlases, mp.k, mp.weight_sigma_m, mp.fusion, ctx, params)
    best = fits[used[0]]
    converged = bool(f >= params.fit.fitness_threshold)
    info = dict(atlas_used=used, atlas_weights=w.tolist(), atlas_points_B=P,
                atlas_costs_m={n: float(np.sqrt(fits[n]["cost"])) for n in fits},
                atlas_fitness={n: fits[n]["fitness"] for n in fits},
                atlas_starts={n: starts[n][1] for n in starts}, selection_cost_m=float(c.min()),
                best_atlas=used[0], atlas_excluded=list(params.excluded()), timings_s=tm,
                n_starts=int(sum(len(t) for _, t in started)))
    reason = "" if converged else (f"best atlas {used[0]} reached fitness {f:.3f} < {params.fit.fitness_threshold}")
    sex = sexes[0] if sexes else sex_of(atlases[used[0]])
    return RegistrationResult(T_B_template=best["T_sim"], scale=best["scale"], fitness=f, inlier_rmse_m=rmse,
                              converged=converged, reason=reason, attempts=attempts, template_point_B=p,
                              aligned_points=aligned, template=sex, method="multiatlas", info=info)
