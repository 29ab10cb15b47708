"""What the examination report says, gathered from a session folder as plain data (no drawing):
identifiers without the patient, the date, the calibration, how much of the chest the scan
covers, the pose with its uncertainty and method, the timings.

Patient-free: the report never prints the session folder's name or the session's free-text
name (an operator may have typed the patient's name there); the examination is identified by
a short hash of the session's creation time and folder name, which finds the folder again
(`session.json` holds both) without saying whose it is.
"""

from __future__ import annotations

import datetime as dt
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from echogui.core.calibration import CalibrationResult
from echogui.core.planning import DEFAULT_LAYOUT, WorkcellLayout, chest_region
from echogui.core.session import Session
from echogui.workflow.manual import is_manual
from echogui.workflow.move import precontact_pose
from echogui.workflow.report import method_text, number, pose_rows, uncertainty_text
from echogui.workflow.sweeps import SWEEPS_PLANNED

COVERAGE_CELL_M = 0.01
# a scan point counts as body when it is this far above the mattress top (bed and blanket below)
BODY_ABOVE_BED_M = 0.03
NEAR_TARGET_M = 0.04  # the probe's footprint and a little: the scan must cover this around p_S


def parse_utc(text) -> dt.datetime | None:
    if not text:
        return None
    try:
        t = dt.datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    except ValueError:
        return None
    return t if t.tzinfo is not None else t.replace(tzinfo=dt.timezone.utc)


def span_text(seconds: float) -> str:
    s = abs(int(round(seconds)))
    if s < 120:
        return f"{s} s"
    if s < 7200:
        return f"{s // 60} min"
    if s < 2 * 86400:
        return f"{s // 3600} h {s % 3600 // 60} min"
    return f"{s // 86400} days"


def exam_id(session: Session) -> str:
    m = session.manifest
    h = hashlib.sha256(f"{m.get('created_utc', '')}|{session.path.name}".encode()).hexdigest()
    return f"EX-{h[:8].upper()}"


@dataclass
class Coverage:
    """The chest region's footprint in the bed plane as 1 cm cells, which hold body points."""

    covered: np.ndarray  # (n_lateral, n_head) bool; lateral from the patient's right to left
    lateral_m: np.ndarray  # cell centres, from the midline toward the patient's left (m)
    head_m: np.ndarray  # cell centres along the head axis, from the chest's centre (m)
    whole: float  # fraction of the chest's cells covered
    left: float  # of the left half (where the heart is and the sweeps go)
    near_target: float | None  # of the cells within NEAR_TARGET_M of p_S; None without a pose
    target_lh_m: tuple[float, float] | None  # p_S in (lateral, head) coordinates
    points_lh_m: np.ndarray  # a sample of the body points, (n,2), for the map
    region_half_width_m: float
    region_half_length_m: float


def chest_coverage(points: np.ndarray, target_m=None, layout: WorkcellLayout = DEFAULT_LAYOUT,
                   cell_m: float = COVERAGE_CELL_M) -> Coverage:
    region = chest_region(layout)
    bed_top = float(layout.safety_hints()["bed_top_z_m"])
    P = np.asarray(points, float).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    body = P[P @ region.anterior_axis > bed_top + BODY_ABOVE_BED_M] if len(P) else P
    left = region.left_axis / np.linalg.norm(region.left_axis)
    head = region.head_axis / np.linalg.norm(region.head_axis)
    hw, hl = region.half_width_m, 0.5 * region.length_m
    lat_edges = np.arange(-hw, hw + 1e-9, cell_m)
    head_edges = np.arange(-hl, hl + 1e-9, cell_m)
    d = body - region.center_B
    lh = np.c_[d @ left, d @ head]
    H, _, _ = np.histogram2d(lh[:, 0], lh[:, 1], bins=(lat_edges, head_edges)) if len(lh) else (
        np.zeros((len(lat_edges) - 1, len(head_edges) - 1)), None, None)
    covered = H > 0
    lat_c = 0.5 * (lat_edges[1:] + lat_edges[:-1])
    head_c = 0.5 * (head_edges[1:] + head_edges[:-1])
    near = None
    t_lh = None
    if target_m is not None:
        t = np.asarray(target_m, float) - region.center_B
        t_lh = (float(t @ left), float(t @ head))
        L, Hh = np.meshgrid(lat_c, head_c, indexing="ij")
        mask = (L - t_lh[0]) ** 2 + (Hh - t_lh[1]) ** 2 <= NEAR_TARGET_M ** 2
        near = float(covered[mask].mean()) if mask.any() else None
    rng = np.random.default_rng(0)
    sample = lh if len(lh) <= 20000 else lh[rng.choice(len(lh), 20000, replace=False)]
    return Coverage(covered, lat_c, head_c, float(covered.mean()) if covered.size else 0.0,
                    float(covered[lat_c > 0].mean()) if covered.size else 0.0, near, t_lh, sample, hw, hl)


