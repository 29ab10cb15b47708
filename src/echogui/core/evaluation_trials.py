"""Repeatability of the initial probe point over subjects and trials (III-B, Table III, Fig. 9).

e_∥ per trial by the contract's projection: the marker point projected onto the plane
through p_S with normal n_S, distance to p_S.

ICC form: **ICC(1,1)** — one-way random effects, absolute agreement, single measurement
(Shrout & Fleiss case 1; pingouin row 'ICC(1,1)'). The trials of different subjects are not
the same "raters": trial 2 of subject A has nothing in common with trial 2 of subject B
(new capture, new noise, new patient placement), so there is no column effect to model and
the two-way forms (A,1)/(C,1) would assume a structure that is not there. Single
measurement because the robot uses one estimate per examination, not the mean of three.
The other forms are reported as well, for comparison with other papers.

Within-subject SD: √(within-subject mean square) of a one-way ANOVA of e_∥ on subject,
i.e. the pooled SD of the trials about their subject's mean.
"""

from __future__ import annotations

import warnings

import csv
import io
from pathlib import Path

import numpy as np

from echogui.core.errors import InputError
from echogui.core.files import regular_file

COLUMNS = ("subject", "trial", "probe_x_m", "probe_y_m", "probe_z_m", "normal_x", "normal_y", "normal_z",
           "marker_x_m", "marker_y_m", "marker_z_m")


def tangential_error(p_S, n_S, marker) -> np.ndarray:
    """e_∥ = ‖(I − n nᵀ)(p_M − p_S)‖ for one or many rows (n normalised here)."""
    p_S = np.atleast_2d(np.asarray(p_S, float))
    n = np.atleast_2d(np.asarray(n_S, float))
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    d = np.atleast_2d(np.asarray(marker, float)) - p_S
    t = d - np.sum(d * n, axis=1, keepdims=True) * n
    e = np.linalg.norm(t, axis=1)
    return e if e.size > 1 else e.reshape(())


MAX_FIELD_CHARS = 200      # a subject or trial name; a number
MAX_TRIALS_BYTES = 64 << 20
MAX_COORD_M = 100.0        # probe points and markers are in the work cell, metres
# A cell starting with one of these is a formula to a spreadsheet (=cmd|' /C calc'!A0):
# written out with a leading apostrophe, the usual neutralisation.
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def read_trials_csv(path) -> list[dict]:
    """Rows of TRIALS.csv, checked: names printable and short, every number finite, points
    within MAX_COORD_M of the base, normals finite and not zero. InputError with the line."""
    path = regular_file(path, "trials file")
    if path.stat().st_size > MAX_TRIALS_BYTES:
        raise InputError(f"trials file is larger than {MAX_TRIALS_BYTES >> 20} MB", path)
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError("not a text CSV file (not UTF-8)", path) from None
    if "\x00" in text:
        raise InputError("not a text CSV file (it holds NUL bytes)", path)
    rows = []
    try:
        reader = csv.DictReader(io.StringIO(text, newline=""))
        header = reader.fieldnames or []
        missing = [c for c in COLUMNS if c not in header]
        if missing:
            raise InputError(f"TRIALS.csv lacks the column(s) {', '.join(missing)}", path)
        for k, r in enumerate(reader, start=2):
            rows.append(_trial_row(r, k, path))
    except csv.Error as exc:
        raise InputError(f"not a readable CSV file ({exc})", path) from None
    if not rows:
        raise InputError("TRIALS.csv has no trial rows", path)
    return rows


