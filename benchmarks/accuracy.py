"""Accuracy of the initial probe point: the paper's method against ours, on simulated patients.

Every phantom that is not a template source gets 3 trials, each a new simulated two-sweep
capture (echogui.devices.sim.capture: new sensor noise, patient shift up to ±30 mm and yaw
up to ±8° on the bed, probe clearance 0.10–0.30 m i.e. LiDAR stand-off ≈ 0.3–0.5 m, floor
below the bed, arms on the bed), reconstructed with the true extrinsics, preprocessed once and
registered by each method (template 'auto'). e_∥ is the contract's tangential error to the
ground-truth PMI. Then Table II: surface metrics for a male-like and a female-like phantom at
5 clearance/tilt configurations.

Methods: 'paper' (II-C: FPFH + FGR + ICP, ±10 % scale loop), 'ours' (the default of
`echogui estimate` since 2026-12-24: the chest shape model of its own 80-body family fitted
from starts along the trunk, registration/ours.py; until then multi-atlas + shape model),
'multiatlas' (multi-start multi-atlas: what 'ours' was until 2026-12-16), 'template'
(the patient-frame template fit) and 'atlas' (template fit, then atlases started from it).
'ours', 'multiatlas' and 'atlas' are evaluated leave-one-out: the subject's own phantom is in
neither its atlases nor its shape model. The multi-start's few settings (3 starts 8 cm
apart, 2 cm start clouds, 5 atlases refined on their 1 cm copies, the templates as members)
were chosen for speed at equal accuracy on trial set 0; the shape model's settings are its
first ones (λ 1, all modes, 30 iterations, pairs 20 -> 8 mm), measured on all four sets and
not tuned (variations in the note of issue 4 were all within noise or worse).

Figures (2026-12-25, `--methods ours,multiatlas,paper --no-surface`, 11 phantoms x 3 trials):
  ours 14.4 mm mean, 134 mm worst, within-subject SD 26.1 mm, 27 % converged (worst converged
  12.8 mm); multiatlas 8.5 / 19.3 / 1.1 mm, 100 %; paper 30.1 / 218 / 29.5 mm, 79 %. The new
  'ours' loses here to multiatlas, on the two large female builds most (female_heavy_large
  50 mm mean, female_short_large 36.5 mm: placed 9-12 cm off), and wins on the widened
  population it was made for (population_trials.py).
Figures (2026-12-16, 11 phantoms x 3 trials, `--methods paper,ours,multiatlas,template,atlas`):
  method      mean e_∥  worst    within-subject SD  ICC(1,1)  converged  median registration
  paper       30.0 mm   218 mm   30.1 mm            0.63       79 %       2.4 s
  ours         4.7 mm   15.6 mm   1.8 mm            0.72      100 %       0.36 s
  multiatlas   8.5 mm   19.3 mm   1.1 mm            0.94      100 %       0.22 s
  template    19.9 mm   153 mm   20.3 mm            0.47       82 %       0.83 s
  atlas       16.4 mm   183 mm   28.1 mm            0.17       94 %       1.4 s
  surface, unaligned: RMSE 1.3 mm, e95 2.1 mm (male_muscular, female_muscular, 5 configs each)
  2026-12-25, issue 11's branch, `--methods ours --no-surface`: with the quadrics surface (the
  default) 6.8 mm mean, worst 51.0 mm, SD 8.1 mm, 97 % converged (female_heavy_large t2 not
  converged; without it 5.4 mm); `--surface-method poisson` on the same trials 4.7 / 15.7 /
  1.8 mm / 100 %: a regression the quadrics bring. SurfaceFitParams(min_density_ratio=0.6)
  restored t2 (5.4 / 15.8 / 1.4 mm / 100 %; Table II unchanged within 0.02 mm) but not
  `--trial-set 1` (6.2 / 47.1 mm / 97 %, female_heavy_large again; Poisson 4.6 / 13.8 mm /
  100 %): not adopted.
  Table II (`--surface-only`), quadrics (Poisson), mean over 10: doc sensor bedside RMSE 0.47
  (0.63) mm, e95 0.93 (1.26), farthest 0.63 (0.89) / 1.22 (1.74); `--surface-sensor harsh`
  bedside 0.71 (1.05) / 1.41 (2.09), farthest 0.98 (1.47) / 1.90 (2.92); coverage >= 98.3 %
  of the raw cloud's; preprocessing 0.29-0.42 s CPU median on ~22,800 points.
  Fresh trials (`--methods ours,multiatlas --no-surface --trial-set N`):
    set 1: ours 4.6 / 13.8 / 1.6 mm / 100 %   multiatlas 8.2 / 22.9 / 1.6 mm / 100 %
    set 2: ours 5.2 / 16.0 / 1.3 mm / 100 %   multiatlas 8.6 / 22.1 / 1.4 mm / 100 %
    set 3: ours 4.6 / 15.1 / 1.4 mm / 100 %   multiatlas 8.5 / 17.7 / 1.8 mm / 100 %
    paper, the same sets (`--methods paper`): 24.8 / 181 / 26.0 mm / 76 %, 33.5 / 247 / 22.2 mm /
    85 %, 26.6 / 120 / 8.2 mm / 76 %
  (mean / worst / within-subject SD / converged). The worst subject is male_muscular for
  both (ours 11.6-14.9 mm mean, multiatlas 17.6-21.2): no shipped body has both its sex and
  its build, so every atlas point floats 12-27 mm above its PMI (which lies under the
  pectoral edge) and the nearest skin point slides medially and headward; the shape model
  combines the bodies and lands nearer. Its remaining error is lateral -6, headward +7 mm.
  The within-subject SD of 'ours' is higher than multiatlas's on set 0 (1.8 vs 1.1 mm; about
  equal on sets 1-3: 1.3-1.6 against 1.4-1.8); its ICC is lower mostly because the subjects'
  mean errors are closer together (a smaller between-subject spread), the SD being the
  target's measure of repeatability.
  Measured on sets 0/1 for multiatlas, not adopted: per-axis affine regularisation, a width
  scale search per atlas, a local second affine near p_T, projecting atlas points along
  their normals or -anterior, a trunk-width ratio, fusing the atlas points' nearest skin
  points (closest: 8.2/7.5/8.1 mm mean, 19.8/18.4/21.0 mm worst, SD 1.3/2.2/2.0 mm).

    .venv/bin/python benchmarks/accuracy.py [--trials 3] [--out DIR] [--phantoms a,b] [--no-surface]
                                            [--methods paper,ours,multiatlas,template,atlas] [--trial-set N]
    .venv/bin/python benchmarks/accuracy.py --population tune [--trials 8] [--subjects 0,1]
                                            [--posture-families a,b | --exclude-posture-families c]

`--population tune|validate|test` runs the widened-population protocol instead
(benchmarks/population_trials.py: the family's bodies, K seeded trials each, every method on
the same trials, a table per posture family); `validate` and `test` stay unseen until the
method is frozen.

Writes DIR/TRIALS_<method>.csv (contract format, for `echogui
evaluate-trials`) and DIR/accuracy.json, and prints one table.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from echogui.core.evaluation import surface_metrics, tangential_error, trials_report
from echogui.core.io import to_jsonable
from echogui.core.phantoms import list_phantoms, load_phantom, load_template
from echogui.core.preprocessing import PreprocessParams, preprocess
from echogui.core.probe_pose import ProbePoseParams, probe_pose
from echogui.core.reconstruction import reconstruct
from echogui.core.registration import RegistrationParams, register
from echogui.core.registration.params import OursParams
from echogui.devices.sim.capture import SimOptions, simulate_sweeps
from echogui.devices.sim.population import FAMILIES

COLS = ("subject", "trial", "probe_x_m", "probe_y_m", "probe_z_m", "normal_x", "normal_y", "normal_z",
        "marker_x_m", "marker_y_m", "marker_z_m")


def capture(name, seed, shift, yaw, clearance, tilts=(12.0, -12.0)):
    arr, truth = simulate_sweeps(SimOptions(phantom=name, seed=seed, patient_shift_m=tuple(shift),
                                            patient_yaw_deg=float(yaw), clearance_m=float(clearance),
                                            tilts_deg=tilts))
    raw = reconstruct(arr, np.asarray(truth["T_C_L"]))
    return np.asarray(raw.points), truth


def run_trials(phantoms, n_trials, methods, templates, trial_set=0, pre_params=PreprocessParams()):
    rows = {m: [] for m in methods}
    log = []
    for i, name in enumerate(phantoms):
        for t in range(n_trials):
            # trial_set 0 is the set the method's settings were chosen on; any other number draws
            # fresh placements and noise (a validation set nothing was tuned on)
            rng = np.random.default_rng([i, t, 7] if trial_set == 0 else [i, t, 7, trial_set])
            shift = rng.uniform(-0.03, 0.03, 2)
            yaw = rng.uniform(-8, 8)
            clearance = rng.uniform(0.10, 0.30)
            t0 = time.perf_counter()
            raw, truth = capture(name, seed=1000 * i + t + 100_000 * trial_set, shift=shift, yaw=yaw,
                                 clearance=clearance)
            t_sim = time.perf_counter() - t0
            gt = np.asarray(truth["pmi_B"])
            t0 = time.perf_counter()
            pre = preprocess(raw, pre_params)
            t_pre = time.perf_counter() - t0
            for m in methods:
                t0 = time.perf_counter()
                # 'ours', 'multiatlas' and 'atlas' use every phantom as an atlas: leave-one-out,
                # never the subject's own body (the templates come from the *_average bodies,
                # never tested)
                rp = RegistrationParams(method=m, atlas_exclude=(name,) if m in ("ours", "multiatlas", "atlas") else ())
                # the bed plane preprocessing found, as `echogui estimate` passes it (core.estimate)
                reg = register(pre.points, pre.normals, "auto", rp, templates=templates, bed_plane=pre.bed_plane)
                pp = probe_pose(pre.points, reg.template_point_B)
                t_reg = time.perf_counter() - t0
                e = float(tangential_error(pp.point_m, pp.normal, gt))
                # p_S - PMI in the patient frame (+x left, +y head, +z anterior): where the
                # error comes from (medial bias, head/foot slide, depth) -- see the report
                # of issue 4; the patient's pose on the bed is known to the simulator only.
                v = np.asarray(truth["patient_T_B"])[:3, :3].T @ (pp.point_m - gt)
                cands = {k: {"fitness": c["fitness"], "selection_cost_m": c.get("selection_cost_m")}
                         for k, c in reg.info.get("candidates", {}).items()}
                rows[m].append(dict(zip(COLS, [name, str(t + 1), *pp.point_m, *pp.normal, *gt])))
                log.append({"subject": name, "trial": t + 1, "method": m, "e_par_m": e, "converged": reg.converged,
                            "template": reg.template, "scale": reg.scale, "fitness": reg.fitness,
                            "preprocess_s": t_pre, "registration_s": t_reg, "n_raw": len(raw),
                            "shift_m": shift, "yaw_deg": yaw, "clearance_m": clearance, "reason": reg.reason,
                            "error_patient_frame_m": {"lateral": v[0], "head": v[1], "anterior": v[2]},
                            "candidates": cands})
                print(f"  {name:20s} t{t + 1} {m:5s} e∥ {e * 1e3:6.1f} mm  {reg.template:6s} s {reg.scale:.2f} "
                      f"f {reg.fitness:.3f} {'ok ' if reg.converged else 'NOT'} "
                      f"(lat {v[0] * 1e3:+5.1f} head {v[1] * 1e3:+5.1f} ant {v[2] * 1e3:+5.1f} mm)  pre {t_pre:.1f}s reg {t_reg:.1f}s "
                      f"(sim {t_sim:.1f}s)", file=sys.stderr, flush=True)
    return rows, log


# Table II, as issue 11 measures it: the chest region without alignment, 10 seeded captures
# (5 male, 5 female mannequins) at the bedside defaults and at the farthest stand-off.
SURFACE_CONFIGS = (("bedside defaults", 0.10, (12.0, -12.0)), ("farthest stand-off", 0.30, (12.0, -12.0)))
# The preprocessing (the default: robust local quadrics) and, for the record, the paper's
# Poisson surface it replaced (PreprocessParams.surface_method).
SURFACE_VARIANTS = (("preprocessed", PreprocessParams()), ("poisson", PreprocessParams(surface_method="poisson")))
PREVIOUS_PROBE = ProbePoseParams(normal_radius_m=0.0)  # the paper's k = 30 nearest points
# The paper's Table II (mannequins, FGR + ICP aligned; N = 10).
PAPER_TABLE_II = {"f_icp": 0.976, "e_icp_m": 0.00282, "c_l": 0.968, "e_rmse_m": 0.00278, "e95_m": 0.00486}


def sensor_model(kind: str):
    """'doc': the C1 model of rplidar-c1.md (the simulator's default). 'harsh': 1.5x its
    range noise (which is what the raw-cloud figures of issue 11 correspond to: 5.3 mm RMSE,
    8.4 mm e95 in the chest region here, 5.4 / 8.3 there), 3 % outliers and every footprint
    that straddles a depth edge a mixed pixel, 1.5 deg wide: preprocessing built for the
    sensor must not depend on the model's exact numbers."""
    from echogui.devices.sim.sensor import C1Model

    if kind == "doc":
        return C1Model()
    return C1Model(range_sigma_m=0.003, range_sigma_rel=0.003, outlier_p=0.03, mixed_pixel_p=1.0,
                   beam_divergence_deg=1.5)


def _surface_capture(name, seed, shift, yaw, clearance, tilts, model):
    arr, truth = simulate_sweeps(SimOptions(phantom=name, seed=seed, patient_shift_m=tuple(shift),
                                            patient_yaw_deg=float(yaw), clearance_m=float(clearance),
                                            tilts_deg=tilts, model=model))
    return np.asarray(reconstruct(arr, np.asarray(truth["T_C_L"])).points), truth


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(abs(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)), 0, 1))))


