"""Pose-diversity and degeneracy checks: refuse a pose set that cannot determine T_C_L.

A single board observed by a 2D scanner pins T_C_L only through how the scan plane moves
relative to the TCP. The unobservable cases are all about rotation:
- no rotation at all (pure translations): every scan plane is parallel and the LiDAR's
  offset along its view is indistinguishable from the board's offset;
- rotation about one tool axis only: translation along that axis never changes any
  residual (and if that axis is the scan-plane normal, the scan planes are all parallel);
- too few, or repeated, poses: nine unknowns (6 extrinsic + 3 plane) and two constraints
  per board line.
These are decided from the TCP poses alone (`check_pose_diversity`), so a planned pose
set can be checked before the robot moves. Rotations are taken relative to the mean
orientation and expressed in {C}; their principal spreads (RMS angle about each principal
axis) must reach `min_rotation_spread_deg` on at least two axes.

After the solve, the Jacobian's singular values give the definitive answer (see
`solver.covariance`); `jacobian_findings` turns a weak direction into words.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

AXIS_NAMES = ("x_C", "y_C", "z_C")


@dataclass
class DiversityReport:
    ok: bool
    findings: list[str] = field(default_factory=list)
    advice: list[str] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)

    def message(self) -> str:
        text = "; ".join(self.findings)
        if self.advice:
            text += ". To fix: " + "; ".join(self.advice)
        return text

    def to_dict(self) -> dict:
        return {"ok": self.ok, "findings": list(self.findings), "advice": list(self.advice), **self.metrics}


def describe_axis(a: np.ndarray, frame: str = "C") -> str:
    a = np.asarray(a, dtype=float)
    a = a / np.linalg.norm(a)
    i = int(np.argmax(np.abs(a)))
    sign = "+" if a[i] >= 0 else "-"
    near = f"{sign}{'xyz'[i]}_{frame}"
    if abs(a[i]) > 0.97:
        return near
    return f"({a[0]:+.2f}, {a[1]:+.2f}, {a[2]:+.2f}) in {{{frame}}} (nearest {near})"


def pairwise_rotation_deg(R: np.ndarray) -> np.ndarray:
    """(K,K) angles (deg) between rotations (K,3,3): arccos((trace(R_j^T R_i) - 1) / 2), all
    at once (the calibration's rounds ask for it repeatedly; one scipy Rotation per pair
    cost ~0.2 s for 20 poses)."""
    tr = np.einsum("iab,jab->ij", R, R)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def distinct_poses(T: np.ndarray, rot_tol_deg: float, trans_tol_m: float) -> np.ndarray:
    """Representative index of each pose's cluster (greedy, in order)."""
    rep = np.arange(len(T))
    ang = pairwise_rotation_deg(T[:, :3, :3])
    dist = np.linalg.norm(T[:, None, :3, 3] - T[None, :, :3, 3], axis=2)
    for i in range(len(T)):
        for j in range(i):
            if rep[j] != j:
                continue
            if ang[i, j] <= rot_tol_deg and dist[i, j] <= trans_tol_m:
                rep[i] = j
                break
    return rep


def rotation_spread(T: np.ndarray):
    """Principal rotation spreads (deg, descending) and their axes (rows) in {C}."""
    rots = Rotation.from_matrix(T[:, :3, :3])
    mean = rots.mean()
    rv = (mean.inv() * rots).as_rotvec()  # R_k = R_mean * Delta_k: Delta_k's axis is in {C}
    _, s, vt = np.linalg.svd(rv, full_matrices=True)
    s = np.concatenate([s, np.zeros(3 - s.size)])
    return np.degrees(s / np.sqrt(len(T))), vt


