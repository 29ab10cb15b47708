"""Parameters of the LiDAR-TCP calibration, with the reasons behind the defaults."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from echogui.core.errors import InputError
from echogui.core.geometry import SECTOR_DEG


@dataclass(frozen=True)
class CalibrationParams:
    # --- which returns are used (the paper keeps theta in [135, 225] deg)
    sector_deg: tuple[float, float] = SECTOR_DEG
    min_range_m: float = 0.05  # the C1's rated minimum
    max_range_m: float = 12.0
    # --- per-pose board line
    seed: int = 0
    ransac_iterations: int = 200
    # ~3 sigma of the C1's range noise at 0.7 m (2 mm + 0.2 %): keeps the board's own
    # noise and rejects a floor or wall line, which is centimetres away.
    ransac_threshold_m: float = 0.010
    min_line_inliers: int = 30
    min_line_fraction: float = 0.30
    max_line_rms_m: float = 0.006
    # --- robust solve
    # Cauchy scale: about 2 sigma of the point noise, where Cauchy keeps ~90 % efficiency
    # on Gaussian noise yet all but ignores the 60 mm outliers.
    f_scale_m: float = 0.005
    # "range": refine the paper's point-to-plane solution with range residuals
    # (r / cos incidence), the sensor's own error, whose Jacobian carries no noise; the
    # point-to-plane estimate is biased by ~2 sigma along weak directions because range
    # noise moves points along their rays (errors in variables). "plane": stop at the
    # paper's point-to-plane solution.
    refine: str = "range"
    covariance: str = "sandwich"  # or "gauss-newton"
    init_points_per_pose: int = 4
    init_accept_factor: float = 4.0
    initial_T_C_L: tuple | None = None  # optional guess, tried first
    nominal_T_C_L: tuple | None = None  # lets the diversity check test scan-plane parallelism
    # --- outlier poses after the fit
    outlier_pose_factor: float = 3.0
    outlier_pose_min_rms_m: float = 0.004
    max_outlier_rounds: int = 3
    # --- pose diversity / degeneracy
    min_poses: int = 6
    duplicate_rotation_deg: float = 0.5
    duplicate_translation_m: float = 0.002
    min_rotation_spread_deg: float = 5.0
    max_condition: float = 1.0e3
    max_sigma_translation_m: float = 0.005
    max_sigma_rotation_deg: float = 0.5
    # BLAS threads during the solve: its matrices are ~10^4 x 10, where threading only
    # costs (10-20x slower on a loaded 2-core machine). None leaves BLAS alone.
    blas_threads: int | None = 1

    def __post_init__(self):
        lo, hi = self.sector_deg
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            raise InputError(f"sector must be two increasing angles in degrees, got {lo:g} {hi:g}")
        if self.refine not in ("range", "plane"):
            raise InputError(f"refine must be 'range' or 'plane', got {self.refine!r}")
        if self.covariance not in ("sandwich", "gauss-newton"):
            raise InputError(f"covariance must be 'sandwich' or 'gauss-newton', got {self.covariance!r}")
        for name in ("ransac_threshold_m", "f_scale_m", "max_line_rms_m", "min_range_m"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be positive")
        if self.min_poses < 3:
            raise InputError("min_poses must be at least 3")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["sector_deg"] = list(self.sector_deg)
        for k in ("initial_T_C_L", "nominal_T_C_L"):
            if d[k] is not None:
                d[k] = np.asarray(d[k], dtype=float).tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CalibrationParams":
        known = {f for f in cls.__dataclass_fields__}
        kw = {k: v for k, v in d.items() if k in known}
        if "sector_deg" in kw:
            kw["sector_deg"] = tuple(float(x) for x in kw["sector_deg"])
        for k in ("initial_T_C_L", "nominal_T_C_L"):
            if kw.get(k) is not None:
                kw[k] = tuple(map(tuple, np.asarray(kw[k], dtype=float)))
        return cls(**kw)
