"""What the operator reads about a result, in words: the same lines on the app's pages and on
`echogui exam`'s command line (plain text; a page adds its emphasis)."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core.calibration import load_calibration
from echogui.core.errors import InputError
from echogui.core.io import read_json
from echogui.workflow.manual import is_manual


def number(v, digits: int) -> str:
    """A value from a file, formatted, or '?' when it is missing or not a number."""
    try:
        return f"{float(v):.{digits}f}"
    except (TypeError, ValueError):
        return "?"


def age_text(created_utc: str | None) -> str:
    if not created_utc:
        return "age unknown"
    try:
        t = dt.datetime.fromisoformat(str(created_utc).replace("Z", "+00:00"))
    except ValueError:
        return "age unknown"
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.timezone.utc)
    s = max(0, int((dt.datetime.now(dt.timezone.utc) - t).total_seconds()))
    if s < 3600:
        return f"{s // 60} min old"
    if s < 86400 * 2:
        return f"{s // 3600} h {s % 3600 // 60} min old"
    return f"{s // 86400} days old"


def calibration_age_text(path: str | Path) -> str:
    """How old the CALIBRATION.json at `path` is (by its `created_utc`)."""
    try:  # the one JSON reader: a list, a huge int, deep nesting or a FIFO is just "age unknown"
        created = read_json(path, "calibration file").get("created_utc")
    except InputError:
        created = None
    return age_text(created)


def method_text(pose: dict) -> str:
    """How the point was found, in one line: for 'ours' the chest shape model and how well it
    fitted; for the atlas methods the best atlas; the method's name alone otherwise."""
    info = pose.get("registration_info") or {}
    method = pose.get("method") or ""
    if method == "manual":
        m = pose.get("manual") or {}
        text = "Method manual: target picked by the operator on the scan"
        if "pick_to_scan_m" in m:
            text += f" (nearest scan point {number(1000 * m['pick_to_scan_m'], 1)} mm from the click)"
        prev = pose.get("replaced_estimate")
        if isinstance(prev, dict) and prev.get("method"):
            state = "converged" if prev.get("converged") else f"not converged: {prev.get('reason') or '?'}"
            text += f"; replaces the {prev['method']} estimate ({state})"
        return text
    if not isinstance(info, dict):
        return f"Method {method}" if method else ""
    sm = info.get("shape_model")
    if isinstance(sm, dict) and sm.get("used"):
        return (f"Method {method}: chest shape model of {sm.get('members', '?')} bodies fitted "
                f"({number(1000 * sm.get('rms_m', np.nan), 1)} mm off the scan)")
    if "best_atlas" in info:
        return f"Method {method}: best atlas {info['best_atlas']}"
    return f"Method {method}" if method else ""


def pose_rows(pose: dict, T_pre: np.ndarray | None) -> list[tuple[str, str]]:
    """The pose in numbers, (what, value) a row, mm and degrees; `converged` is not among them."""
    p = 1000.0 * np.asarray(pose["probe_point_m"], float)
    n = np.asarray(pose["probe_normal"], float)
    R = np.asarray(pose["probe_pose"], float)[:3, :3]
    rv = np.rad2deg(Rotation.from_matrix(R).as_rotvec())
    rpy = Rotation.from_matrix(R).as_euler("xyz", degrees=True)
    tilt = np.rad2deg(np.arccos(np.clip(n[2] / (np.linalg.norm(n) or 1), -1, 1)))
    rows = [
        ("p_S (probe point)", f"x {p[0]:.1f}  y {p[1]:.1f}  z {p[2]:.1f} mm"),
        ("p_S uncertainty", uncertainty_text(pose)),
        ("n_S (outward normal)", f"({n[0]:.3f}, {n[1]:.3f}, {n[2]:.3f}) — {tilt:.1f}° from +z_B"),
        ("probe orientation", f"rotvec ({rv[0]:.1f}, {rv[1]:.1f}, {rv[2]:.1f})°; roll/pitch/yaw "
                              f"({rpy[0]:.1f}, {rpy[1]:.1f}, {rpy[2]:.1f})°"),
    ]
    if T_pre is not None:
        q = 1000.0 * T_pre[:3, 3]
        rows.append(("pre-contact TCP", f"x {q[0]:.1f}  y {q[1]:.1f}  z {q[2]:.1f} mm"))
    how = method_text(pose)
    if how:
        rows.append(("method", how.removeprefix("Method ")))
    if pose.get("template") is not None or pose.get("method") != "manual":
        rows.append(("template / scale / fitness",
                     f"{pose.get('template')} / {number(pose.get('scale'), 2)} / {number(pose.get('fitness'), 3)}"))
    return rows


def pose_html(pose: dict, T_pre: np.ndarray | None) -> str:
    """`pose_rows` as the Review page's table: a manual target and a pose that did not converge
    marked in colour."""
    rows = pose_rows(pose, T_pre)
    if is_manual(pose):
        rows.insert(0, ("target", "<span style='color:#e8590c'><b>MANUAL</b>: picked by hand on the scan</span>"))
    if not pose.get("converged", True):
        rows[-1] = (rows[-1][0], rows[-1][1] + " — <span style='color:#e03131'>NOT converged</span>")
    return "<table>" + "".join(f"<tr><td><b>{k}</b>&nbsp;&nbsp;</td><td>{v}</td></tr>" for k, v in rows) + "</table>"


