"""CalibrationResult and CALIBRATION.json (contract keys plus the report's extras)."""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from echogui.core.errors import InputError
from echogui.core.io import read_json, write_json_atomic

CONTRACT_KEYS = ("T_C_L", "rotvec_rad", "translation_m", "plane_normal_B", "plane_offset_m",
                 "per_pose_rms_m", "overall_rms_m", "sigma_translation_m", "sigma_rotation_deg",
                 "n_poses_used", "n_inliers", "degeneracy", "created_utc")


def utc_now() -> str:
    """ISO 8601 UTC time; honours SOURCE_DATE_EPOCH so that reruns can be byte-identical."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    t = float(epoch) if epoch and epoch.strip().lstrip("-").isdigit() else time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


@dataclass
class CalibrationResult:
    """Everything CALIBRATION.json holds. Per-pose lists have one entry per capture pose;
    `per_pose_rms_m[k]` is None for a pose that yielded no board line. `residuals_m` are the
    point-to-plane residuals of every inlier of the poses used (the histogram), with
    `residual_pose` naming each one's pose."""

    T_C_L: np.ndarray
    rotvec_rad: np.ndarray
    translation_m: np.ndarray
    plane_normal_B: np.ndarray
    plane_offset_m: float
    per_pose_rms_m: list
    overall_rms_m: float
    sigma_translation_m: np.ndarray
    sigma_rotation_deg: np.ndarray  # about the {C} axes
    n_poses_used: int
    n_inliers: int
    degeneracy: dict
    created_utc: str
    residuals_m: np.ndarray
    residual_pose: np.ndarray
    pose_inliers: list
    pose_used: list
    outlier_poses: list  # pose indices left out, sorted
    outlier_details: list  # [{"pose": k, "stage": "line" | "plane", "reason": str}], same order
    covariance: np.ndarray  # 6x6 over (rotation about {C} axes [rad], translation [m])
    solver: dict
    params: dict
    timings: dict = field(default_factory=dict)  # not saved: keeps files reproducible
    # Per pose (None: not judged against the plane): its sector returns split into board
    # (used), other surfaces, edge (mixed pixels) and scattered; see selection.PoseSelection.
    sample_selection: list = field(default_factory=list)
    # the calibration capture's index of each residual's return: the returns the fit used (the
    # rest of a used pose's sector was set aside), so a session reopened shows which
    residual_sample: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))

    def clutter_poses(self, min_share: float = 0.02) -> list[dict]:
        """Poses where other surfaces or the board's edges took at least `min_share` of the
        sector's returns: [{"pose", "share", "other_surfaces", "edge", "sector_returns"}]."""
        out = []
        for s in self.sample_selection or []:
            if not s or not s.get("sector_returns"):
                continue
            n = s["sector_returns"]
            share = (s["other_surfaces"] + s["edge"]) / n
            if share >= min_share:
                out.append({"pose": s["pose"], "share": share, "other_surfaces": s["other_surfaces"],
                            "edge": s["edge"], "sector_returns": n})
        return out

    def to_json(self) -> dict:
        return {
            "T_C_L": np.asarray(self.T_C_L).tolist(),
            "rotvec_rad": np.asarray(self.rotvec_rad).tolist(),
            "translation_m": np.asarray(self.translation_m).tolist(),
            "plane_normal_B": np.asarray(self.plane_normal_B).tolist(),
            "plane_offset_m": float(self.plane_offset_m),
            "per_pose_rms_m": [None if v is None else float(v) for v in self.per_pose_rms_m],
            "overall_rms_m": float(self.overall_rms_m),
            "sigma_translation_m": np.asarray(self.sigma_translation_m).tolist(),
            "sigma_rotation_deg": np.asarray(self.sigma_rotation_deg).tolist(),
            "n_poses_used": int(self.n_poses_used),
            "n_inliers": int(self.n_inliers),
            "degeneracy": self.degeneracy,
            "created_utc": self.created_utc,
            "pose_inliers": [int(v) for v in self.pose_inliers],
            "pose_used": [bool(v) for v in self.pose_used],
            "outlier_poses": [int(k) for k in self.outlier_poses],
            "outlier_details": self.outlier_details,
            "covariance_rot_trans": np.asarray(self.covariance).tolist(),
            "solver": self.solver,
            "params": self.params,
            "residuals_m": np.asarray(self.residuals_m).tolist(),
            "residual_pose": np.asarray(self.residual_pose).astype(int).tolist(),
            "residual_sample": np.asarray(self.residual_sample).astype(int).tolist(),
            "sample_selection": list(self.sample_selection),
        }

    @classmethod
    def from_json(cls, d: dict, path=None) -> "CalibrationResult":
        """Validate a CALIBRATION.json dict and build the result (InputError if invalid)."""
        missing = [k for k in CONTRACT_KEYS if k not in d]
        if missing:
            raise InputError(f"calibration is missing {', '.join(repr(k) for k in missing)}", path)
        T = _array(d, "T_C_L", (4, 4), path)
        R = T[:3, :3]
        err = np.abs(R.T @ R - np.eye(3)).max()
        if err > 1e-6 or np.linalg.det(R) < 0 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise InputError(f"'T_C_L' is not a rigid transform (rotation error {err:.2g})", path)
        _check_plausible(d, T, path)
        per_pose = d["per_pose_rms_m"]
        if not isinstance(per_pose, list) or any(
                v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)) for v in per_pose):
            raise InputError("'per_pose_rms_m' must be a list of numbers (null for unused poses)", path)
        _check_optional(d, path)
        residuals = np.asarray(d.get("residuals_m", []), dtype=float)
        if residuals.size and not np.all(np.isfinite(residuals)):
            raise InputError("'residuals_m' contains NaN or infinite values", path)
        for k in ("n_poses_used", "n_inliers"):
            if not isinstance(d[k], int) or isinstance(d[k], bool) or not 0 <= d[k] < 2 ** 63:
                raise InputError(f"'{k}' must be a non-negative integer", path)
        if not isinstance(d["degeneracy"], dict):
            raise InputError("'degeneracy' must be an object", path)
        cov = d.get("covariance_rot_trans")
        return cls(
            T_C_L=T,
            rotvec_rad=_array(d, "rotvec_rad", (3,), path),
            translation_m=_array(d, "translation_m", (3,), path),
            plane_normal_B=_array(d, "plane_normal_B", (3,), path),
            plane_offset_m=float(_array(d, "plane_offset_m", (), path)),
            per_pose_rms_m=list(per_pose),
            overall_rms_m=float(_array(d, "overall_rms_m", (), path)),
            sigma_translation_m=_array(d, "sigma_translation_m", (3,), path),
            sigma_rotation_deg=_array(d, "sigma_rotation_deg", (3,), path),
            n_poses_used=d["n_poses_used"],
            n_inliers=d["n_inliers"],
            degeneracy=d["degeneracy"],
            created_utc=str(d["created_utc"]),
            residuals_m=residuals,
            residual_pose=np.asarray(d.get("residual_pose", []), dtype=int),
            residual_sample=np.asarray(d.get("residual_sample", []), dtype=int),
            pose_inliers=list(d.get("pose_inliers", [])),
            pose_used=list(d.get("pose_used", [v is not None for v in per_pose])),
            outlier_poses=[int(k) for k in d.get("outlier_poses", [])],
            outlier_details=list(d.get("outlier_details", [])),
            covariance=np.full((6, 6), np.nan) if cov is None else np.asarray(cov, dtype=float),
            solver=dict(d.get("solver", {})),
            params=dict(d.get("params", {})),
            sample_selection=list(d.get("sample_selection", [])),
        )

    def summary(self) -> str:
        st = 1e3 * np.asarray(self.sigma_translation_m)
        sr = np.asarray(self.sigma_rotation_deg)
        K = len(self.per_pose_rms_m)
        text = (f"overall RMS {1e3 * self.overall_rms_m:.2f} mm over {self.n_inliers} points; "
                f"poses used {self.n_poses_used}/{K}; "
                f"sigma translation [{st[0]:.2f}, {st[1]:.2f}, {st[2]:.2f}] mm, "
                f"sigma rotation [{sr[0]:.3f}, {sr[1]:.3f}, {sr[2]:.3f}] deg; "
                f"translation [{', '.join(f'{1e3 * v:.1f}' for v in self.translation_m)}] mm")
        clutter = self.clutter_poses()
        if clutter:
            text += "\nreturns set aside as not the board: " + ", ".join(
                f"pose {c['pose']} {100 * c['share']:.0f} % ({c['other_surfaces']} on other surfaces, "
                f"{c['edge']} at its edges)" for c in clutter)
        if self.outlier_details:
            text += "\n" + "\n".join(f"  pose {o['pose']} not used ({o['stage']}): {o['reason']}"
                                     for o in self.outlier_details)
        return text


