"""The sweep capture: the two linear sweeps' LiDAR samples and the robot's pose stream on one
clock (the contract's SWEEPS.npz, whose keys and checks are `core.io.SWEEP_CAPTURE`).

One type for everything that makes or reads one: the acquisition and the offline simulator
build it, `core.reconstruction.reconstruct` and the live view map it into {B}, the session
saves and loads it. It is a read-only mapping of the contract's keys as well, so it is
written as the contract file as it stands (`np.savez(path, **capture)`) and code written
against the arrays of a loaded .npz reads it unchanged.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True, eq=False)
class SweepCapture(Mapping):
    robot_t: np.ndarray  # (M,) s, the robot state's time stamps (≈500 Hz)
    robot_tcp_poses: np.ndarray  # (M,4,4) T_B_C(t)
    lidar_t: np.ndarray  # (N,) s, each LiDAR sample's time stamp
    angle_deg: np.ndarray  # (N,) θ
    range_m: np.ndarray  # (N,) r; 0 or NaN = no return
    quality: np.ndarray  # (N,) uint8
    sweep_index: np.ndarray  # (N,) int8, which sweep (0, 1)

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> "SweepCapture":
        """From any mapping of the contract keys (a loaded .npz, a dict), in the contract's
        dtypes; extra keys are left out."""
        if isinstance(arrays, cls):
            return arrays
        return cls(robot_t=np.asarray(arrays["robot_t"], float),
                   robot_tcp_poses=np.asarray(arrays["robot_tcp_poses"], float),
                   lidar_t=np.asarray(arrays["lidar_t"], float), angle_deg=np.asarray(arrays["angle_deg"], float),
                   range_m=np.asarray(arrays["range_m"], float), quality=np.asarray(arrays["quality"], np.uint8),
                   sweep_index=np.asarray(arrays["sweep_index"], np.int8))

    @property
    def n_samples(self) -> int:
        return int(self.lidar_t.shape[0])

    # the Mapping of the contract keys
    def __getitem__(self, key: str) -> np.ndarray:
        if key not in KEYS:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(KEYS)

    def __len__(self) -> int:
        return len(KEYS)


KEYS = tuple(f.name for f in fields(SweepCapture))
