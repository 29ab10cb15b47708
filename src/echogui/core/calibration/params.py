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
    # --- board returns by their consistency with the one board plane (selection.py)
    # Rounds of select -> solve after the first solve on the RANSAC lines (0: the lines
    # alone, as before). Three: the selection barely changes after the second.
    select_rounds: int = 3
    # ... fewer when a round changes the selection by at most this share of its returns
    # (0: only an identical one): on a clean board the second round moves 1-4 of ~20,000
    # returns and a third only costs time (0.28 -> 0.56 s CPU for calibrate() before this);
    # with clutter in view the second moves 20-300 of ~8,000 (> 0.1 %), so all three run.
    select_converged_share: float = 0.001
    # Band around the plane in robust sigmas (MAD) of the pose's range residual. 4, not 3:
    # the C1's sigma grows with range (2 mm + 0.2 %), so a pose's far returns sit at up to
    # 1.5x its median sigma; at 3 the band cut their tails and cost the clean scenario 5-10 %
    # (benchmarks/calibration.py); what 4 lets in of a table is for the tests below.
    select_sigma: float = 4.0
    select_min_scale_m: float = 0.0005
    # Other surfaces: planes in {B} seen clearly by >= 2 poses with `select_min_plane_returns`
    # each (fewer is a chance alignment of outliers and mixed pixels), then lines in one
    # pose with `select_min_surface_returns` (~3 deg of the sector at 5 revolutions), at most
    # `select_max_surfaces` of each, sought up to `select_surface_margin_deg` beyond the
    # sector's ends. A line within `select_min_surface_angle_deg` of the board's is parallel
    # to it (never inside its band).
    select_use_surfaces: bool = True
    select_min_plane_returns: int = 20
    select_min_surface_returns: int = 20
    select_max_surfaces: int = 4
    select_surface_margin_deg: float = 10.0
    select_min_surface_angle_deg: float = 3.0
    select_plane_iterations: int = 300
    # A board return is confused with another surface only near that surface's own returns:
    # a surface beyond the table (the bed top, 0.2 m from the board and 4 cm above the
    # table) must not cut a strip out of the board where its plane would cross it. (At a
    # fold, below, the table's side is the table's however far its clear returns are.)
    select_surface_reach_m: float = 0.10
    # A fold (the board resting on a table): along the board's stretch of the two planes'
    # line, the board's returns within `select_fold_reach_m` of it on one side, the table's
    # clear returns on the other (a share of `select_fold_purity` each). Then the band is
    # the table's on its side, the board's on the board's beyond `select_fold_margin_m`
    # (range noise moves a return by ~3 mm, the estimate's error a little more). Without it
    # a scan crossing the fold obliquely lost up to a quarter of its board returns, those at
    # the line's end, where they weigh most.
    select_fold_reach_m: float = 0.30
    select_fold_purity: float = 0.95
    select_fold_margin_m: float = 0.010
    # Local fit: a line through e(angle) over +-`select_window_deg` of board returns (all
    # revolutions) must stay within `select_local_sigma` standard errors and
    # `select_local_floor_m` of zero, in offset and in tilt over the window. It catches what
    # no surface model did: a fold crossed obliquely, the board's thickness step onto the
    # table, a warped board. The floor keeps a sensor's own slow range bias (incidence,
    # reflectivity; ~1 mm) from removing board returns once many revolutions average noise.
    select_local_sigma: float = 4.0
    select_window_deg: float = 2.0
    select_local_floor_m: float = 0.001
    # Mixed pixels: a footprint straddling the board's edge returns a range between the two
    # surfaces. rplidar-c1.md gives no beam width (the simulator's is 0.6 deg, samples are
    # 0.72 deg apart); 0.5 deg from where the board ends covers a beam up to 1 deg wide. A
    # wider margin costs the line ends, which carry most of each line's direction (1.0 deg:
    # 40 % further from the oracle fit in the clutter benchmark).
    edge_margin_deg: float = 0.5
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
