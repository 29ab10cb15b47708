"""Decoding speed and robustness of the C1 decoders: standard nodes (against the `rplidar`
package) and dense capsules.

Run: .venv/bin/python benchmarks/lidar_decode.py [--nodes N]
Standard nodes: samples/s for a whole buffer and for 4 KB reads (best of 5), the same for
`rplidar`'s own per-node decoding of the same bytes, and, on a stream with 0.1 % random bytes
inserted, the share of intact nodes recovered and of wrong samples emitted.
Targets: >= 20 M samples/s whole, >= 5 M samples/s in 4 KB reads (also with the driver's
plausibility check after the decoder), >= 99.5 % recovered, <= 0.3 % wrong.
Dense capsules (N samples, 40 per capsule): samples/s whole and in 4 KB reads (best of 5); with
0.1 % inserted bytes (one capsule in 12 hit), the share of intact capsules recovered and of
wrong capsules emitted. Each hit capsule also costs the intact one before it, which cannot be
decoded without its successor (the SDK drops it too), so ~92 % is the expectation.
Targets: >= 20 M samples/s whole, >= 5 M samples/s in 4 KB reads, >= 90 % recovered, 0 wrong.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from echogui.devices.lidar import protocol as P
from echogui.devices.lidar.plausibility import CheckedNodeDecoder


def synthetic_stream(n: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    angle = (np.arange(n) * 0.72 + rng.uniform(0, 360)) % 360
    r = 1.5 + 0.02 * np.sin(np.radians(7 * angle)) + rng.normal(0, 0.002, n)
    r[rng.random(n) < 0.015] = 0.0
    q = np.where(r > 0, 47, 0)
    start = np.r_[False, np.diff(angle) < 0]
    return P.encode_nodes(angle, r, q, start)


def insert_garbage(raw: bytes, ratio: float, seed: int, unit: int = P.NODE_SIZE):
    """Stream with random bytes inserted; returns it and the new offsets of intact units
    (nodes, or capsules with `unit=84`)."""
    rng = np.random.default_rng(seed)
    arr = np.frombuffer(raw, np.uint8)
    pos = np.sort(rng.integers(0, arr.size, int(round(arr.size * ratio))))
    out = np.insert(arr, pos, rng.integers(0, 256, pos.size, dtype=np.uint8)).tobytes()
    starts = np.arange(0, arr.size, unit)
    shift = np.searchsorted(pos, starts, side="right")
    intact = np.searchsorted(pos, starts + unit - 1, side="right") == shift
    return out, (starts + shift)[intact]


def ours(raw: bytes, chunk: int) -> tuple[float, P.Nodes]:
    dec = P.NodeDecoder()
    t = time.perf_counter()
    parts = [dec.feed(raw[i:i + chunk]) for i in range(0, len(raw), chunk)]
    out = P.Nodes.concat(parts)
    return time.perf_counter() - t, out


def checked(raw: bytes, chunk: int) -> tuple[float, P.Nodes]:
    """The driver's path in standard mode: the decoder, then the plausibility check."""
    dec = CheckedNodeDecoder()
    t = time.perf_counter()
    parts = [dec.feed(raw[i:i + chunk]) for i in range(0, len(raw), chunk)] + [dec.flush()]
    out = P.Nodes.concat(parts)
    return time.perf_counter() - t, out