def _definitions(cloud, in_region, V, faces, truth):
    """The same cloud under other reference definitions (why figures differ between
    reports): unaligned distances of the whole cloud to the 3 mm truth points
    (CAPTURE.truth.ply, what `evaluate-surface` and this table measured before), and the
    share of the chest's mesh vertices (facing up) with a point within 5 mm."""
    from scipy.spatial import cKDTree

    d = cKDTree(np.asarray(truth["surface_points_B"])).query(cloud)[0]
    T_B_P = np.asarray(truth["patient_T_B"])
    up = (V - T_B_P[:3, 3]) @ T_B_P[:3, 2] > 0.05
    verts = V[up & in_region(V)]
    near = cKDTree(cloud).query(verts, distance_upper_bound=0.005)[0]
    return {"points3mm_rmse_m": float(np.sqrt(np.mean(d ** 2))), "vertex_coverage": float(np.mean(np.isfinite(near)))}


def surface_table(names, templates, n_per_phantom=5, sensor="doc"):
    """Per capture: the raw cloud and the preprocessed ones (SURFACE_VARIANTS) in the chest
    region unaligned (distances to the true mesh; coverage of the visible true surface within
    5 mm), the paper's aligned metrics, preprocessing CPU/wall time, the estimate ('ours',
    leave-one-out) and its probe normal against the true normal at the PMI (with the paper's
    k = 30 neighbours and with the present 20 mm disc), and the normal of the preprocessed
    points around the true PMI itself (the surface's own share of the normal's error)."""
    from echogui.core.evaluation_surface import (chest_region_P, in_region_P, region_surface_metrics,
                                                 visible_surface_samples)
    from echogui.core.geometry import transform_points
    from echogui.core.probe_pose import pca_normal

    model = sensor_model(sensor)
    out = []
    for label, clearance, tilts in SURFACE_CONFIGS:
        for name in names:
            ph = load_phantom(name)
            region = chest_region_P(ph.landmarks_m)
            for k in range(n_per_phantom):
                rng = np.random.default_rng([k, 11, int(clearance * 100)])
                shift, yaw = rng.uniform(-0.03, 0.03, 2), rng.uniform(-8, 8)
                raw, truth = _surface_capture(name, 500 + k, shift, yaw, clearance, tilts, model)
                T_B_P = np.asarray(truth["patient_T_B"])
                V = transform_points(T_B_P, ph.vertices)
                cov_pts = visible_surface_samples(V, ph.faces, T_B_P, region)

                def in_region(x, T_B_P=T_B_P, region=region):
                    return in_region_P(x, T_B_P, region)

                row = {"config": label, "phantom": name, "seed": 500 + k, "clearance_m": clearance,
                       "n_raw": len(raw)}
                row["raw"] = region_surface_metrics(raw, in_region(raw), V, ph.faces, cov_pts)
                row["raw"].update(_definitions(raw, in_region, V, ph.faces, truth))
                pmi, n_true = np.asarray(truth["pmi_B"]), np.asarray(truth["pmi_normal_B"])
                for key, pp in SURFACE_VARIANTS:
                    c0, t0 = time.process_time(), time.perf_counter()
                    pre = preprocess(raw, pp)
                    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
                    m = region_surface_metrics(pre.points, in_region(pre.points), V, ph.faces, cov_pts)
                    m.update(_definitions(pre.points, in_region, V, ph.faces, truth))
                    nb = pre.points[np.argsort(np.linalg.norm(pre.points - pmi, axis=1))[:30]]
                    reg = register(pre.points, pre.normals, "auto",
                                   RegistrationParams(method="ours", atlas_exclude=(name,)), templates=templates,
                                   bed_plane=pre.bed_plane)
                    probe = probe_pose(pre.points, reg.template_point_B)
                    probe_k30 = probe_pose(pre.points, reg.template_point_B, params=PREVIOUS_PROBE)
                    al = surface_metrics(pre.points, np.asarray(truth["surface_points_B"]))
                    m.update(cpu_s=cpu, wall_s=wall, n_points=len(pre.points), converged=bool(reg.converged),
                             surface_normal_deg=_angle_deg(pca_normal(nb, n_true), n_true),
                             probe_normal_deg=_angle_deg(probe.normal, n_true),
                             probe_normal_k30_deg=_angle_deg(probe_k30.normal, n_true),
                             e_par_m=float(tangential_error(probe.point_m, probe.normal, pmi)),
                             aligned={k2: al[k2] for k2 in ("f_icp", "e_icp_m", "c_l", "e_rmse_m", "e95_m")})
                    row[key] = m
                out.append(row)
                r, a = row["raw"], row["preprocessed"]
                print(f"  surface {label:18s} {name:16s} s{500 + k}: chest rmse/e95/cover raw {r['e_rmse_m'] * 1e3:.2f}/"
                      f"{r['e95_m'] * 1e3:.2f}/{r['coverage'] * 100:.1f}%  preprocessed {a['e_rmse_m'] * 1e3:.2f}/"
                      f"{a['e95_m'] * 1e3:.2f}/{a['coverage'] * 100:.1f}%  probe normal {a['probe_normal_k30_deg']:.1f} "
                      f"(k 30) -> {a['probe_normal_deg']:.1f} deg  e_par {a['e_par_m'] * 1e3:.1f} mm  cpu {a['cpu_s']:.2f} s",
                      file=sys.stderr, flush=True)
    return out


