"""The widened-population protocol of benchmarks/accuracy.py (`--population FAMILY`).

Subjects are the bodies of one population family (devices/sim/population.py: tune-00 ...,
never atlases or shape-model members); each gets K trials drawn by devices/sim/trials.py
from that family's own seed stream (a new posture, placement, build, breathing and
operator-aimed sweeps each trial). Trial (s, k) belongs to posture family
POSTURE_FAMILIES[(s + k) % 4], so `--posture-families` / `--exclude-posture-families` only
filter trials (`mixed_neck` is the one to hold out of tuning). Every method runs on the same
capture of each trial, preprocessed once. Per trial and method the records keep e_∥, whether
it converged, the body, the posture family and the whole spec; the table gives per posture
family the mean, worst, within-subject SD and converged share, then the worst trials.

After the table comes the reliability report of the predicted error (benchmarks/confidence.py;
`population_FAMILY_reliability.png` beside the CSVs).

Only the `tune` family is for looking at while developing; `validate` and the test families
are kept unseen until the method is frozen (issue 10). `test` has been looked at (run once,
2026-12-25 a.m.); `test2` (bodies and trial seeds of its own) was run once with the method
below frozen. `test3` (seed 6060, trial seeds 76_006; made 2026-12-25 evening, never run: no
figure of any method on it exists) is the next held-out family: run it once, with the method
to report frozen, `--methods ours,paper`. A new method after that needs a new held-out family (add it to FAMILY_SEEDS in
tools/phantoms/population.py, FAMILIES, TRIAL_SEEDS; `tools/make_population.py --family F`).
A trial whose body cannot take its posture (no forearm rest on the abdomen clears the PMI in 30
draws) is left out and listed (test2: 4 of 80, all of test2-00's abdomen trials).

Figures, 2026-12-25 p.m., 'ours' as above but the located chest chosen by surface score + 0.02 m
x the stiff fit's cost and each start dropped onto the scan (bound 10.5 mm from tune + validate);
`--methods ours` (test2: `ours,paper`, and 13cc59e's 'ours' run from a checkout of that commit):
  tune      ours 10.5 / 79 mm, 2 of 80 > 20 mm, 52 % converged, converged worst 15.6 mm
  validate  ours 20.1 / 128 mm, 13 of 80 > 20 mm, 45 % converged, converged worst 16.9 mm
  test2 (held out; the figure to report), 76 trials:
    ours   sides 26.2 / 161 mm, 25 % converged; abducted 16.5 / 105, 65 %; abdomen 17.5 / 65,
           67 %; mixed_neck 15.2 / 75, 67 %; all 19.0 / 161 mm (median 11.5), within-subject SD
           25.7 mm, 55 % converged (42 of 76), converged mean 12.1 mm, 3 converged > 20 mm
           (24.2, 25.8, 65.4 mm; the worst slid 65 mm headward on the shortest body, 1.38 m)
    13cc59e's ours  all 24.6 / 204 mm, 22 % converged, converged mean 15.1, 2 converged > 20 mm
    paper  all 29.2 / 217 mm, 66 % converged, 25 converged > 20 mm; better than 'ours' on
           `sides` (22.2 / 81 mm) and by worst on `mixed_neck` (68 vs 75 mm)
  (docs/reliability_test2_family.png).

Figures, 2026-12-25 a.m., 'ours' = the chest shape model of its own 80-body family (prior weight 40),
its confidence constants from tune (+ validate for the bound: benchmarks/confidence.py);
10 bodies x 8 trials a family, `--methods ours,paper`; mean / worst e_∥ over all trials:
  tune      ours 13.5 / 104 and 16.3 / 80 mm (two halves of 40), 9 of 80 > 20 mm;
            paper 56.3 / 215 and 45.9 / 213 mm
  validate  ours 24.8 / 107 and 27.7 / 196 mm, 18 of 80 > 20 mm (most slid 7-9 cm along the
            head axis); paper 34.1 / 165 and 36.3 / 219 mm
  test (held out, run once with everything frozen; the figure to report):
    ours   sides 30.0 / 94 mm, 20 % converged; abducted 18.6 / 80, 35 %; abdomen 33.5 / 131, 20 %;
           mixed_neck 18.7 / 90, 10 %; all 25.2 / 131 mm, within-subject SD 28.8 mm,
           21 % converged (17 of 80), converged mean 11.8 mm, 1 converged > 20 mm (53.7 mm)
    paper  all 55.0 / 260 mm, 65 % converged, 27 converged > 20 mm (worst 183 mm)
  'ours' is better than 'paper' on every posture family by mean and by worst, and far short of
  issue 10's targets: a fifth converged, one broken promise; the failures are confident
  placements 7-13 cm off along the head axis (docs/reliability_test_family.png).
Earlier (2026-12-20, the atlas-based 'ours' of main 3b269b2, tune): ours 35.6 / 162 mm, 26 %
converged, 8 of 21 converged > 20 mm; multiatlas 36.2 / 156; paper 52.1 / 215.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from echogui.core.estimate import ESTIMATE_PREPROCESS, pose_confidence
from echogui.core.evaluation import tangential_error, trials_report
from echogui.core.io import to_jsonable
from echogui.core.phantoms import list_phantoms
from echogui.core.preprocessing import preprocess
from echogui.core.probe_pose import probe_pose
from echogui.core.reconstruction import reconstruct
from echogui.core.registration import RegistrationParams, register
from echogui.core.registration.params import OursParams
from echogui.devices.sim.capture import simulate_sweeps
from echogui.devices.sim.patient import PatientError
from echogui.devices.sim.population import family_bodies
from echogui.devices.sim.trials import POSTURE_FAMILIES, draw_trial, posture_family_of

COLS = ("subject", "trial", "probe_x_m", "probe_y_m", "probe_z_m", "normal_x", "normal_y", "normal_z",
        "marker_x_m", "marker_y_m", "marker_z_m")
FLAT = ("family", "body", "sex", "subject_index", "trial", "posture_family", "method", "e_par_m", "converged",
        "reason", "template", "scale", "fitness", "uncertainty_m", "err_lateral_m", "err_head_m", "err_anterior_m",
        "left_hand", "left_abduction_deg", "left_elbow_flexion_deg", "right_hand", "right_abduction_deg",
        "right_elbow_flexion_deg", "neck_flexion_deg", "shift_across_m", "shift_along_m", "yaw_deg", "sink_m",
        "n_bumps", "breathing_amplitude_m", "breathing_rate_bpm", "pmi_breathing_amplitude_m", "sweep_speed_m_s",
        "sweep_clearance_m", "sweep_tilt0_deg", "sweep_tilt1_deg", "sweep_lateral0_m", "sweep_lateral1_m",
        "seed", "n_raw", "simulate_s", "preprocess_s", "registration_s")


def _families(only: str, exclude: str) -> list[str]:
    keep = [f for f in (only.split(",") if only else POSTURE_FAMILIES)]
    bad = [f for f in keep + (exclude.split(",") if exclude else []) if f not in POSTURE_FAMILIES]
    if bad:
        raise SystemExit(f"unknown posture family {', '.join(bad)} (known: {', '.join(POSTURE_FAMILIES)})")
    return [f for f in keep if f not in (exclude.split(",") if exclude else [])]


def _flat(rec: dict) -> dict:
    spec, sweep, applied = rec["patient_spec"], rec["sweep_spec"], rec["posture_applied"]
    pl, br = spec["placement"], spec["breathing"]
    arm = {s: applied.get(s, {}) for s in ("left", "right")}
    out = {k: rec.get(k) for k in FLAT}
    out.update({
        "err_lateral_m": rec["error_patient_frame_m"]["lateral"], "err_head_m": rec["error_patient_frame_m"]["head"],
        "err_anterior_m": rec["error_patient_frame_m"]["anterior"],
        "neck_flexion_deg": spec["posture"]["neck_flexion_deg"], "shift_across_m": applied["shift_applied_m"][0],
        "shift_along_m": applied["shift_applied_m"][1], "yaw_deg": pl["yaw_deg"], "sink_m": pl["sink_m"],
        "n_bumps": len(spec["build"]["bumps"]), "breathing_amplitude_m": br["amplitude_m"],
        "breathing_rate_bpm": br["rate_bpm"], "sweep_speed_m_s": sweep["speed_m_s"],
        "sweep_clearance_m": sweep["clearance_m"], "sweep_tilt0_deg": sweep["tilts_deg"][0],
        "sweep_tilt1_deg": sweep["tilts_deg"][1], "sweep_lateral0_m": sweep["lateral_offsets_m"][0],
        "sweep_lateral1_m": sweep["lateral_offsets_m"][1],
    })
    for s in ("left", "right"):
        out[f"{s}_hand"] = arm[s].get("hand")
        out[f"{s}_abduction_deg"] = arm[s].get("abduction_deg")
        out[f"{s}_elbow_flexion_deg"] = arm[s].get("elbow_flexion_deg")
    return out


def run_population(family: str, n_trials: int, methods: list[str], templates: dict, out: Path,
                   posture_families: list[str], subjects: list[int] | None = None,
                   ours: OursParams | None = None) -> list[dict]:
    bodies = family_bodies(family)
    shipped = set(list_phantoms())
    subjects = list(range(len(bodies))) if subjects is None else subjects
    records, undrawable = [], []
    for s in subjects:
        for k in range(n_trials):
            if posture_family_of(s, k) not in posture_families:
                continue
            t0 = time.perf_counter()
            try:
                tr = draw_trial(family, s, k)
            except PatientError as exc:
                # a body this posture cannot be drawn on (e.g. no forearm rest on its abdomen
                # clears the PMI): left out, said, and counted in the table's heading
                undrawable.append(f"{family}:{s}:{k}")
                print(f"  trial left out: {exc}", file=sys.stderr, flush=True)
                continue
            arr, truth = simulate_sweeps(tr.sim_options())
            raw = np.asarray(reconstruct(arr, np.asarray(truth["T_C_L"])).points)
            t_sim = time.perf_counter() - t0
            gt = np.asarray(truth["pmi_B"])
            t0 = time.perf_counter()
            pre = preprocess(raw, ESTIMATE_PREPROCESS)
            t_pre = time.perf_counter() - t0
            body = tr.patient_spec.body
            for m in methods:
                t0 = time.perf_counter()
                # a shipped body is never its own atlas (leave-one-out, as the shipped benchmark);
                # population bodies are in no atlas and no shape model
                exclude = (body,) if body in shipped and m in ("ours", "multiatlas", "atlas") else ()
                reg_params = RegistrationParams(method=m, atlas_exclude=exclude, ours=ours or OursParams())
                reg = register(pre.points, pre.normals, "auto", reg_params,
                               templates=templates, bed_plane=pre.bed_plane)
                pp = probe_pose(pre.points, reg.template_point_B)
                # the same decision as `echogui estimate` (core.estimate): the snap onto the scan counts
                unc, conv, reason = pose_confidence(reg, pp, reg_params.ours.converged_max_m)
                t_reg = time.perf_counter() - t0
                e = float(tangential_error(pp.point_m, pp.normal, gt))
                v = np.asarray(truth["patient_T_B"])[:3, :3].T @ (pp.point_m - gt)
                cands = {c: {"fitness": d.get("fitness"), "selection_cost_m": d.get("selection_cost_m")}
                         for c, d in reg.info.get("candidates", {}).items()}
                rec = {"family": family, "body": body, "sex": truth["sex"], "subject_index": s, "trial": k,
                       "posture_family": tr.posture_family, "method": m, "e_par_m": e, "converged": bool(conv),
                       "reason": reason, "template": reg.template, "scale": reg.scale, "fitness": reg.fitness,
                       "uncertainty_m": unc,
                       "evidence": _evidence(reg, pp), "probe_point_B": pp.point_m,
                       "probe_normal_B": pp.normal, "pmi_B": gt, "pmi_normal_B": truth["pmi_normal_B"],
                       "error_patient_frame_m": {"lateral": v[0], "head": v[1], "anterior": v[2]},
                       "seed": tr.seed, "attempts": tr.attempts, "patient_spec": tr.patient_spec.to_json(),
                       "sweep_spec": tr.sweep_spec.to_json(), "posture_applied": truth["posture_applied"],
                       "pmi_breathing_amplitude_m": truth["pmi_breathing_amplitude_m"],
                       "pmi_lateral_offset_m": truth["pmi_lateral_offset_m"], "n_raw": len(raw),
                       "simulate_s": t_sim, "preprocess_s": t_pre, "registration_s": t_reg, "candidates": cands}
                records.append(rec)
                print(f"  {body:12s} t{k} {tr.posture_family:10s} {m:10s} e∥ {e * 1e3:6.1f} mm "
                      f"{'ok ' if conv else 'NOT'} {reg.template:6s} u {(unc or float('nan')) * 1e3:5.1f} (lat {v[0] * 1e3:+6.1f} head {v[1] * 1e3:+6.1f} "
                      f"ant {v[2] * 1e3:+6.1f} mm)  sim {t_sim:.1f}s pre {t_pre:.1f}s reg {t_reg:.1f}s",
                      file=sys.stderr, flush=True)
    _write(records, family, methods, out)
    if undrawable:
        print(f"\n{len(undrawable)} trial(s) left out, no valid draw: {', '.join(undrawable)}")
    _table(records, methods, posture_families)
    # the predicted error against the observed one (benchmarks/confidence.py: the same report offline)
    from confidence import report

    report(records, ours or OursParams(), plot=out / f"population_{family}_reliability.png", title=f"{family} family")
    return records


def _evidence(reg, pp) -> dict:
    """What the confidence of 'ours' rests on, kept so its constants can be chosen offline
    (on the tune family only): every placement's score and point, the normal, p_S."""
    i = reg.info
    if "start_scores_m" not in i:
        return {}
    return {"scores_m": i["scores_m"], "fit_points_B": i["fit_points_B"], "start_scores_m": i["start_scores_m"],
            "start_points_B": i["start_points_B"], "point_B": reg.template_point_B, "probe_point_B": pp.point_m,
            "normal_B": pp.normal, "skin_normal_B": i.get("evidence", {}).get("normal_B"),
            **{k: v for k, v in i.get("evidence", {}).items() if k not in ("why", "normal_B")}}


