"""Sweep capture -> raw point cloud in {B} (the paper's Section II-B, eq. 1).

Each LiDAR return is mapped with the robot pose at its own timestamp:
`x_B = T_B_C(t) · T_C_L · p_L`, where T_B_C(t) is interpolated from the ≈500 Hz robot state
stream (linear translation, slerp rotation; `core.geometry.interpolate_poses`). Samples
with no return, outside the sector, or outside the robot stream's time span are dropped.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from echogui.core import geometry
from echogui.core.errors import InputError
from echogui.core.sweep_capture import SweepCapture


@dataclass(frozen=True)
class ReconstructionParams:
    sector_deg: tuple[float, float] = geometry.SECTOR_DEG
    min_range_m: float = 0.05
    max_range_m: float = 12.0
    # LiDAR timestamps are taken on arrival at the host; a sample was measured this long
    # before its timestamp says (serial transfer + USB latency). Subtracted before lookup.
    latency_s: float = 0.0


@dataclass
class RawCloud:
    """The unfiltered cloud P_raw with what each point came from."""

    points: np.ndarray  # (N,3) metres in {B}
    sweep_index: np.ndarray  # (N,) int8
    t: np.ndarray  # (N,) s, the sample time used for the pose lookup
    angle_deg: np.ndarray
    range_m: np.ndarray
    counts: dict = field(default_factory=dict)  # what was dropped and why

    def __len__(self) -> int:
        return len(self.points)


def reconstruct(sweeps: SweepCapture | Mapping[str, np.ndarray], T_C_L: np.ndarray,
                params: ReconstructionParams = ReconstructionParams()) -> RawCloud:
    """Map every valid in-sector return of a sweep capture (or a mapping of its keys, such as a
    loaded SWEEPS.npz) into {B}."""
    sweeps = SweepCapture.from_arrays(sweeps)
    angle, rng, sweep = sweeps.angle_deg, sweeps.range_m, sweeps.sweep_index
    t = sweeps.lidar_t - params.latency_s
    n_total = angle.size

    has_return = geometry.valid_return_mask(rng, params.min_range_m, params.max_range_m)
    in_sector = geometry.sector_mask(angle, *params.sector_deg)
    keep = has_return & in_sector
    idx = np.flatnonzero(keep)

    T_B_C, in_time = geometry.interpolate_poses(t[idx], sweeps.robot_t, sweeps.robot_tcp_poses)
    idx = idx[in_time]
    T_B_C = T_B_C[in_time]

    # T_C_L is one transform: apply it once, then the per-sample robot pose.
    p_C = geometry.transform_points(T_C_L, geometry.polar_to_lidar_points(angle[idx], rng[idx]))
    points = geometry.transform_points(T_B_C, p_C)
    counts = {
        "samples": int(n_total),
        "no_return": int((~has_return).sum()),
        "outside_sector": int((has_return & ~in_sector).sum()),
        "outside_robot_time": int((~in_time).sum()),
        "points": int(idx.size),
    }
    return RawCloud(points, sweep[idx].astype(np.int8), t[idx], angle[idx], rng[idx], counts)


def write_raw_cloud(path: str | Path, cloud: RawCloud) -> None:
    from echogui.core.io import write_cloud_ply

    write_cloud_ply(path, cloud.points, attributes={
        "sweep_index": cloud.sweep_index.astype(np.int32),
        "t": cloud.t,
        "angle_deg": cloud.angle_deg,
        "range_m": cloud.range_m,
    })


def read_raw_cloud(path: str | Path) -> RawCloud:
    """Read a raw cloud PLY; attributes beyond positions are optional (outside tools)."""
    from echogui.core.io import read_cloud_ply

    pts, attrs = read_cloud_ply(path, what="raw cloud")
    n = len(pts)

    def attr(name, dtype, default):
        a = attrs.get(name)
        if a is None:
            return np.full(n, default, dtype=dtype)
        a = np.asarray(a).reshape(-1)
        if a.size != n:
            raise InputError(f"attribute '{name}' has {a.size} values for {n} points", path)
        return a.astype(dtype)

    return RawCloud(pts, attr("sweep_index", np.int8, 0), attr("t", float, np.nan),
                    attr("angle_deg", float, np.nan), attr("range_m", float, np.nan),
                    {"points": n})