def _trial_row(r: dict, k: int, path) -> dict:
    row = {}
    for c in ("subject", "trial"):
        v = r.get(c)
        v = "" if v is None else str(v).strip()
        if not v or len(v) > MAX_FIELD_CHARS or not v.isprintable():
            raise InputError(f"line {k}: '{c}' must be 1..{MAX_FIELD_CHARS} printable characters", path)
        row[c] = v
    try:
        for c in COLUMNS[2:]:
            v = r.get(c)
            if v is None or len(v) > MAX_FIELD_CHARS:
                raise ValueError
            row[c] = float(v)
    except (TypeError, ValueError):
        raise InputError(f"line {k}: a number is missing or not numeric", path) from None
    if not all(np.isfinite(row[c]) for c in COLUMNS[2:]):
        raise InputError(f"line {k}: NaN or infinite value", path)
    points = [row[c] for c in COLUMNS[2:] if not c.startswith("normal")]
    if max(abs(v) for v in points) > MAX_COORD_M:
        raise InputError(f"line {k}: a point lies more than {MAX_COORD_M:g} m from the robot base "
                         "(not metres in this work cell)", path)
    n = np.array([row["normal_x"], row["normal_y"], row["normal_z"]])
    if not (1e-9 < np.abs(n).max() < 1e6) or np.linalg.norm(n) < 1e-9:
        raise InputError(f"line {k}: the normal is zero or not a direction", path)
    return row


def _cell(v):
    """A CSV cell a spreadsheet shows as text, never runs as a formula."""
    s = str(v)
    return "'" + s if s.startswith(_FORMULA_START) else s


def trials_report(rows: list[dict]) -> dict:
    """Per-trial e_∥, per-subject mean ± SD, within-subject SD, ICC (all forms; ICC(1,1) headline)."""
    import pandas as pd

    df = pd.DataFrame(rows)
    P = df[["probe_x_m", "probe_y_m", "probe_z_m"]].to_numpy()
    N = df[["normal_x", "normal_y", "normal_z"]].to_numpy()
    M = df[["marker_x_m", "marker_y_m", "marker_z_m"]].to_numpy()
    df["e_par_m"] = np.atleast_1d(tangential_error(P, N, M))
    subjects = list(dict.fromkeys(df["subject"]))
    per_subject = {}
    for s in subjects:
        e = df.loc[df["subject"] == s, "e_par_m"].to_numpy()
        per_subject[s] = {"n": int(len(e)), "mean_m": float(e.mean()),
                          "sd_m": float(e.std(ddof=1)) if len(e) > 1 else float("nan"),
                          "min_m": float(e.min()), "max_m": float(e.max())}
    # One-way ANOVA: within-subject mean square.
    groups = [df.loc[df["subject"] == s, "e_par_m"].to_numpy() for s in subjects]
    df_within = sum(len(g) - 1 for g in groups)
    ss_within = sum(float(((g - g.mean()) ** 2).sum()) for g in groups)
    ms_within = ss_within / df_within if df_within > 0 else float("nan")
    report = {
        "n_trials": int(len(df)), "n_subjects": len(subjects),
        "overall": {"mean_m": float(df["e_par_m"].mean()), "sd_m": float(df["e_par_m"].std(ddof=1)) if len(df) > 1 else float("nan"),
                    "max_m": float(df["e_par_m"].max()), "min_m": float(df["e_par_m"].min())},
        "per_subject": per_subject,
        "within_subject_sd_m": float(np.sqrt(ms_within)) if np.isfinite(ms_within) else float("nan"),
        "within_subject_ms_m2": ms_within, "within_subject_df": df_within,
        "icc_form": "ICC(1,1)",
        "icc_form_why": "one-way random effects, absolute agreement, single measurement: trials are "
                        "exchangeable repeats within a subject, not matched raters across subjects",
        "trials": [{"subject": r.subject, "trial": r.trial, "e_par_m": float(r.e_par_m)} for r in df.itertuples()],
    }
    report.update(_icc(df))
    return report


