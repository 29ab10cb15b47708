"""The calibration report's plots like the paper's Fig. 4, drawn on two matplotlib axes (any
canvas: the app's Qt one, or a file): (a) per-pose RMS bars, outliers in red, (b) the
point-to-plane residual histogram."""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes

GREY = "#888888"


def _placeholder(ax: Axes, title: str, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color=GREY, fontsize=9)
    ax.set_title(title, fontsize=9)


def draw_empty(ax_rms: Axes, ax_hist: Axes) -> None:
    for ax, title in ((ax_rms, "a) per-pose RMS"), (ax_hist, "b) residuals")):
        ax.clear()
        _placeholder(ax, title, "no calibration yet")
        ax.set_xticks([])
        ax.set_yticks([])


def draw_report(ax_rms: Axes, ax_hist: Axes, per_pose_rms_m, residuals_m=None, overall_rms_m: float | None = None,
                outlier_poses=()) -> None:
    rms_mm = 1000.0 * np.asarray(per_pose_rms_m, dtype=float).ravel()
    ax = ax_rms
    ax.clear()
    idx = np.arange(1, len(rms_mm) + 1)
    outliers = {int(i) for i in np.asarray(outlier_poses, dtype=int).ravel()}
    ax.bar(idx, rms_mm, color=["#e03131" if (i - 1) in outliers else "#1c7ed6" for i in idx])
    if overall_rms_m is not None:
        ax.axhline(1000.0 * overall_rms_m, color="#f76707", ls="--", lw=1,
                   label=f"overall {1000.0 * overall_rms_m:.2f} mm")
        ax.legend(fontsize=7, loc="upper right")
    ax.set_xlabel("pose", fontsize=8)
    ax.set_ylabel("RMS [mm]", fontsize=8)
    ax.set_title("a) per-pose RMS", fontsize=9)
    ax.tick_params(labelsize=7)
    if len(idx) <= 25:
        ax.set_xticks(idx)
    ax = ax_hist
    ax.clear()
    if residuals_m is not None and np.size(residuals_m):
        r_mm = 1000.0 * np.asarray(residuals_m, dtype=float).ravel()
        r_mm = r_mm[np.isfinite(r_mm)]
        lim = max(5.0, float(np.percentile(np.abs(r_mm), 99.5)) if len(r_mm) else 5.0)
        ax.hist(r_mm, bins=60, range=(-lim, lim), color="#1c7ed6")
        ax.axvline(0, color="k", lw=0.8)
        ax.set_xlabel("point-to-plane residual [mm]", fontsize=8)
        ax.set_ylabel("count", fontsize=8)
    else:
        _placeholder(ax, "b) residuals", "residuals not stored")
    ax.set_title("b) residuals", fontsize=9)
    ax.tick_params(labelsize=7)