def print_surface_table(surf, sensor="doc"):
    """Table II: one block per configuration, mean (and worst) over its 10 captures."""
    mm = 1e3
    keys = [k for k, _ in SURFACE_VARIANTS]
    print(f"\nTable II, chest region, unaligned (sensor model: {sensor}; mean over 10 captures, worst in brackets; "
          f"targets: rmse <= 1.5 mm, e95 <= 3.0 mm, coverage >= 95 % of raw, preprocessing <= 0.6 s)")
    print(f"{'configuration':20s}{'cloud':14s}{'rmse mm':>14s}{'e95 mm':>14s}{'cover 5mm':>10s}{'/ raw':>8s}"
          f"{'cpu s':>7s}{'wall s':>7s}{'e_par mm':>9s}{'n@PMI':>7s}{'probe n k30 -> 20mm':>21s}")
    for label, _, _ in SURFACE_CONFIGS:
        rows = [r for r in surf if r["config"] == label]
        for key in ["raw"] + keys:
            v = [r[key] for r in rows]
            ratio = np.array([x["coverage"] / r["raw"]["coverage"] for x, r in zip(v, rows)])
            cells = (f"{np.mean([x['e_rmse_m'] for x in v]) * mm:6.2f} ({np.max([x['e_rmse_m'] for x in v]) * mm:5.2f})"
                     f"{np.mean([x['e95_m'] for x in v]) * mm:7.2f} ({np.max([x['e95_m'] for x in v]) * mm:5.2f})"
                     f"{np.mean([x['coverage'] for x in v]) * 100:9.1f}%{np.min(ratio) * 100:7.1f}%")
            if key != "raw":
                ok = [x for x in v if x["converged"]]
                cells += (f"{np.median([x['cpu_s'] for x in v]):7.2f}{np.median([x['wall_s'] for x in v]):7.2f}"
                          f"{np.mean([x['e_par_m'] for x in v]) * mm:9.1f}{np.median([x['surface_normal_deg'] for x in v]):6.1f}°"
                          f"{np.median([x['probe_normal_k30_deg'] for x in ok]):12.1f}° -> {np.median([x['probe_normal_deg'] for x in ok]):4.1f}°")
            print(f"{label:20s}{key:14s}{cells}")
    print("(/ raw: the worst capture's coverage ratio; cpu/wall: median preprocessing time; e_par: mean tangential "
          "error of 'ours'; n@PMI: median angle of the PCA normal of the 30 preprocessed points nearest the true PMI "
          "to the true normal; probe n: median over converged captures of the estimate's n_S to the true normal at "
          "the PMI, with the paper's 30 neighbours and with the present 20 mm disc)")
    print("\nThe same clouds under other definitions (mean): rmse of the whole cloud to the 3 mm truth points "
          "(what this table reported before), coverage of the chest's mesh vertices")
    for label, _, _ in SURFACE_CONFIGS:
        rows = [r for r in surf if r["config"] == label]
        print(f"{label:20s}" + "".join(
            f"{key} {np.mean([r[key]['points3mm_rmse_m'] for r in rows]) * mm:.2f} mm, "
            f"{np.mean([r[key]['vertex_coverage'] for r in rows]) * 100:.1f} %   " for key in ["raw"] + keys))
    print("\nTable II as the paper measures it (FGR + ICP aligned to the truth points), mean ± SD over 10 captures")
    akeys = ("f_icp", "e_icp_m", "c_l", "e_rmse_m", "e95_m")
    scale = {"f_icp": 1.0, "e_icp_m": mm, "c_l": 100.0, "e_rmse_m": mm, "e95_m": mm}
    print(f"{'configuration':34s}" + "".join(f"{k:>14s}" for k in ("f_icp", "e_icp mm", "c_l %", "e_rmse mm", "e95 mm")))
    for label, _, _ in SURFACE_CONFIGS:
        for key in keys:
            v = [r[key]["aligned"] for r in surf if r["config"] == label]
            print(f"{label + ', ' + key:34s}" + "".join(
                f"{np.mean([x[k] for x in v]) * scale[k]:8.3f}±{np.std([x[k] for x in v], ddof=1) * scale[k]:5.3f}" for k in akeys))
    print(f"{'the paper (real C1, N = 10)':34s}" + "".join(f"{PAPER_TABLE_II[k] * scale[k]:14.3f}" for k in akeys))


