"""What a LiDAR hands out, independent of how it is read: sample blocks, its statistics, its
configuration (the C1 driver fills them; `devices.interfaces.Lidar` speaks in them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import protocol as P

LidarInfo = P.DeviceInfo
LidarHealth = P.Health
ScanMode = P.ScanMode


@dataclass(frozen=True)
class LidarConf:
    mode_count: int
    typical_mode: int
    modes: tuple[P.ScanMode, ...]


@dataclass
class SampleBlock:
    """Consecutive samples. `range_m` 0 means no return; `t` is host `time.monotonic()` seconds."""
    t: np.ndarray
    angle_deg: np.ndarray
    range_m: np.ndarray
    quality: np.ndarray
    start_flag: np.ndarray

    def __len__(self) -> int:
        return self.t.shape[0]

    def select(self, mask: np.ndarray) -> "SampleBlock":
        """The samples where `mask` is true."""
        return SampleBlock(self.t[mask], self.angle_deg[mask], self.range_m[mask], self.quality[mask],
                           self.start_flag[mask])

    @staticmethod
    def concat(blocks: list["SampleBlock"]) -> "SampleBlock":
        if len(blocks) == 1:
            return blocks[0]
        return SampleBlock(*(np.concatenate([getattr(b, f) for b in blocks])
                             for f in ("t", "angle_deg", "range_m", "quality", "start_flag")))


@dataclass(frozen=True)
class LidarStats:
    scanning: bool
    samples: int  # decoded since start_scan
    revolutions: int  # completed revolutions (start flags after the first)
    samples_per_s: float  # arrival rate over the last second
    rpm: float  # from the last few revolutions; 0 until two start flags were seen
    bytes_received: int
    dropped_bytes: int
    bad_nodes: int
    angle_rejects: int
    resyncs: int
    queue_overflow_samples: int  # dropped because nobody called read()
    error: str | None
    scan_mode: str = "standard"  # 'standard' or 'dense' (what the stream carries)
    bad_capsules: int = 0  # dense: rejected where a capsule was expected (sync, checksum, angle)
    checksum_errors: int = 0  # dense: of those, failed only the checksum
    dropped_capsules: int = 0  # dense: valid but undecodable (no contiguous successor, reset, step)
    implausible_samples: int = 0  # standard: dropped by plausibility.SampleCheck (the three below)
    range_spikes: int = 0  # standard: returns off both agreeing neighbours
    angle_jumps: int = 0  # standard: angles off the line of their neighbours
    false_starts: int = 0  # standard: start-of-revolution flags away from 0 deg
