"""The examination report as a PDF, drawn with matplotlib's PDF backend (no Qt): a document a
cardiologist can read and file.

Page 1: the examination (identifiers without the patient, date, source), the probe pose with
its uncertainty and method ("manual" when the operator picked the target), the 3D snapshot.
Page 2: the calibration (per-pose RMS bars and the residual histogram, the paper's Fig. 4;
sigma, age), what the sweeps were planned over (the first look, a previous examination or the
envelope) and the coverage of the chest (a top-view map of the scanned cells), the timings.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from echogui.core.io import atomic_path
from echogui.drawing.calibration_plots import draw_report
from echogui.report.content import NEAR_TARGET_M, ReportContent, collect

A4_IN = (8.27, 11.69)
TITLE = "Robotic echocardiography: initial probe pose - examination report"
RED, GREY, BLUE = "#c92a2a", "#495057", "#1c7ed6"


def _figure():
    from matplotlib.figure import Figure  # no pyplot: no GUI backend, no global figure state

    return Figure(figsize=A4_IN)


def _rows(fig, x: float, y: float, rows: list[tuple[str, str]], size: float = 8.5, key_w: float = 0.25,
          step: float = 0.017, colours: dict | None = None) -> float:
    """Key/value rows from (x, y) down (figure coordinates); returns the y below them."""
    for k, v in rows:
        fig.text(x, y, k, fontsize=size, weight="bold", va="top", color=GREY)
        fig.text(x + key_w, y, v, fontsize=size, va="top", wrap=True,
                 color=(colours or {}).get(k, "black"))
        y -= step * (1 + v.count("\n"))
    return y


def _header(fig, c: ReportContent, page: int, pages: int) -> None:
    fig.text(0.06, 0.965, TITLE, fontsize=12.5, weight="bold", va="top")
    fig.text(0.06, 0.94, f"Examination {c.exam_id}   ·   {c.date_utc}   ·   echogui {c.app_version}",
             fontsize=9, va="top", color=GREY)
    fig.text(0.94, 0.02, f"page {page}/{pages}", fontsize=7, ha="right", color=GREY)
    fig.text(0.06, 0.02, "No patient identifiers are stored in this report. For research use; the operator "
             "confirms every motion.", fontsize=6.5, color=GREY)


def page_examination(c: ReportContent, snapshot: np.ndarray | None):
    fig = _figure()
    _header(fig, c, 1, 2)
    y = _rows(fig, 0.06, 0.905, [
        ("Examination ID", c.exam_id),
        ("Date", c.date_utc),
        ("Recorded by", c.source),
        ("Files", ", ".join(k.replace("_", " ") for k, ok in c.files.items() if ok) or "none"),
    ])
    y -= 0.012
    fig.text(0.06, y, "Probe pose", fontsize=11, weight="bold", va="top")
    y -= 0.026
    if c.pose is None:
        fig.text(0.06, y, "No pose in this session.", fontsize=9, va="top", color=RED)
        y -= 0.03
    else:
        method = c.method.removeprefix("Method ")
        if c.manual:
            fig.text(0.06, y, "MANUAL: the target was picked by the operator on the scan", fontsize=9.5,
                     weight="bold", va="top", color="#e8590c")
            y -= 0.022
        rows = [("method", method), ("status", c.converged_text), ("p_S uncertainty", c.uncertainty)]
        rows += c.pose_rows
        y = _rows(fig, 0.06, y, _wrap_rows(rows), colours={"status": RED if "NOT" in c.converged_text else "black"})
    for note in c.notes:
        y -= 0.004
        fig.text(0.06, y, note, fontsize=8.5, va="top", color=RED)
        y -= 0.018
    top = y - 0.01
    ax = fig.add_axes([0.06, 0.05, 0.88, max(0.2, top - 0.07)])
    ax.set_axis_off()
    ax.set_title("3D view: bed, scan (blue), preprocessed surface (green), p_S with normal and probe frame, "
                 "the arm at the pre-contact pose", fontsize=7.5, color=GREY)
    if snapshot is not None:
        ax.imshow(snapshot, interpolation="antialiased")
    else:
        ax.text(0.5, 0.5, "3D snapshot not available", ha="center", va="center", transform=ax.transAxes,
                color=GREY)
    return fig


def _wrap_rows(rows, width: int = 82):
    import textwrap

    return [(k, "\n".join(textwrap.wrap(v, width)) or v) for k, v in rows]


def page_calibration_coverage(c: ReportContent):
    fig = _figure()
    _header(fig, c, 2, 2)
    fig.text(0.06, 0.905, "Calibration (LiDAR to probe, T_C_L)", fontsize=11, weight="bold", va="top")
    cal = c.calibration
    if cal is None:
        fig.text(0.06, 0.875, "No calibration in this session.", fontsize=9, va="top", color=RED)
    else:
        st_mm = 1000 * cal.sigma_translation_m
        sr = cal.sigma_rotation_deg
        _rows(fig, 0.06, 0.875, [
            ("overall RMS", f"{1000 * cal.overall_rms_m:.2f} mm over {cal.n_poses_used} poses, "
                            f"{cal.n_inliers:,} inlier points"),
            ("sigma translation", f"({st_mm[0]:.2f}, {st_mm[1]:.2f}, {st_mm[2]:.2f}) mm"),
            ("sigma rotation", f"({sr[0]:.3f}, {sr[1]:.3f}, {sr[2]:.3f}) deg"),
            ("age", f"{cal.age_at_exam} (created {cal.created_utc})"),
            ("outlier poses", ", ".join(str(k + 1) for k in cal.outlier_poses) or "none"),
        ])
        ax_rms = fig.add_axes([0.09, 0.6, 0.42, 0.16])
        ax_hist = fig.add_axes([0.58, 0.6, 0.36, 0.16])
        draw_report(ax_rms, ax_hist, cal.per_pose_rms_m, cal.residuals_m, cal.overall_rms_m, cal.outlier_poses)

    fig.text(0.06, 0.545, "Coverage of the chest", fontsize=11, weight="bold", va="top")
    cov = c.coverage
    if cov is None:
        fig.text(0.06, 0.515, "No scan in this session.", fontsize=9, va="top", color=RED)
    else:
        near = "no pose" if cov.near_target is None else f"{100 * cov.near_target:.0f} %"
        _rows(fig, 0.06, 0.515, _wrap_rows([
            ("sweeps over", c.sweeps_over),
            ("left chest", f"{100 * cov.left:.0f} % of 1 cm cells hold scan points"),
            ("whole chest", f"{100 * cov.whole:.0f} %"),
            (f"within {NEAR_TARGET_M * 100:.0f} cm of p_S", near),
        ], width=100), key_w=0.2)
        ax = fig.add_axes([0.1, 0.17, 0.5, 0.24])
        _draw_coverage(ax, cov)
    fig.text(0.66, 0.46, "Timings", fontsize=11, weight="bold", va="top")
    if c.timings:
        _rows(fig, 0.66, 0.43, c.timings[:22], size=7.5, key_w=0.19, step=0.0145)
    else:
        fig.text(0.66, 0.43, "not recorded", fontsize=8, va="top", color=GREY)
    return fig


def _draw_coverage(ax, cov) -> None:
    """Top view of the chest region (patient's right on the left, head up): covered cells shaded,
    the scan's body points, p_S."""
    from matplotlib.colors import ListedColormap

    mm = 1000.0
    ext = [mm * (cov.lateral_m[0] - 0.005), mm * (cov.lateral_m[-1] + 0.005),
           mm * (cov.head_m[0] - 0.005), mm * (cov.head_m[-1] + 0.005)]
    ax.imshow(cov.covered.T.astype(float), origin="lower", extent=ext, cmap=ListedColormap(["#f1f3f5", "#a5d8ff"]),
              vmin=0, vmax=1, aspect="equal", interpolation="nearest")
    if len(cov.points_lh_m):
        ax.scatter(mm * cov.points_lh_m[:, 0], mm * cov.points_lh_m[:, 1], s=0.2, color=BLUE, alpha=0.3,
                   linewidths=0, rasterized=True)
    ax.axvline(0, color=GREY, lw=0.8, ls="--")
    if cov.target_lh_m is not None:
        ax.plot(mm * cov.target_lh_m[0], mm * cov.target_lh_m[1], marker="*", ms=12, color=RED, mec="white")
        from matplotlib.patches import Circle

        ax.add_patch(Circle((mm * cov.target_lh_m[0], mm * cov.target_lh_m[1]), mm * NEAR_TARGET_M, fill=False,
                            color=RED, lw=0.8))
    ax.set_xlim(-mm * cov.region_half_width_m, mm * cov.region_half_width_m)
    ax.set_ylim(-mm * cov.region_half_length_m, mm * cov.region_half_length_m)
    ax.set_xlabel("patient's right  <-  lateral [mm]  ->  patient's left", fontsize=7)
    ax.set_ylabel("toward the feet  <-  [mm]  ->  toward the head", fontsize=7)
    ax.tick_params(labelsize=6.5)
    ax.set_title("scanned cells (blue) of the chest region, p_S (star)", fontsize=7.5, color=GREY)


def write_report(session_dir: str | Path, output: str | Path, snapshot: bool = True,
                 progress: Callable[[str, float], None] | None = None, stop=None) -> Path:
    """Write the examination report of `session_dir` to `output` (a PDF, written atomically).
    Raises InputError for a folder that is not a readable session. `progress`/`stop` as in a
    workflow step (the app runs this in a child process)."""
    from matplotlib.backends.backend_pdf import PdfPages

    notify = progress or (lambda _s, _f: None)
    notify("reading the session", 0.0)
    content = collect(session_dir)
    notify("rendering the 3D view", 0.3)
    image = render_snapshot_safe(content) if snapshot else None
    notify("writing the PDF", 0.8)
    out = Path(output)
    with atomic_path(out, suffix=".pdf") as tmp:
        with PdfPages(tmp, metadata={"Title": f"echogui examination report {content.exam_id}",
                                     "Subject": "initial probe pose for robotic echocardiography",
                                     "Creator": f"echogui {content.app_version}"}) as pdf:
            for fig in (page_examination(content, image), page_calibration_coverage(content)):
                pdf.savefig(fig)
    notify("report written", 1.0)
    return out


def render_snapshot_safe(content) -> np.ndarray | None:
    """The snapshot, or None when no OpenGL is to be had here (the report says so)."""
    from echogui.report.snapshot import render_snapshot

    try:
        return render_snapshot(content)
    except Exception:  # noqa: BLE001 - a report without its picture beats no report
        import logging

        logging.getLogger(__name__).exception("3D snapshot failed")
        return None
