"""Point sets for display: a stable decimation, and a uniform sample of a growing stream."""

from __future__ import annotations

import numpy as np


def decimate(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """A fixed-seed random subset (stable between frames, unlike striding a growing array)."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(points) <= max_points:
        return points
    idx = np.random.default_rng(seed).choice(len(points), size=max_points, replace=False)
    idx.sort()
    return points[idx]


class StreamSample:
    """A uniform random sample of every point streamed so far (reservoir sampling), kept in a
    preallocated buffer, so an update costs the same however long the sweep has run."""

    def __init__(self, capacity: int, seed: int = 0):
        self._buf = np.empty((int(capacity), 3))
        self._seed = seed
        self.clear()

    def clear(self) -> None:
        self.n = 0  # points in the sample
        self.seen = 0  # points streamed
        self._rng = np.random.default_rng(self._seed)

    @property
    def points(self) -> np.ndarray:
        return self._buf[:self.n]

    def add(self, points: np.ndarray) -> None:
        pts = np.asarray(points, float).reshape(-1, 3)
        res, n, cap = self._buf, self.n, len(self._buf)
        k = min(cap - n, len(pts))
        if k > 0:
            res[n:n + k] = pts[:k]
            self.n = n + k
        rest, seen = pts[k:], self.seen + k
        if len(rest):
            # point i of the rest (the (seen+i+1)-th overall) enters with probability cap/(seen+i+1)
            n_total = seen + np.arange(1, len(rest) + 1)
            slot = (self._rng.random(len(rest)) * n_total).astype(np.int64)
            take = slot < cap
            res[slot[take]] = rest[take]
        self.seen += len(pts)