@dataclass
class CalibrationSummary:
    per_pose_rms_m: np.ndarray
    residuals_m: np.ndarray
    outlier_poses: list
    overall_rms_m: float
    sigma_translation_m: np.ndarray
    sigma_rotation_deg: np.ndarray
    n_poses_used: int
    n_inliers: int
    created_utc: str
    age_at_exam: str  # "calibrated 12 min before the examination" / "... reused, 3 days before ..."
    degeneracy: str


@dataclass
class ReportContent:
    exam_id: str
    date_utc: str  # the examination's start, "2026-12-24 23:01 UTC"
    app_version: str
    profile: str
    source: str  # "operator app" / "echogui exam" / "offline"
    files: dict[str, bool]  # which of the session's files are there
    calibration: CalibrationSummary | None
    coverage: Coverage | None
    raw_points: np.ndarray | None
    clean_points: np.ndarray | None
    marker_m: np.ndarray | None
    pose: dict | None
    pose_rows: list[tuple[str, str]] = field(default_factory=list)
    method: str = ""
    manual: bool = False
    uncertainty: str = "not available"
    converged_text: str = ""
    precontact_T: np.ndarray | None = None
    timings: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    sweeps_over: str = "not recorded"  # what the sweeps were planned over (`sweep_plan_text`)


def _calibration_summary(cal: CalibrationResult, exam_start: dt.datetime | None,
                         captured_here: bool) -> CalibrationSummary:
    """`captured_here`: the session holds the calibration's capture (made in it); a calibration
    reused from an earlier one has none, however recent it is."""
    created = parse_utc(cal.created_utc)
    delta = None if created is None or exam_start is None else (exam_start - created).total_seconds()
    if captured_here and (delta is None or delta <= 60):
        age = "made in this examination"
    elif delta is None:
        age = "reused, age unknown"
    elif delta > 0:
        age = f"made {span_text(delta)} before the examination started (reused)"
    else:
        age = "reused (made elsewhere during this examination)"
    degeneracy = cal.degeneracy
    if isinstance(degeneracy, dict):
        degeneracy = "; ".join(f"{k}: {v}" for k, v in degeneracy.items() if not isinstance(v, (list, dict)))
    return CalibrationSummary(
        np.array([np.nan if v is None else v for v in cal.per_pose_rms_m], float),
        np.asarray(cal.residuals_m, float), list(cal.outlier_poses), float(cal.overall_rms_m),
        np.asarray(cal.sigma_translation_m, float), np.asarray(cal.sigma_rotation_deg, float),
        int(cal.n_poses_used), int(cal.n_inliers), str(cal.created_utc), age, str(degeneracy or ""))


def _timings(session: Session, pose: dict | None) -> list[tuple[str, str]]:
    """When each result was saved, from the examination's start, and the estimate's stages."""
    m = session.manifest
    start = parse_utc(m.get("created_utc"))
    rows: list[tuple[str, str]] = []
    marks = [("calibration", "calibration"), ("sweeps", "sweeps captured"), ("raw_cloud", "raw cloud"),
             ("pose", "pose")]
    for kind, what in marks:
        t = parse_utc(session.entry(kind).get("saved_utc"))
        if t is not None and start is not None:
            rows.append((f"{what} saved", f"+{span_text((t - start).total_seconds())}"))
    for e in m.get("events", []):
        t = parse_utc(e.get("utc"))
        if t is None or start is None:
            continue
        if "pre-contact" in e.get("message", ""):
            rows.append(("at the pre-contact pose", f"+{span_text((t - start).total_seconds())}"))
        steps = e.get("timings_s")
        if isinstance(steps, dict):  # `echogui exam` records its steps' wall times
            rows += [(f"step: {k}", f"{number(v, 1)} s") for k, v in steps.items()]
    if pose is not None:
        if pose.get("elapsed_s") is not None and not is_manual(pose):
            rows.append(("estimate (computation)", f"{number(pose.get('elapsed_s'), 2)} s"))
        ts = pose.get("timings_s")
        if isinstance(ts, dict):
            main = {k.removesuffix("_s"): v for k, v in ts.items() if "." not in k and "_cpu" not in k}
            rows += [(f"  estimate: {k}", f"{number(v, 2)} s") for k, v in main.items()]
    return rows