def _write(records: list[dict], family: str, methods: list[str], out: Path) -> None:
    for m in methods:
        with open(out / f"TRIALS_{family}_{m}.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=COLS)
            w.writeheader()
            for r in records:
                if r["method"] == m:
                    w.writerow(dict(zip(COLS, [r["body"], f"{r['trial'] + 1}", *r["probe_point_B"],
                                               *r["probe_normal_B"], *r["pmi_B"]])))
    with open(out / f"population_{family}_trials.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FLAT)
        w.writeheader()
        w.writerows(_flat(r) for r in records)
    (out / f"population_{family}.json").write_text(json.dumps(to_jsonable({"family": family, "trials": records}),
                                                              indent=1))


def _stats(recs: list[dict]) -> dict:
    e = np.array([r["e_par_m"] for r in recs])
    # within-subject SD: sqrt of the within-subject mean square of a one-way ANOVA
    rows = [{"subject": r["body"], "trial": str(r["trial"]), **dict(zip(COLS[2:], [*r["probe_point_B"],
                                                                                   *r["probe_normal_B"], *r["pmi_B"]]))}
            for r in recs]
    sd = trials_report(rows)["within_subject_sd_m"] if len(rows) > 1 else float("nan")
    conv = np.array([r["converged"] for r in recs])
    ec = e[conv]
    return {"n": len(e), "mean_m": float(e.mean()), "worst_m": float(e.max()), "within_sd_m": sd,
            "converged": float(conv.mean()), "converged_mean_m": float(ec.mean()) if len(ec) else float("nan"),
            "converged_worst_m": float(ec.max()) if len(ec) else float("nan"),
            "converged_over_20mm": int((ec > 0.020).sum())}


def _table(records: list[dict], methods: list[str], posture_families: list[str]) -> None:
    print()
    print(f"{'method':12s}{'posture':12s}{'n':>4s}{'mean':>9s}{'worst':>9s}{'w-s SD':>9s}{'conv':>7s}"
          f"{'conv mean':>11s}{'conv worst':>12s}{'conv>20mm':>10s}")
    for m in methods:
        rm = [r for r in records if r["method"] == m]
        for pf in [*posture_families, "all"]:
            recs = rm if pf == "all" else [r for r in rm if r["posture_family"] == pf]
            if not recs:
                continue
            st = _stats(recs)
            print(f"{m:12s}{pf:12s}{st['n']:4d}{st['mean_m'] * 1e3:7.1f}mm{st['worst_m'] * 1e3:7.1f}mm"
                  f"{st['within_sd_m'] * 1e3:7.1f}mm{st['converged'] * 100:6.0f}%{st['converged_mean_m'] * 1e3:9.1f}mm"
                  f"{st['converged_worst_m'] * 1e3:10.1f}mm{st['converged_over_20mm']:10d}")
    print("\nworst trials:")
    for m in methods:
        rm = sorted((r for r in records if r["method"] == m), key=lambda r: -r["e_par_m"])[:5]
        for r in rm:
            a = r["posture_applied"]
            arms = " ".join(f"{s[0].upper()}:{a[s]['hand']}/{a[s]['abduction_deg']:.0f}°" for s in ("left", "right"))
            sh = a["shift_applied_m"]
            print(f"  {m:10s} {r['body']:12s} t{r['trial']} {r['posture_family']:10s} e∥ {r['e_par_m'] * 1e3:6.1f} mm "
                  f"{'ok ' if r['converged'] else 'NOT'} {r['template']:6s} {arms} neck {a['neck_flexion_deg']:.0f}° "
                  f"shift {sh[0] * 100:+.0f}/{sh[1] * 100:+.0f} cm yaw {r['patient_spec']['placement']['yaw_deg']:+.0f}° "
                  f"(lat {r['error_patient_frame_m']['lateral'] * 1e3:+.0f} head {r['error_patient_frame_m']['head'] * 1e3:+.0f} mm)")
