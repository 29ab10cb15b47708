"""The manual fallback: the operator clicks the target on the scan, and the pose is made from
that point exactly as from p_S (`core.probe_pose`: the nearest scan point, the PCA normal of its
neighbours, the probe frame, the pre-contact pose), then recorded as POSE.json with
`method: "manual"` (the contract's value for a target the operator picked).

Used when the estimate did not converge, failed, or the operator disagrees with it. The
manual pose keeps what it replaced under `replaced_estimate` (method, p_S, converged, reason),
so the report and the Review page can say so. Without an estimate behind it, the registration
keys the contract lists (`template`, `scale`, `fitness`, `inlier_rmse_m`) are null: no
template was fitted.
"""

from __future__ import annotations

import time

import numpy as np

from echogui.core.errors import InputError
from echogui.core.probe_pose import ProbePoseParams, probe_pose

METHOD = "manual"
REGISTRATION_KEYS = ("template", "scale", "fitness", "inlier_rmse_m")


def manual_pose(points: np.ndarray, picked_m, *, head_axis: str = "+y", anterior_axis: str = "+z",
                standoff_m: float = ProbePoseParams.standoff_m,
                k_neighbours: int = ProbePoseParams.k_neighbours, replaced: dict | None = None) -> dict:
    """POSE.json for a target picked on the scan `points` (the preprocessed cloud when there is
    one, else the raw cloud) at `picked_m` ({B}, metres). `replaced`: the estimate's POSE.json
    this pose overrides, if any. Raises InputError for a pick that is not a point or a scan
    too small for the normal."""
    t0 = time.perf_counter()
    pick = np.asarray(picked_m, float).reshape(-1)
    if pick.shape != (3,) or not np.all(np.isfinite(pick)):
        raise InputError(f"the picked target is not a point in metres: {picked_m!r}")
    pts = np.asarray(points, float).reshape(-1, 3)
    params = ProbePoseParams(k_neighbours=k_neighbours, standoff_m=standoff_m)
    pp = probe_pose(pts, pick, head_axis, anterior_axis, params)
    pose = {
        "probe_point_m": pp.point_m.tolist(),
        "probe_normal": pp.normal.tolist(),
        "probe_pose": pp.T_B_probe.tolist(),
        "precontact_pose": pp.T_B_precontact.tolist(),
        # the operator's pick is the target: a motion may follow, after the usual confirmation
        "converged": True,
        "reason": "",
        "method": METHOD,
        "manual": {"picked_m": pick.tolist(), "pick_to_scan_m": float(np.linalg.norm(pp.point_m - pick)),
                   "k_neighbours": int(k_neighbours), "head_axis": head_axis, "anterior_axis": anterior_axis,
                   "standoff_m": float(standoff_m)},
    }
    prev = replaced or {}
    for key in REGISTRATION_KEYS:
        pose[key] = prev.get(key)  # the registration it overrides, or null: no template was fitted
    if replaced:
        pose["replaced_estimate"] = {k: replaced.get(k) for k in ("method", "probe_point_m", "converged", "reason",
                                                                  "uncertainty_m")}
    pose["elapsed_s"] = time.perf_counter() - t0
    return pose


def is_manual(pose: dict | None) -> bool:
    return bool(pose) and pose.get("method") == METHOD


def replaced_estimate(estimated: dict | None, current: dict | None) -> dict | None:
    """The estimate a manual pick replaces: the last estimate's pose, else the current pose when
    it is an estimate (e.g. a session's, opened offline), else none."""
    if estimated is None and current is not None and not is_manual(current):
        return current
    return estimated


def pick_hint(pose: dict | None, picking: bool, has_scan: bool) -> str:
    """What the manual fallback's box says (HTML), for the current pose."""
    if picking:
        return "Click the target on the scan in the 3D view."
    if is_manual(pose):
        mm = 1000.0 * np.asarray(pose["probe_point_m"], float)
        return (f"<b>Manual pose</b>: target picked by hand at ({mm[0]:.1f}, {mm[1]:.1f}, {mm[2]:.1f}) mm, "
                "saved as method <i>manual</i>.")
    if pose is not None and not pose.get("converged", True):
        return ("<span style='color:#e03131'>The estimate did not converge.</span> Pick the target on the scan "
                "by hand, or reprocess.")
    if pose is None and has_scan:
        return "If the estimate fails, pick the target on the scan by hand."
    return "If you disagree with the estimate, pick the target on the scan by hand."
