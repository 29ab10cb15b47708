"""Synthetic calibration captures: a finite flat board seen by a 2D LiDAR at known poses.

Used by the calibration tests and `benchmarks/calibration.py`, where the true extrinsic
must be known exactly. It is an analytic ray cast against two planes (the 600 x 900 mm
board and a floor well below it), not the simulated world of `devices.sim`: the point is
a ground truth that nothing else can perturb. The noise model is the simulator's default
from rplidar-c1.md (range sigma 2.0 mm + 0.2 % of range, angle jitter 0.05 deg, 1.5 %
dropouts, 1 % outliers of +-60 mm).

The poses are planned for the LiDAR first (its sector centre, -x_L, aimed at the board,
tilted about two axes, yawed, at several heights) and then turned into TCP poses through
the true T_C_L; that way any extrinsic, however odd, yields a capture that sees the board,
as a planner using the nominal mount would arrange on the real robot.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core.geometry import SECTOR_DEG, invert_T, make_T

STEP_DEG = 0.72  # the C1's angular resolution at 10 Hz


@dataclass(frozen=True)
class NoiseModel:
    range_sigma_m: float = 0.002
    range_sigma_frac: float = 0.002
    angle_sigma_deg: float = 0.05
    dropout_frac: float = 0.015
    outlier_frac: float = 0.01
    outlier_halfwidth_m: float = 0.06

    def range_sigma(self, r: np.ndarray) -> np.ndarray:
        return self.range_sigma_m + self.range_sigma_frac * np.asarray(r)


NOISELESS = NoiseModel(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Board:
    """A finite board whose surface is z = 0 of its own frame, centred on the frame origin,
    `size_m` along (x, y); a floor plane z_B = floor_z_m below it (None: nothing there)."""

    T_B_board: np.ndarray = field(default_factory=lambda: make_T(
        Rotation.from_euler("z", 8, degrees=True).as_matrix(), [0.45, 0.05, 0.02]))
    size_m: tuple[float, float] = (0.6, 0.9)
    floor_z_m: float | None = -0.75

    @property
    def normal_B(self) -> np.ndarray:
        return self.T_B_board[:3, 2].copy()

    @property
    def offset_m(self) -> float:
        """d of the plane n . x + d = 0 in {B}."""
        return float(-self.normal_B @ self.T_B_board[:3, 3])


def default_mount_T_C_L() -> np.ndarray:
    """The nominal mount: the LiDAR 8 cm beside and 5 cm behind the probe tip, its scan
    plane containing the tool axis, and its sector centre (-x_L) looking along +z_C."""
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # x_L=-z_C, y_L=y_C, z_L=x_C
    return make_T(R, [0.0, 0.08, -0.05])


def random_T_C_L(rng: np.random.Generator, max_offset_m: float = 0.15) -> np.ndarray:
    """Any rotation, and a translation up to `max_offset_m` from the TCP."""
    R = Rotation.random(random_state=rng).as_matrix()
    t = rng.uniform(-1.0, 1.0, 3)
    t *= rng.uniform(0.02, max_offset_m) / np.linalg.norm(t)
    return make_T(R, t)


def cast(origin_B: np.ndarray, dirs_B: np.ndarray, board: Board):
    """Ray cast (N,3) directions from per-ray origins (N,3). Returns (range (N,), surface (N,)
    with 1 = board, 2 = floor, 0 = nothing)."""
    n = board.normal_B
    c = board.T_B_board[:3, 3]
    denom = dirs_B @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((c - origin_B) @ n) / denom
    hit = origin_B + s[:, None] * dirs_B
    local = (hit - c) @ board.T_B_board[:3, :2]
    on_board = (s > 0) & np.all(np.abs(local) <= np.asarray(board.size_m) / 2, axis=1)
    rng_out = np.where(on_board, s, 0.0)
    surface = on_board.astype(np.int8)
    if board.floor_z_m is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            sf = (board.floor_z_m - origin_B[:, 2]) / dirs_B[:, 2]
        floor = ~on_board & (sf > 0) & np.isfinite(sf)
        rng_out = np.where(floor, sf, rng_out)
        surface[floor] = 2
    rng_out = np.where(rng_out <= 12.0, rng_out, 0.0)
    surface[rng_out == 0] = 0
    return rng_out, surface


def _sector_dirs_L(sector_deg, n=91) -> np.ndarray:
    a = np.radians(np.linspace(sector_deg[0], sector_deg[1], n))
    return np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)


def board_fraction(T_B_L: np.ndarray, board: Board, sector_deg=SECTOR_DEG) -> float:
    """Fraction of the sector's rays that hit the board (noise-free)."""
    d = _sector_dirs_L(sector_deg) @ T_B_L[:3, :3].T
    _, surface = cast(np.broadcast_to(T_B_L[:3, 3], d.shape), d, board)
    return float(np.mean(surface == 1))


