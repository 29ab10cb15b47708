"""Does the predicted error of 'ours' (POSE.json `uncertainty_m`) mean something? A reliability
report over the records of `benchmarks/accuracy.py --population FAMILY`.

    .venv/bin/python benchmarks/confidence.py OUT/population_tune.json [more.json ...]
        [--floor-mm 9] [--temperature-mm 0.3] [--bound-mm 13] [--plot reliability.png]

For every trial of method 'ours' the record keeps what the prediction rests on (every placement
the search scored, with its point; the located point; p_S; the normal), so the prediction is
recomputed here with `core.registration.ours.placement_uncertainty` and the snap of
`core.estimate.pose_confidence` for any constants, without re-running the trials. It prints:
- trials in five equal bins of predicted error: the mean prediction beside the observed RMS,
  median and worst e_∥ (a prediction that tracks the error has mean ≈ RMS in every bin);
- for bounds of 9-18 mm: the converged share, converged mean / worst, how many > 15 / 20 mm;
- leave one posture family out: the largest bound with no trial > 20 mm on the other three
  families, applied to the left-out one;
and draws predicted against observed (log-log) with the 20 mm promise and the bound.
`accuracy.py --population` prints the same report for its own trials.

The constants were chosen on the tune family, the bound then on tune + validate, never on
test (2026-12-25; 10 bodies x 8 trials a family, shape-fit prior weight 40):
  tune, floor 9 mm, temperature 0.3 mm: bins of mean prediction 9.7, 10.7, 13.0, 19.5, 32.4 mm
  had observed RMS 9.4, 9.2, 14.4, 22.7, 44.8 mm (medians 9.4, 7.5, 9.9, 9.5, 12.7: what is
  predicted is the tail; the median error is the model's own ~9 mm everywhere). Bound 13 mm:
  50 % converged, worst 15.5 mm (14 mm let a 31 mm one in). Temperature 0.4 mm about as good,
  0.5-4 mm worse; the floor (2-6 mm) only shifts the scale.
  validate, same constants: the method itself is worse there (mean e_∥ 24.8 / 27.7 mm on the
  two halves against 13.5 / 16.3 on tune; 18 of 80 > 20 mm, most of them slid 7-9 cm along
  the head axis, several female bodies given the male side of the model) and at 13 mm two
  converged trials were 79 and 70 mm off: one clear placement, nothing else near its score,
  and wrong (validate-01, a male body the model misplaces in 4 of 8 trials). Ambiguity cannot
  see that kind of failure.
  tune + validate (160 trials): bound 11 mm the largest with none > 20 mm: 34 % converged,
  mean 8.6 mm, worst 17.0 mm; 12 mm lets the 79 mm one in. Leave one posture family out on
  these 160: bounds 11.5-12.5 mm, 0 > 20 mm on three held-out families, 1 on 'sides'.
  Tried and dropped: the fit's Gauss-Newton covariance of the PMI (1.1-1.4 mm on every trial,
  right or 10 cm off), thresholds on score gaps (no better than the smooth weighting).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from echogui.core.evaluation import tangential_error
from echogui.core.registration.ours import placement_uncertainty
from echogui.core.registration.params import OursParams

BOUNDS_MM = (9, 10, 11, 12, 13, 14, 15, 16, 18)  # with the bound in use added


def predicted(rec: dict, op: OursParams) -> float:
    """The predicted error (m) of one 'ours' record under the constants of `op` (inf: no fit)."""
    ev = rec.get("evidence") or {}
    if not ev:
        return float("inf")
    alts = [(s, np.asarray(p)) for s, p in zip(ev["scores_m"], ev["fit_points_B"])]
    alts += [(s, np.asarray(p)) for s, p in zip(ev["start_scores_m"], ev["start_points_B"])]
    # the along-skin direction the method used (the trunk's anterior axis); records made before
    # it was kept have only p_S's normal, a few tenths of a millimetre off
    axis = ev.get("skin_normal_B", ev["normal_B"])
    u, _ = placement_uncertainty(np.asarray(ev["point_B"]), np.asarray(ev["fit_points_B"][0]), ev["scores_m"][0],
                                 alts, np.asarray(axis), op)
    return float(np.hypot(u, tangential_error(ev["probe_point_B"], ev["normal_B"], ev["point_B"])))


def report(records: list[dict], op: OursParams = OursParams(), plot: Path | None = None, title: str = "") -> dict:
    """Print the reliability report of the 'ours' records; returns its figures."""
    recs = [r for r in records if r["method"] == "ours"]
    if not recs:
        return {}
    e = np.array([r["e_par_m"] for r in recs]) * 1e3
    u = np.array([predicted(r, op) for r in recs]) * 1e3
    fam = np.array([r["posture_family"] for r in recs])
    out = {"n": len(e), "bins": [], "bounds": [], "lopo": {}}
    print(f"\nreliability of the predicted error ('ours', {len(e)} trials; floor {op.floor_m * 1e3:.1f} mm, "
          f"temperature {op.score_temperature_m * 1e3:.2f} mm, bound {op.converged_max_m * 1e3:.1f} mm)")
    print(f"{'predicted':>18s}{'n':>4s}{'mean pred':>11s}{'obs RMS':>9s}{'median':>8s}{'worst':>8s}")
    order = np.argsort(u, kind="stable")
    for chunk in np.array_split(order, min(5, len(order))):
        if not len(chunk):
            continue
        uc, ec = u[chunk], e[chunk]
        b = {"lo_mm": float(uc.min()), "hi_mm": float(uc.max()), "n": len(chunk), "mean_pred_mm": float(uc.mean()),
             "rms_mm": float(np.sqrt(np.mean(ec ** 2))), "median_mm": float(np.median(ec)), "worst_mm": float(ec.max())}
        out["bins"].append(b)
        print(f"{b['lo_mm']:7.1f}-{b['hi_mm']:6.1f} mm{b['n']:4d}{b['mean_pred_mm']:9.1f}mm{b['rms_mm']:7.1f}mm"
              f"{b['median_mm']:6.1f}mm{b['worst_mm']:6.1f}mm")
    print(f"{'bound':>8s}{'conv':>7s}{'mean':>9s}{'worst':>9s}{'>15mm':>7s}{'>20mm':>7s}")
    for bound in sorted(set(BOUNDS_MM) | {round(op.converged_max_m * 1e3, 1)}):
        c = u <= bound
        row = {"bound_mm": bound, "converged": float(c.mean()), "mean_mm": float(e[c].mean()) if c.any() else None,
               "worst_mm": float(e[c].max()) if c.any() else None, "over_15": int((e[c] > 15).sum()),
               "over_20": int((e[c] > 20).sum())}
        out["bounds"].append(row)
        mark = "  <- the bound in use" if abs(bound - op.converged_max_m * 1e3) < 1e-6 else ""
        print(f"{bound:6g}mm{row['converged'] * 100:6.0f}%" + (f"{row['mean_mm']:7.1f}mm{row['worst_mm']:7.1f}mm"
              if c.any() else f"{'-':>9s}{'-':>9s}") + f"{row['over_15']:7d}{row['over_20']:7d}{mark}")
    families = sorted(set(fam))
    if len(families) > 1:
        print("leave one posture family out (bound: the largest with none > 20 mm on the others, 0.5 mm steps)")
        for f in families:
            rest, held = fam != f, fam == f
            bad = u[rest][e[rest] > 20]
            cands = np.arange(5.0, 40.0, 0.5)
            ok = [b for b in cands if not (bad <= b).any()]
            bound = float(max(ok)) if ok else 5.0
            c = held & (u <= bound)
            lo = {"bound_mm": bound, "n": int(held.sum()), "converged": float(c.sum() / held.sum()),
                  "worst_mm": float(e[c].max()) if c.any() else None, "over_20": int((e[c] > 20).sum())}
            out["lopo"][f] = lo
            print(f"  {f:10s} bound {bound:5.1f} mm: {lo['converged'] * 100:3.0f}% of {lo['n']} converged, "
                  + (f"worst {lo['worst_mm']:.1f} mm, {lo['over_20']} > 20 mm" if c.any() else "none converged"))
    if plot is not None:
        _plot(u, e, fam, op, plot, title)
        print(f"reliability plot: {plot}")
    return out


def _plot(u, e, fam, op, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5), dpi=120)
    for f in sorted(set(fam)):
        m = fam == f
        ax.scatter(np.minimum(u[m], 200), e[m], s=16, label=f)
    lim = (3, 200)
    ax.plot(lim, lim, "k:", lw=1, label="observed = predicted")
    ax.axhline(20, color="#e03131", lw=1, label="20 mm (the promise)")
    ax.axvline(op.converged_max_m * 1e3, color="#1c7ed6", lw=1, ls="--", label="converged bound")
    ax.set(xscale="log", yscale="log", xlim=lim, ylim=(0.5, 300), xlabel="predicted error uncertainty_m (mm)",
           ylabel="observed e_∥ (mm)", title=title or "reliability of the predicted error")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("records", nargs="+", type=Path, help="population_FAMILY.json files of accuracy.py --population")
    d = OursParams()
    ap.add_argument("--floor-mm", type=float, default=d.floor_m * 1e3)
    ap.add_argument("--temperature-mm", type=float, default=d.score_temperature_m * 1e3)
    ap.add_argument("--bound-mm", type=float, default=d.converged_max_m * 1e3)
    ap.add_argument("--plot", type=Path, default=None)
    args = ap.parse_args(argv)
    records = []
    for p in args.records:
        try:
            records += json.loads(p.read_text())["trials"]
        except (OSError, ValueError, KeyError) as exc:
            print(f"confidence: cannot read {p}: {exc}", file=sys.stderr)
            return 2
    op = replace(d, floor_m=args.floor_mm / 1e3, score_temperature_m=args.temperature_mm / 1e3,
                 converged_max_m=args.bound_mm / 1e3)
    report(records, op, args.plot, ", ".join(sorted({r["family"] for r in records})))
    return 0


if __name__ == "__main__":
    sys.exit(main())