# The LiDAR is mounted on the probe holder: a calibration that puts it farther from the
# TCP than this is wrong (a file 100 m off once passed `reconstruct`).
MAX_LIDAR_OFFSET_M = 1.0


def _check_plausible(d: dict, T: np.ndarray, path) -> None:
    """T_C_L within reach of the tool, and the redundant rotvec/translation agreeing with it."""
    from scipy.spatial.transform import Rotation

    off = float(np.linalg.norm(T[:3, 3]))
    if off > MAX_LIDAR_OFFSET_M:
        raise InputError(f"'T_C_L' puts the LiDAR {off:.3g} m from the TCP (more than "
                         f"{MAX_LIDAR_OFFSET_M:g} m: not a calibration of a tool-mounted LiDAR)", path)
    t = _array(d, "translation_m", (3,), path)
    rv = _array(d, "rotvec_rad", (3,), path)
    dR = (Rotation.from_rotvec(rv).inv() * Rotation.from_matrix(T[:3, :3])).magnitude()
    if np.abs(t - T[:3, 3]).max() > 1e-6 or dR > 1e-6:
        raise InputError("'translation_m' / 'rotvec_rad' disagree with 'T_C_L' (an edited file?)", path)


def _check_optional(d: dict, path) -> None:
    """The report's optional fields, when present, have the types the app reads them as."""
    from echogui.core.io import typed

    typed(d, "created_utc", "str", path)
    for key in ("residuals_m",):
        typed(d, key, "numbers", path)
    for key in ("residual_pose", "residual_sample", "pose_inliers", "outlier_poses"):
        typed(d, key, "ints", path)
    used = typed(d, "pose_used", "list", path, default=[])
    if not all(isinstance(v, bool) for v in used):
        raise InputError("'pose_used' must be a list of true/false", path)
    details = typed(d, "outlier_details", "list", path, default=[])
    if not all(isinstance(o, dict) for o in details):
        raise InputError("'outlier_details' must be a list of objects", path)
    for key in ("solver", "params"):
        typed(d, key, "dict", path)
    cov = d.get("covariance_rot_trans")
    if cov is not None:
        try:
            c = np.asarray(cov, dtype=float)
        except (TypeError, ValueError):
            raise InputError("'covariance_rot_trans' must be a 6x6 array of numbers", path) from None
        if c.shape != (6, 6):
            raise InputError("'covariance_rot_trans' must be a 6x6 array of numbers", path)
    if len(d.get("residual_pose", [])) != len(d.get("residuals_m", [])):
        raise InputError("'residual_pose' and 'residuals_m' differ in length", path)
    sample = d.get("residual_sample", [])
    if sample and (len(sample) != len(d.get("residuals_m", [])) or min(sample) < 0):
        raise InputError("'residual_sample' must hold one capture index (>= 0) per residual", path)


def _array(d: dict, key: str, shape: tuple, path) -> np.ndarray:
    try:
        a = np.asarray(d[key], dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"'{key}' must be numeric", path) from None
    if a.shape != shape:
        raise InputError(f"'{key}' has shape {a.shape}, expected {shape}", path)
    if not np.all(np.isfinite(a)):
        raise InputError(f"'{key}' contains NaN or infinite values", path)
    return a


def save_calibration(path: str | Path, result: CalibrationResult) -> None:
    """Write CALIBRATION.json atomically."""
    write_json_atomic(path, result.to_json())


def load_calibration(path: str | Path) -> CalibrationResult:
    """Read and validate CALIBRATION.json; InputError names the file and what is wrong."""
    return CalibrationResult.from_json(read_json(path, "calibration file"), path)