def sweep_plan_text(session: Session) -> str:
    """What the sweeps were planned over, from the session's SWEEPS_PLANNED event (the last) and
    its first look, if it had one: where the chest was looked for, and what that cost."""
    planned = [e for e in session.manifest.get("events", []) if isinstance(e, dict)
               and e.get("message") == SWEEPS_PLANNED]
    p = planned[-1] if planned else {}
    look = None
    if session.has("first_look"):
        r = session.load_first_look()
        look = f"one pass, {number(r.get('robot_s'), 1)} s of robot time"
        if not r.get("found"):
            look += f", found nothing plausible: {r.get('reason') or 'no reason recorded'}"
    length = (f", {1000 * p['length_m']:.0f} mm long" if isinstance(p.get("length_m"), (int, float)) else "")
    basis = p.get("basis")
    if basis == "first look":
        marks = ""
        if all(isinstance(p.get(k), (int, float)) for k in ("clavicle_P_m", "xiphoid_P_m")):
            marks = (f" (clavicles at {100 * p['clavicle_P_m']:.0f} cm, xiphoid at {100 * p['xiphoid_P_m']:.0f} cm "
                     "along the bed)")
        return f"the chest the first look found{length}{marks}" + (f"; the look: {look}" if look else "")
    if basis == "previous examination":
        return f"the chest a previous examination of this patient found{length}"
    if basis == "chest envelope":
        return "the layout's chest envelope (the default)" + (f"; a first look: {look}" if look else "")
    return f"not recorded; a first look: {look}" if look else "not recorded"


def collect(session_dir: str | Path, layout: WorkcellLayout = DEFAULT_LAYOUT) -> ReportContent:
    """Everything the report shows, from the session folder. Raises InputError for a folder that
    is not a readable session (any file failing its check: the report states what is there,
    so it is made only from a session that is whole)."""
    s = Session.open(session_dir, strict=True)
    m = s.manifest
    start = parse_utc(m.get("created_utc"))
    meta = m.get("meta") or {}
    source = "echogui exam (headless)" if meta.get("source") == "echogui exam" else "operator app"
    if meta.get("profile"):
        source += f", {meta['profile']} devices"
    cal = (_calibration_summary(s.load_calibration(), start, s.has("calibration_capture"))
           if s.has("calibration") else None)
    raw = np.asarray(s.load_raw_cloud().points, float) if s.has("raw_cloud") else None
    clean = None
    if s.has("clean_cloud"):
        from echogui.core import io

        clean = np.asarray(io.read_cloud_ply(s.file("clean_cloud"), what="clean cloud")[0], float)
    pose = s.load_pose() if s.has("pose") else None
    marker = s.load_marker()
    cov = None
    if raw is not None:
        cov = chest_coverage(raw, None if pose is None else pose.get("probe_point_m"), layout)
    content = ReportContent(
        exam_id=exam_id(s), date_utc=start.strftime("%Y-%m-%d %H:%M UTC") if start else "unknown",
        app_version=str(m.get("app_version", "?")), profile=str(meta.get("profile") or "unknown"), source=source,
        files={k: s.has(k) for k in ("calibration_capture", "calibration", "sweeps", "raw_cloud", "clean_cloud",
                                     "pose", "marker")},
        calibration=cal, coverage=cov, raw_points=raw, clean_points=clean, marker_m=marker, pose=pose)
    if pose is not None:
        T_pre = precontact_pose(pose, 0.05)
        content.precontact_T = T_pre
        content.pose_rows = [r for r in pose_rows(pose, T_pre) if r[0] not in ("method", "p_S uncertainty")]
        content.method = method_text(pose) or f"Method {pose.get('method', '?')}"
        content.manual = is_manual(pose)
        content.uncertainty = uncertainty_text(pose)
        if pose.get("converged"):
            content.converged_text = "target picked by hand" if content.manual else "converged"
        else:
            content.converged_text = f"NOT converged: {pose.get('reason') or 'no reason recorded'}"
    else:
        content.notes.append("No pose in this session.")
    if s.has("sweeps") and not s.entry("sweeps").get("complete", True):
        content.notes.append("The sweeps were stopped early: the scan is partial.")
    if cal is None:
        content.notes.append("No calibration in this session.")
    if raw is None:
        content.notes.append("No scan in this session.")
    content.timings = _timings(s, pose)
    content.sweeps_over = sweep_plan_text(s)
    return content