def uncertainty_text(pose: dict) -> str:
    """The predicted 1-sigma error of p_S along the skin (POSE.json `uncertainty_m`: what
    `converged` rests on), in mm, or 'not available' (a method that predicts none, an older
    estimate, or a target picked by hand)."""
    u = pose.get("uncertainty_m")
    try:
        u = float(u)
    except (TypeError, ValueError):
        return "not available"
    return f"{1000 * u:.1f} mm (1 sigma, along the skin)" if np.isfinite(u) else "not available"
def clutter_text(clutter: list[dict], n_poses: int, most: int = 5) -> str:
    """Which calibration poses had returns set aside as not the board (other surfaces in the
    sector: a table, the floor; mixed pixels at the board's edges) and how much, from
    `CalibrationResult.clutter_poses()`; poses numbered from 1, as the operator taught them.
    Empty when none had any. The `most` largest shares are named, the rest counted."""
    if not clutter:
        return ""
    other = sum(int(c["other_surfaces"]) for c in clutter)
    edge = sum(int(c["edge"]) for c in clutter)
    total = sum(int(c["sector_returns"]) for c in clutter)
    ranked = sorted(clutter, key=lambda c: (-c["share"], c["pose"]))
    named = ", ".join(f"pose {c['pose'] + 1} {100 * c['share']:.0f} %" for c in ranked[:most])
    rest = f" and {len(ranked) - most} more" if len(ranked) > most else ""
    return (f"Clutter set aside in {len(clutter)} of {n_poses} poses: {100 * (other + edge) / max(total, 1):.0f} % "
            f"of their returns ({other:,} on other surfaces, {edge:,} at the board's edges); "
            f"most in {named}{rest}")


def surface_text(stage) -> str:
    """What the preprocessing's surface stage did, in one line: how many returns lie on the
    fitted surface, how far they were moved onto it (the range noise taken out) and how many
    were dropped as off it (mixed pixels behind the body's outline, residual outliers).
    Empty for a stage without those figures."""
    info = getattr(stage, "info", None) or {}
    if getattr(stage, "name", "") != "surface" or "median_distance_m" not in info:
        return ""
    text = (f"Denoised surface: {stage.count:,} returns moved onto the fitted skin, by "
            f"{number(1000 * info['median_distance_m'], 1)} mm median")
    if "median_sigma_m" in info:
        text += f" (local noise {number(1000 * info['median_sigma_m'], 1)} mm)"
    return text + f"; {int(info.get('dropped', 0)):,} off the surface dropped"


def calibration_report_lines(result, diversity=None) -> list[str]:
    """The Calibrate page's report of a `CalibrationResult` (HTML lines): overall and per-pose
    RMS, σ, the outlier poses, the clutter set aside, what the pose-diversity checks found."""
    st = np.asarray(result.sigma_translation_m, float) * 1000.0
    sr = np.asarray(result.sigma_rotation_deg, float)
    rms = np.asarray(result.per_pose_rms_m, float) * 1000.0
    findings = degeneracy_findings(result.degeneracy) + (list(diversity.findings) if diversity is not None else [])
    outliers = list(result.outlier_poses)
    lines = [
        f"<b>Overall RMS {1000.0 * result.overall_rms_m:.2f} mm</b> — per pose mean {rms.mean():.2f} mm "
        f"(range {rms.min():.2f}–{rms.max():.2f} mm), {result.n_poses_used} poses, {result.n_inliers} inliers",
        f"σ translation: {st[0]:.2f}, {st[1]:.2f}, {st[2]:.2f} mm &nbsp; "
        f"σ rotation: {sr[0]:.3f}, {sr[1]:.3f}, {sr[2]:.3f}°",
    ]
    if outliers:
        lines.append(f"Outlier poses left out: {', '.join(str(i + 1) for i in outliers)}")
    clutter = clutter_text(result.clutter_poses(), len(result.per_pose_rms_m))
    if clutter:
        lines.append(clutter)
    lines.append("Pose diversity: " + ("; ".join(findings) if findings else "no degeneracy found"))
    return lines


def degeneracy_findings(degeneracy: dict) -> list[str]:
    """What the pose-diversity check of a calibration found (CALIBRATION.json's `degeneracy`)."""
    found = [str(x) for x in degeneracy.get("findings", [])]
    if not found and degeneracy.get("ok") is False:
        found = [str(degeneracy.get("advice", "degenerate"))]
    return found


def stored_rms_text(path) -> str:
    """The residual of the CALIBRATION.json at `path`, for the reuse line ('unreadable' if it is not)."""
    try:
        return f"residual {1000 * load_calibration(path).overall_rms_m:.2f} mm RMS"
    except Exception:  # an unreadable file is reported when it is used
        return "unreadable"