def _icc(df) -> dict:
    import pingouin as pg

    sizes = df.groupby("subject").size()
    if len(sizes) < 2 or sizes.min() < 2:
        return {"icc": float("nan"), "icc_ci95": [float("nan")] * 2,
                "icc_note": "ICC needs at least 2 subjects with at least 2 trials each"}
    if sizes.nunique() != 1:
        # pingouin needs a balanced design: keep the first k trials of every subject.
        k = int(sizes.min())
        df = df.groupby("subject", group_keys=False).head(k)
    d = df.assign(rater=df.groupby("subject").cumcount())
    try:
        with warnings.catch_warnings():
            # pingouin 0.7 calls DataFrame.dropna(inplace=True), deprecated in pandas 3.1:
            # not ours to fix, and an operator should not see it on stderr.
            warnings.filterwarnings("ignore", message=".*inplace keyword.*")
            t = pg.intraclass_corr(data=d, targets="subject", raters="rater", ratings="e_par_m")
    except (AssertionError, ValueError) as exc:
        return {"icc": float("nan"), "icc_ci95": [float("nan")] * 2, "icc_note": f"ICC not computable: {exc}"}
    t = t.set_index("Type")
    row = t.loc["ICC(1,1)"]
    ci = [float(x) for x in row["CI95" if "CI95" in row.index else "CI95%"]]
    return {"icc": float(row["ICC"]), "icc_ci95": ci, "icc_p": float(row["pval"]),
            "icc_all": {k: {"ICC": float(v["ICC"]), "CI95": [float(x) for x in v["CI95" if "CI95" in v.index else "CI95%"]]} for k, v in t.iterrows()}}


OUTPUT_FILES = ("trials.csv", "subjects.csv", "report.json", "strip_plot.png")


def write_trials_outputs(report: dict, out_dir) -> dict:
    """trials.csv (per trial), subjects.csv (Table III), report.json, strip_plot.png (Fig. 9),
    each written atomically; names in the CSVs can never run as spreadsheet formulas."""
    from echogui.core.io import atomic_path, write_json_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "trials.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["subject", "trial", "e_par_m"])
        for t in report["trials"]:
            w.writerow([_cell(t["subject"]), _cell(t["trial"]), f"{t['e_par_m']:.6f}"])
    with atomic_path(out / "subjects.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["subject", "n", "mean_mm", "sd_mm", "min_mm", "max_mm"])
        for s, v in report["per_subject"].items():
            w.writerow([_cell(s), v["n"], f"{v['mean_m'] * 1e3:.2f}", f"{v['sd_m'] * 1e3:.2f}",
                        f"{v['min_m'] * 1e3:.2f}", f"{v['max_m'] * 1e3:.2f}"])
    write_json_atomic(out / "report.json", report)
    with atomic_path(out / "strip_plot.png") as tmp:
        strip_plot(tmp, report)
    return {"trials_csv": out / "trials.csv", "subjects_csv": out / "subjects.csv",
            "report_json": out / "report.json", "strip_plot_png": out / "strip_plot.png"}


def strip_plot(path, report: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    subjects = list(report["per_subject"])
    fig, ax = plt.subplots(figsize=(max(4, 1.1 * len(subjects) + 2), 4))
    rng = np.random.default_rng(0)  # jitter only; fixed so the figure is reproducible
    for i, s in enumerate(subjects):
        e = np.array([t["e_par_m"] for t in report["trials"] if t["subject"] == s]) * 1e3
        ax.scatter(i + rng.uniform(-0.12, 0.12, len(e)), e, s=28, zorder=3)
        m, sd = report["per_subject"][s]["mean_m"] * 1e3, report["per_subject"][s]["sd_m"] * 1e3
        ax.errorbar(i + 0.28, m, yerr=0 if not np.isfinite(sd) else sd, fmt="_", color="k", capsize=4, ms=14)
    ax.set_xticks(range(len(subjects)), subjects, rotation=30 if len(subjects) > 6 else 0)
    ax.set_ylabel("tangential error e$_\\parallel$ [mm]")
    icc = report.get("icc", float("nan"))
    ax.set_title(f"e∥ per subject (mean {report['overall']['mean_m'] * 1e3:.1f} mm, within-SD "
                 f"{report['within_subject_sd_m'] * 1e3:.1f} mm, {report['icc_form']} = {icc:.2f})", fontsize=9)
    ax.set_ylim(bottom=0)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
