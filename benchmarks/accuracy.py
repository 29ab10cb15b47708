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
from dataclasses import replace
from pathlib import Path

import numpy as np

from echogui.core.evaluation import surface_metrics, tangential_error, trials_report
from echogui.core.io import to_jsonable
from echogui.core.phantoms import list_phantoms, load_phantom, load_template
from echogui.core.preprocessing import PreprocessParams, preprocess
from echogui.core.probe_pose import probe_pose
from echogui.core.reconstruction import reconstruct
from echogui.core.registration import RegistrationParams, register
from echogui.devices.sim.capture import SimOptions, simulate_sweeps

COLS = ("subject", "trial", "probe_x_m", "probe_y_m", "probe_z_m", "normal_x", "normal_y", "normal_z",
        "marker_x_m", "marker_y_m", "marker_z_m")


def capture(name, seed, shift, yaw, clearance, tilts=(12.0, -12.0)):
    arr, truth = simulate_sweeps(SimOptions(phantom=name, seed=seed, patient_shift_m=tuple(shift),
                                            patient_yaw_deg=float(yaw), clearance_m=float(clearance),
                                            tilts_deg=tilts))
    raw = reconstruct(arr, np.asarray(truth["T_C_L"]))
    return np.asarray(raw.points), truth


def run_trials(phantoms, n_trials, methods, templates, trial_set=0):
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
            pre = preprocess(raw, PreprocessParams())
            t_pre = time.perf_counter() - t0
            for m in methods:
                t0 = time.perf_counter()
                # 'ours', 'multiatlas' and 'atlas' use every phantom as an atlas: leave-one-out,
                # never the subject's own body (the templates come from the *_average bodies,
                # never tested)
                rp = RegistrationParams(method=m, atlas_exclude=(name,) if m in ("ours", "multiatlas", "atlas") else ())
                reg = register(pre.points, pre.normals, "auto", rp, templates=templates)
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


def surface_table(names, n_configs=5):
    out = []
    configs = [(0.10, (12.0, -12.0)), (0.20, (12.0, -12.0)), (0.30, (12.0, -12.0)),
               (0.15, (20.0, -5.0)), (0.25, (5.0, -20.0))][:n_configs]
    for name in names:
        for k, (clearance, tilts) in enumerate(configs):
            raw, truth = capture(name, seed=500 + k, shift=(0, 0), yaw=0.0, clearance=clearance, tilts=tilts)
            pre = preprocess(raw)
            m = surface_metrics(pre.points, np.asarray(truth["surface_points_B"]))
            out.append({"phantom": name, "clearance_m": clearance, "tilts_deg": tilts, **m})
            print(f"  surface {name:20s} clearance {clearance:.2f} tilts {tilts}: f_icp {m['f_icp']:.3f} "
                  f"e_icp {m['e_icp_m'] * 1e3:.2f} c_l {m['c_l'] * 100:.1f}% e_rmse {m['e_rmse_m'] * 1e3:.2f} "
                  f"e95 {m['e95_m'] * 1e3:.2f} | unaligned e_rmse {m['unaligned']['e_rmse_m'] * 1e3:.2f} "
                  f"e95 {m['unaligned']['e95_m'] * 1e3:.2f} mm", file=sys.stderr, flush=True)
    return out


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
    ap.add_argument("--trial-set", type=int, default=0,
                    help="0: the trials the settings were chosen on; N > 0: fresh seeds, placements and noise")
    ap.add_argument("--population", choices=("tune", "validate", "test"), default=None,
                    help="the widened-population protocol on this family (benchmarks/population_trials.py)")
    ap.add_argument("--subjects", default="", help="--population: only these subject indices (comma-separated)")
    ap.add_argument("--posture-families", default="", help="--population: only these posture families")
    ap.add_argument("--exclude-posture-families", default="", help="--population: leave these posture families out")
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
                       templates, out, families, subjects)
        print(f"\n-> {out}/population_{args.population}*.csv|json, TRIALS_{args.population}_*.csv", file=sys.stderr)
        return 0
    phantoms = [p for p in (args.phantoms.split(",") if args.phantoms else list_phantoms())
                if not load_phantom(p).is_template_source]
    methods = args.methods.split(",")
    templates = {k: load_template(k) for k in ("male", "female")}
    print(f"{len(phantoms)} phantoms x {args.trials} trials, methods {methods}", file=sys.stderr)
    rows, log = run_trials(phantoms, args.trials, methods, templates, args.trial_set)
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
    surf = []
    if not args.no_surface:
        male = next((p for p in ("male_muscular", "male_stocky") if p in phantoms), phantoms[0])
        female = next((p for p in ("female_muscular", "female_leaning_slim") if p in phantoms), phantoms[-1])
        surf = surface_table([male, female])
        print()
        print(f"{'phantom':20s}{'f_icp':>12s}{'e_icp mm':>12s}{'c_l %':>12s}{'e_rmse mm':>12s}{'e95 mm':>12s}"
              f"{'unal. rmse':>12s}{'unal. e95':>12s}")
        for name in (male, female):
            r = [s for s in surf if s["phantom"] == name]
            f = lambda k, sc=1.0: f"{np.mean([x[k] for x in r]) * sc:6.2f}±{np.std([x[k] for x in r], ddof=1) * sc:4.2f}"  # noqa: E731
            g = lambda k: f"{np.mean([x['unaligned'][k] for x in r]) * 1e3:6.2f}±{np.std([x['unaligned'][k] for x in r], ddof=1) * 1e3:4.2f}"  # noqa: E731
            print(f"{name:20s}{f('f_icp'):>12s}{f('e_icp_m', 1e3):>12s}{f('c_l', 100):>12s}{f('e_rmse_m', 1e3):>12s}"
                  f"{f('e95_m', 1e3):>12s}{g('e_rmse_m'):>12s}{g('e95_m'):>12s}")
    for s in surf:
        s.pop("T_gt_cloud", None)
    (out / "accuracy.json").write_text(json.dumps(to_jsonable({"summary": summary, "log": log, "surface": surf}),
                                                  indent=1))
    print(f"\n-> {out}/TRIALS_*.csv, accuracy.json", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