def dense_stream(n: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    m = n // P.CAPSULE_SAMPLES
    angle = (np.arange(m * P.CAPSULE_SAMPLES) * 0.72 + rng.uniform(0, 360)) % 360
    r = 1.5 + 0.02 * np.sin(np.radians(7 * angle)) + rng.normal(0, 0.002, angle.size)
    r[rng.random(angle.size) < 0.015] = 0.0
    return P.encode_capsules(angle[::P.CAPSULE_SAMPLES], r, np.arange(m) == 0)


def ours_dense(raw: bytes, chunk: int) -> tuple[float, P.DenseSamples]:
    dec = P.CapsuleDecoder()
    t = time.perf_counter()
    parts = [dec.feed(raw[i:i + chunk]) for i in range(0, len(raw), chunk)]
    out = P.DenseSamples.concat(parts)
    return time.perf_counter() - t, out


def dense_report(n: int) -> None:
    raw = dense_stream(n)
    dt, out = best(lambda: ours_dense(raw, len(raw)))
    print(f"dense, whole buffer ({len(raw) / 1e6:.1f} MB): {len(out) / dt / 1e6:6.1f} M samples/s"
          f"  (target >= 20)")
    dt4, out4 = best(lambda: ours_dense(raw, 4096))
    print(f"dense, 4 KB reads:                  {len(out4) / dt4 / 1e6:6.1f} M samples/s"
          f"  (target >= 5)")
    corrupted, intact = insert_garbage(raw, 0.001, seed=1, unit=P.CAPSULE_SIZE)
    for label, chunk in (("whole", len(corrupted)), ("4 KB reads", 4096)):
        dtc, got = ours_dense(corrupted, chunk)
        caps = np.unique(got.capsule_offset)
        good = np.isin(caps, intact)
        print(f"dense, 0.1 % inserted bytes, {label:10s}: recovered "
              f"{100 * good.sum() / intact.size:.2f} % of {intact.size} intact capsules "
              f"(target >= 90), wrong "
              f"{(~good).sum()} of {caps.size} emitted (target 0), "
              f"{len(got) / dtc / 1e6:.2f} M samples/s")


def rplidar_package(raw: bytes) -> tuple[float, int]:
    """rplidar 0.9.2's own decoding: `_process_scan` per 5-byte node, as its iterator does."""
    from rplidar import RPLidarException, _process_scan
    t = time.perf_counter()
    n = 0
    for i in range(0, len(raw) - 4, P.NODE_SIZE):
        try:
            _process_scan(raw[i:i + P.NODE_SIZE])
            n += 1
        except RPLidarException:
            pass
    return time.perf_counter() - t, n


def best(fn, reps=5):
    runs = [fn() for _ in range(reps)]
    return min(runs, key=lambda r: r[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=1_000_000)
    args = ap.parse_args()
    raw = synthetic_stream(args.nodes)
    n = args.nodes

    dt, out = best(lambda: ours(raw, len(raw)))
    print(f"ours, whole buffer ({len(raw) / 1e6:.1f} MB): {len(out) / dt / 1e6:6.1f} M samples/s"
          f"  (target >= 20)")
    dt4, out4 = best(lambda: ours(raw, 4096))
    print(f"ours, 4 KB reads:                  {len(out4) / dt4 / 1e6:6.1f} M samples/s"
          f"  (target >= 5)")
    dtk, outk = best(lambda: checked(raw, 4096))
    print(f"ours + plausibility check, 4 KB reads: {len(outk) / dtk / 1e6:6.1f} M samples/s"
          f"  (the driver's path; target >= 5; {len(out4) - len(outk)} of {len(out4)} dropped)")
    m = min(n, 200_000)
    dtr, nr = best(lambda: rplidar_package(raw[:m * P.NODE_SIZE]), reps=2)
    print(f"rplidar 0.9.2 _process_scan:       {nr / dtr / 1e6:6.2f} M samples/s"
          f"  (ours is {len(out) / dt / (nr / dtr):.0f}x whole, {len(out4) / dt4 / (nr / dtr):.0f}x"
          " in 4 KB reads)")

    corrupted, intact = insert_garbage(raw, 0.001, seed=1)
    for label, chunk in (("whole", len(corrupted)), ("4 KB reads", 4096)):
        dtc, got = ours(corrupted, chunk)
        good = np.isin(got.offset, intact)
        print(f"0.1 % inserted bytes, {label:10s}: recovered {100 * good.sum() / intact.size:.3f} %"
              f" of {intact.size} intact nodes (target >= 99.5), wrong "
              f"{100 * (~good).sum() / len(got):.3f} % of {len(got)} emitted (target <= 0.3),"
              f" {len(got) / dtc / 1e6:.2f} M samples/s")

    dense_report(n)


if __name__ == "__main__":
    main()