def run_surface(phantoms, templates, args):
    male = next((p for p in ("male_muscular", "male_stocky") if p in phantoms), phantoms[0])
    female = next((p for p in ("female_muscular", "female_leaning_slim") if p in phantoms), phantoms[-1])
    surf = surface_table([male, female], templates, sensor=args.surface_sensor)
    print_surface_table(surf, args.surface_sensor)
    return surf


def _ours_params(items: list[str]) -> OursParams:
    """OursParams with FIELD=VALUE overrides (floats, ints or tuples of floats as the field is)."""
    known = {f.name for f in fields(OursParams)}
    over = {}
    for item in items:
        name, _, value = item.partition("=")
        if name not in known or not value:
            raise SystemExit(f"--ours-set: not FIELD=VALUE with an OursParams field: {item!r}")
        kind = type(getattr(OursParams(), name))
        over[name] = tuple(float(v) for v in value.split(",")) if kind is tuple else kind(value)
    return replace(OursParams(), **over)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=None, dest="trials_given",
                    help="trials per subject (default 3; 8 with --population)")
    ap.add_argument("--out", default="benchmarks/out/accuracy")
    ap.add_argument("--phantoms", default="")
    ap.add_argument("--methods", default="paper,ours",
                    help="comma-separated: paper, ours (multi-atlas + shape model, leave-one-out), multiatlas "
                         "(ours without the shape model), template "
                         "(patient-frame template fit), atlas (template fit, then atlases from it; leave-one-out)")
    ap.add_argument("--no-surface", action="store_true")
    ap.add_argument("--surface-only", action="store_true", help="only Table II (no trials)")
    ap.add_argument("--surface-sensor", choices=("doc", "harsh"), default="doc",
                    help="Table II's sensor model: rplidar-c1.md's, or a harsher one (see sensor_model)")
    ap.add_argument("--surface-method", choices=("quadrics", "poisson"), default="poisson",
                    help="the trials' preprocessing surface (default: the estimate's, core.estimate.ESTIMATE_PREPROCESS)")
    ap.add_argument("--trial-set", type=int, default=0,
                    help="0: the trials the settings were chosen on; N > 0: fresh seeds, placements and noise")
    ap.add_argument("--population", choices=FAMILIES, default=None,
                    help="the widened-population protocol on this family (benchmarks/population_trials.py)")
    ap.add_argument("--subjects", default="", help="--population: only these subject indices (comma-separated)")
    ap.add_argument("--posture-families", default="", help="--population: only these posture families")
    ap.add_argument("--exclude-posture-families", default="", help="--population: leave these posture families out")
    ap.add_argument("--ours-set", action="append", default=[], metavar="FIELD=VALUE",
                    help="--population: an OursParams field for 'ours' (repeatable), e.g. "
                         "locate_cost_weight_m=0 for the score-only located chest")
    args = ap.parse_args(argv)
    args.trials = 3 if args.trials_given is None else args.trials_given
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.population:
        from population_trials import _families, run_population

        families = _families(args.posture_families, args.exclude_posture_families)
        subjects = [int(x) for x in args.subjects.split(",")] if args.subjects else None
        templates = {k: load_template(k) for k in ("male", "female")}
        run_population(args.population, 8 if args.trials_given is None else args.trials, args.methods.split(","),
                       templates, out, families, subjects, ours=_ours_params(args.ours_set))
        print(f"\n-> {out}/population_{args.population}*.csv|json, TRIALS_{args.population}_*.csv", file=sys.stderr)
        return 0
    phantoms = [p for p in (args.phantoms.split(",") if args.phantoms else list_phantoms())
                if not load_phantom(p).is_template_source]
    methods = args.methods.split(",")
    templates = {k: load_template(k) for k in ("male", "female")}
    if args.surface_only:
        surf = run_surface(phantoms, templates, args)
        (out / "surface.json").write_text(json.dumps(to_jsonable({"surface": surf}), indent=1))
        print(f"\n-> {out}/surface.json", file=sys.stderr)
        return 0
    print(f"{len(phantoms)} phantoms x {args.trials} trials, methods {methods}", file=sys.stderr)
    rows, log = run_trials(phantoms, args.trials, methods, templates, args.trial_set,
                           PreprocessParams(surface_method=args.surface_method))
    summary = {}
    for m in methods:
        with open(out / f"TRIALS_{m}.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=COLS)
            w.writeheader()
            w.writerows(rows[m])
        rep = trials_report(rows[m])
        lm = [r for r in log if r["method"] == m]
        summary[m] = {"report": rep, "success_rate": float(np.mean([r["converged"] for r in lm])),
                      "median_registration_s": float(np.median([r["registration_s"] for r in lm])),
                      "median_preprocess_s": float(np.median([r["preprocess_s"] for r in lm]))}
    # the table
    print()
    print(f"{'subject':22s}" + "".join(f"{m + ' e∥ [mm]':>22s}" for m in methods))
    for name in phantoms:
        cells = []
        for m in methods:
            v = summary[m]["report"]["per_subject"][name]
            cells.append(f"{v['mean_m'] * 1e3:7.1f} ± {v['sd_m'] * 1e3:4.1f} (max {v['max_m'] * 1e3:5.1f})")
        print(f"{name:22s}" + "".join(f"{c:>22s}" for c in cells))
    for label, fn in (("overall mean", lambda r: r["overall"]["mean_m"] * 1e3),
                      ("worst trial", lambda r: r["overall"]["max_m"] * 1e3),
                      ("within-subject SD", lambda r: r["within_subject_sd_m"] * 1e3)):
        print(f"{label:22s}" + "".join(f"{fn(summary[m]['report']):19.1f} mm" for m in methods))
    print(f"{'ICC(1,1)':22s}" + "".join(f"{summary[m]['report']['icc']:22.3f}" for m in methods))
    print(f"{'converged':22s}" + "".join(f"{summary[m]['success_rate'] * 100:21.0f}%" for m in methods))
    print(f"{'median registration':22s}" + "".join(f"{summary[m]['median_registration_s']:21.2f}s" for m in methods))
    print(f"{'median preprocess':22s}" + "".join(f"{summary[m]['median_preprocess_s']:21.2f}s" for m in methods))
    surf = [] if args.no_surface else run_surface(phantoms, templates, args)
    (out / "accuracy.json").write_text(json.dumps(to_jsonable({"summary": summary, "log": log, "surface": surf}),
                                                  indent=1))
    print(f"\n-> {out}/TRIALS_*.csv, accuracy.json", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