def tilt_design(n: int, tilt_deg: float, rng: np.random.Generator, design: str = "ring") -> np.ndarray:
    """(n, 2) tilts (deg) about the two axes perpendicular to the LiDAR's sector centre.

    "ring": tilt directions a golden angle apart, a quarter of the poses nearly level and
    the rest at 80-100 % of `tilt_deg`. The distance from the LiDAR to the board along its
    view is told apart from the board offset only through how cos(tilt) varies over the
    poses, and a mix of level and fully tilted poses maximises that variance.
    "stratified": a scrambled stratified design over [-tilt, tilt]^2.
    """
    if design == "ring":
        az = np.radians(137.50776 * np.arange(n)) + rng.uniform(0, 2 * np.pi)
        mag = np.where(np.arange(n) % 4 == 0, rng.uniform(0.0, 0.15, n), rng.uniform(0.8, 1.0, n)) * tilt_deg
        return np.stack([mag * np.cos(az), mag * np.sin(az)], axis=1)
    if design == "stratified":
        side = int(np.ceil(np.sqrt(n)))
        cells = rng.permutation(side * side)[:n]
        tilts = np.stack([cells // side, cells % side], axis=1) + rng.uniform(0.15, 0.85, (n, 2))
        return (tilts / side * 2.0 - 1.0) * tilt_deg
    raise ValueError(f"unknown tilt design {design!r}")


def plan_lidar_poses(board: Board, n: int = 20, seed: int = 0, tilt_deg: float = 30.0,
                     height_m: tuple[float, float] = (0.25, 0.5), min_board_fraction: float = 0.65,
                     sector_deg=SECTOR_DEG, design: str = "ring") -> np.ndarray:
    """`n` LiDAR poses T_B_L over the board, diverse by construction.

    Tilts about the two axes perpendicular to the sector centre come from a scrambled 2D
    stratified design over [-tilt, tilt]^2 (so both axes are always excited), yaw spans a
    half-turn, heights span `height_m`. Each pose is re-drawn in position/yaw/height until
    the board fills `min_board_fraction` of the sector, so the board line dominates the
    floor line and RANSAC finds the board.
    """
    rng = np.random.default_rng(seed)
    tilts = tilt_design(n, tilt_deg, rng, design)
    # Base orientation: x_L along the board normal (so -x_L looks down at it).
    nB = board.normal_B
    y_L = board.T_B_board[:3, 0]
    base = np.stack([nB, y_L, np.cross(nB, y_L)], axis=1)
    poses = []
    for k in range(n):
        scale = 1.0
        for attempt in range(400):
            if attempt and attempt % 100 == 0:
                scale *= 0.85  # this tilt pair cannot see enough board: soften it
            yaw = rng.uniform(-90.0, 90.0)
            R = base @ Rotation.from_euler("xyz", [yaw, tilts[k, 0] * scale, tilts[k, 1] * scale],
                                           degrees=True).as_matrix()
            h = rng.uniform(*height_m)
            xy = rng.uniform(-0.5, 0.5, 2) * np.asarray(board.size_m) * 0.5
            # Place the LiDAR so that its sector centre meets the board near `xy`.
            centre_B = board.T_B_board[:3, :3] @ np.array([xy[0], xy[1], 0.0]) + board.T_B_board[:3, 3]
            look = -R[:, 0]
            origin = centre_B - look * (h / max(-(look @ nB), 0.3))
            T = make_T(R, origin)
            if board_fraction(T, board, sector_deg) >= min_board_fraction:
                poses.append(T)
                break
        else:
            raise RuntimeError(f"could not place pose {k} over the board")
    return np.stack(poses)


def simulate_capture(T_C_L: np.ndarray, board: Board | None = None, n_poses: int = 20, seed: int = 0,
                     noise: NoiseModel = NoiseModel(), revolutions: int = 5,
                     lidar_poses_B: np.ndarray | None = None, tilt_deg: float = 30.0,
                     design: str = "ring") -> dict:
    """A calibration capture in the contract's layout plus ground truth under `true_*` keys.

    Every revolution covers the full 360 deg at 0.72 deg steps from a random phase, as the
    C1 streams them; rays that hit nothing come back as range 0. Extra per-sample keys:
    `true_surface` (0 nothing, 1 board, 2 floor), `true_outlier` (bool), `true_range_m`.
    """
    board = board or Board()
    rng = np.random.default_rng(seed)
    if lidar_poses_B is None:
        lidar_poses_B = plan_lidar_poses(board, n_poses, seed=int(rng.integers(2**31)), tilt_deg=tilt_deg,
                                         design=design)
    T_B_L = np.asarray(lidar_poses_B, dtype=float)
    tcp = T_B_L @ invert_T(T_C_L)
    base_angles = np.arange(0.0, 360.0, STEP_DEG)
    pose_index, angles, ranges, true_r, surf, outl = [], [], [], [], [], []
    for k, T in enumerate(T_B_L):
        a = (base_angles[None, :] + rng.uniform(0, STEP_DEG, (revolutions, 1))).ravel() % 360.0
        a_true = a + rng.normal(0.0, noise.angle_sigma_deg, a.size)
        ar = np.radians(a_true)
        d = np.stack([np.cos(ar), np.sin(ar), np.zeros_like(ar)], axis=1) @ T[:3, :3].T
        r, s = cast(np.broadcast_to(T[:3, 3], d.shape), d, board)
        meas = r + rng.normal(0.0, 1.0, r.size) * noise.range_sigma(r)
        is_out = (rng.random(r.size) < noise.outlier_frac) & (r > 0)
        meas = np.where(is_out, r + rng.uniform(-1, 1, r.size) * noise.outlier_halfwidth_m, meas)
        drop = rng.random(r.size) < noise.dropout_frac
        meas = np.where((r > 0) & ~drop, meas, 0.0)
        pose_index.append(np.full(a.size, k, np.int32))
        angles.append(a)
        ranges.append(meas)
        true_r.append(r)
        surf.append(np.where(meas > 0, s, 0).astype(np.int8))
        outl.append(is_out & (meas > 0))
    ranges_all = np.concatenate(ranges)
    quality = np.where(ranges_all > 0, 47, 0).astype(np.uint8)
    return {
        "tcp_poses": tcp,
        "pose_index": np.concatenate(pose_index),
        "angle_deg": np.concatenate(angles),
        "range_m": ranges_all,
        "quality": quality,
        "true_T_C_L": np.asarray(T_C_L, dtype=float),
        "true_plane_normal_B": board.normal_B,
        "true_plane_offset_m": np.array(board.offset_m),
        "true_lidar_poses_B": T_B_L,
        "true_surface": np.concatenate(surf),
        "true_outlier": np.concatenate(outl),
        "true_range_m": np.concatenate(true_r),
    }


def expected_residual_rms(capture: dict, noise: NoiseModel, sample_mask: np.ndarray | None = None) -> float:
    """RMS point-to-plane residual the noise model alone produces on board returns.

    A range error moves a point along its ray, so it reaches the plane scaled by
    cos(ray, normal); angle jitter moves it across the ray by r * dtheta, scaled by the
    normal's component along the in-plane perpendicular. Outliers and non-board returns
    are excluded; `sample_mask` restricts to the samples actually used (e.g. the inliers).
    """
    keep = (capture["true_surface"] == 1) & ~capture["true_outlier"]
    if sample_mask is not None:
        keep &= sample_mask
    k = capture["pose_index"][keep]
    a = np.radians(capture["angle_deg"][keep])
    r = capture["true_range_m"][keep]
    R = capture["true_lidar_poses_B"][k, :3, :3]
    nL = np.einsum("nji,j->ni", R, capture["true_plane_normal_B"])  # normal in {L}, per sample
    along = np.abs(nL[:, 0] * np.cos(a) + nL[:, 1] * np.sin(a))
    across = np.abs(-nL[:, 0] * np.sin(a) + nL[:, 1] * np.cos(a))
    var = (noise.range_sigma(r) * along) ** 2 + (r * np.radians(noise.angle_sigma_deg) * across) ** 2
    return float(np.sqrt(var.mean()))