def check_pose_diversity(tcp_poses: np.ndarray, params=None, T_C_L_nominal: np.ndarray | None = None,
                         ) -> DiversityReport:
    """Can these TCP poses determine T_C_L? Uses only kinematics (and, when a nominal
    extrinsic is given, the scan planes it implies). `params` is a CalibrationParams."""
    from echogui.core.calibration.params import CalibrationParams

    p = params or CalibrationParams()
    T = np.asarray(tcp_poses, dtype=float).reshape(-1, 4, 4)
    K = len(T)
    findings, advice = [], []
    metrics: dict = {"n_poses": K}
    if K == 0:
        return DiversityReport(False, ["no calibration poses"], [f"capture at least {p.min_poses} poses "
                                                                   "(the paper uses 20)"], metrics)
    rep = distinct_poses(T, p.duplicate_rotation_deg, p.duplicate_translation_m)
    n_distinct = int(np.sum(rep == np.arange(K)))
    metrics["n_distinct_poses"] = n_distinct
    spread, axes = rotation_spread(T[rep == np.arange(K)])
    metrics["rotation_spread_deg"] = spread.tolist()
    metrics["rotation_axes_C"] = axes.tolist()
    metrics["translation_spread_m"] = np.std(T[:, :3, 3], axis=0).tolist()

    if K > 1 and n_distinct == 1:
        findings.append(f"all {K} poses are identical (within {p.duplicate_rotation_deg:g} deg and "
                        f"{1e3 * p.duplicate_translation_m:g} mm), so they give one board line")
        advice.append(f"capture {p.min_poses}-20 different poses over the board, tilted "
                      "+-20-30 deg about two tool axes and at several heights")
    elif n_distinct < p.min_poses:
        what = f"only {n_distinct} distinct pose{'s' if n_distinct != 1 else ''}"
        if n_distinct < K:
            what += f" ({K} given, {K - n_distinct} repeat{'s' if K - n_distinct != 1 else ''})"
        findings.append(f"too few poses: {what}; the extrinsic and board plane have 9 unknowns and "
                        f"each pose gives 2 constraints, so at least {p.min_poses} are needed")
        advice.append(f"add {p.min_poses - n_distinct} or more poses (the paper uses 20), "
                      "tilted +-20-30 deg about two tool axes")
    if n_distinct >= 2:
        if spread[0] < p.min_rotation_spread_deg:
            findings.append(f"all poses share one orientation (rotation spread {spread[0]:.1f} deg < "
                            f"{p.min_rotation_spread_deg:g} deg): every scan plane is parallel, so the "
                            "LiDAR's offset along its view cannot be told from the board's offset "
                            "and the extrinsic rotation is unobservable")
            advice.append("add poses tilted +-20-30 deg about two different tool axes "
                          "(e.g. about x_C and about y_C) and some yawed about the tool axis")
        elif spread[1] < p.min_rotation_spread_deg:
            a = axes[0]
            others = [describe_axis(axes[1]), describe_axis(axes[2])]
            findings.append(f"rotations are about one axis only ({describe_axis(a)}: {spread[0]:.1f} deg "
                            f"spread, {spread[1]:.1f} deg about any other, need "
                            f"{p.min_rotation_spread_deg:g}): translation along that axis is "
                            "unobservable, and if it is the scan-plane normal every scan plane is parallel")
            advice.append(f"add poses tilted +-20-30 deg about {others[0]} and about {others[1]}")
    if T_C_L_nominal is not None and n_distinct >= 2:
        nz = np.einsum("kij,j->ki", T[:, :3, :3], np.asarray(T_C_L_nominal)[:3, 2])
        ang = np.degrees(np.arccos(np.clip(np.abs(nz @ _mean_axis(nz)), 0.0, 1.0)))
        plane_spread = float(np.sqrt(np.mean(ang**2)))
        metrics["scan_plane_spread_deg"] = plane_spread
        if plane_spread < p.min_rotation_spread_deg and not any("parallel" in f for f in findings):
            findings.append(f"the scan planes are near-parallel (normals within {plane_spread:.1f} deg RMS, "
                            f"need {p.min_rotation_spread_deg:g}) for the nominal mount")
            advice.append("tilt the tool so that the scan plane itself tilts: rotate about the "
                          "LiDAR's in-plane axes, not about its scan-plane normal")
    return DiversityReport(not findings, findings, advice, metrics)


def _mean_axis(u: np.ndarray) -> np.ndarray:
    """Principal direction of sign-ambiguous unit vectors."""
    _, _, vt = np.linalg.svd(u, full_matrices=False)
    return vt[0]


def axis_spread_deg(u: np.ndarray) -> float:
    """RMS angle (deg) of sign-ambiguous unit vectors (rows) from their principal direction."""
    u = np.asarray(u, dtype=float)
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.abs(u @ _mean_axis(u)), 0.0, 1.0)))
    return float(np.sqrt(np.mean(ang**2)))


def jacobian_findings(sv: np.ndarray, weak: np.ndarray, sigma_t: np.ndarray, sigma_r_deg: np.ndarray,
                      params, names) -> tuple[list[str], list[str]]:
    """Findings from the Jacobian at the solution: an ill-conditioned or too uncertain fit."""
    findings, advice = [], []
    cond = float(sv[0] / max(sv[-1], 1e-300))
    bad_sigma = (np.max(sigma_t) > params.max_sigma_translation_m
                 or np.max(sigma_r_deg) > params.max_sigma_rotation_deg)
    if cond > params.max_condition or bad_sigma:
        order = np.argsort(-np.abs(weak))
        parts = [names[i] for i in order[:3] if abs(weak[i]) > 0.25]
        findings.append(
            f"the fit leaves {' / '.join(parts) or 'a direction'} poorly determined "
            f"(condition number {cond:.3g}, limit {params.max_condition:g}; 1-sigma translation "
            f"{1e3 * np.max(sigma_t):.2f} mm, rotation {np.max(sigma_r_deg):.3f} deg; limits "
            f"{1e3 * params.max_sigma_translation_m:g} mm, {params.max_sigma_rotation_deg:g} deg)")
        advice.append("add poses with larger tilts (+-25-35 deg) about two tool axes, mixing level "
                      "and fully tilted poses, and vary the yaw so the lines cross on the board")
    return findings, advice
