"""C1 stream corruption: random bytes and real frames with bytes flipped, inserted or deleted,
fed to the driver's decoders (standard nodes, dense capsules) in random chunk sizes.

A decoded sample is right when it comes from a unit (node, capsule) the corruption left
intact and equals what the clean stream decodes to there; anything else emitted is wrong.
Hangs: a feed that takes over HANG_S. Memory growth: traced memory at the end of a run over
what it was after its first tenth (outputs are counted, not kept), beyond MEMORY_SLACK_B.
"""

from __future__ import annotations

import time
import tracemalloc

import numpy as np

from echogui.devices.lidar import protocol as P

HANG_S = 2.0
MEMORY_SLACK_B = 1 << 20
RATIOS = (0.001, 0.01, 0.1)
KINDS = ("flipped", "inserted", "deleted")


def node_stream(n: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    angle = (np.arange(n) * 0.72 + rng.uniform(0, 360)) % 360
    r = rng.uniform(0.2, 8.0, n)
    r[rng.random(n) < 0.02] = 0.0
    q = np.where(r > 0, rng.integers(10, 63, n), 0)
    return P.encode_nodes(angle, r, q, np.r_[False, np.diff(angle) < 0])


def capsule_stream(n: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    m = max(2, n // P.CAPSULE_SAMPLES)
    angle = (np.arange(m * P.CAPSULE_SAMPLES) * 0.72 + rng.uniform(0, 360)) % 360
    r = rng.uniform(0.2, 8.0, angle.size)
    return P.encode_capsules(angle[::P.CAPSULE_SAMPLES], r, np.arange(m) == 0)


def corrupt(raw: bytes, ratio: float, kind: str, rng, unit: int):
    """(corrupted bytes, new offset of each original unit, or -1 where the corruption hit it)."""
    a = np.frombuffer(raw, np.uint8)
    k = int(round(a.size * ratio))
    starts = np.arange(0, a.size - unit + 1, unit)
    ends = starts + unit
    if kind == "flipped":
        pos = np.sort(rng.choice(a.size, k, replace=False))
        out = a.copy()
        out[pos] ^= rng.integers(1, 256, k, dtype=np.uint8)
        damaged = np.searchsorted(pos, ends, "left") > np.searchsorted(pos, starts, "left")
        new = starts
    elif kind == "inserted":  # np.insert puts a byte before index p: inside a unit when s < p < s+unit
        pos = np.sort(rng.integers(0, a.size + 1, k))
        out = np.insert(a, pos, rng.integers(0, 256, k, dtype=np.uint8))
        damaged = np.searchsorted(pos, ends, "left") > np.searchsorted(pos, starts, "right")
        new = starts + np.searchsorted(pos, starts, "right")
    else:
        pos = np.sort(rng.choice(a.size, k, replace=False))
        out = np.delete(a, pos)
        damaged = np.searchsorted(pos, ends, "left") > np.searchsorted(pos, starts, "left")
        new = starts - np.searchsorted(pos, starts, "left")
    return out.tobytes(), np.where(damaged, -1, new).astype(np.int64)


def _feed_all(decoder, data: bytes, rng, on_out) -> tuple[int, float, int, int]:
    """Feed `data` in random chunks of 1..4096 bytes: (exceptions, longest feed s, memory
    growth B, samples emitted); `on_out(result)` sees each output."""
    exceptions, longest, emitted = 0, 0.0, 0
    tracemalloc.start()
    early = None
    pos, n = 0, len(data)
    while pos < n:
        size = int(rng.integers(1, 4097))
        chunk = data[pos:pos + size]
        pos += size
        t0 = time.perf_counter()
        try:
            out = decoder.feed(chunk)
        except Exception:  # noqa: BLE001 - counted: a decoder must never raise on bytes
            exceptions += 1
            out = None
        longest = max(longest, time.perf_counter() - t0)
        if out is not None:
            emitted += len(out)
            on_out(out)
        if early is None and pos >= n // 10:
            early = tracemalloc.get_traced_memory()[0]
    growth = tracemalloc.get_traced_memory()[0] - (early or 0)
    tracemalloc.stop()
    return exceptions, longest, max(growth, 0), emitted


def _reference(decoder_cls, raw: bytes, unit: int) -> dict:
    out = decoder_cls().feed(raw)
    if decoder_cls is P.NodeDecoder:
        return {int(o) // unit: (int(a), int(d), int(q)) for o, a, d, q in
                zip(out.offset, out.angle_q6, out.dist_q2, out.quality)}
    k = P.CAPSULE_SAMPLES  # capsule_offset has one entry per capsule, i.e. per k samples
    return {int(o) // unit: list(zip(out.angle_q6[i * k:(i + 1) * k].tolist(), out.dist_mm[i * k:(i + 1) * k].tolist()))
            for i, o in enumerate(out.capsule_offset.tolist())}


def _judge(decoder_cls, new_offsets, ref, unit, in_place: bool = False):
    """A function counting the wrong samples of one decoder output: [wrong, of them wrong in
    the distance alone]. The second is counted where bytes kept their places (flips): a node
    whose angle and quality are right but whose distance is not was hit in the two distance
    bytes, which no check of the standard format covers (no decoder can refuse it)."""
    where = {int(o): u for u, o in enumerate(new_offsets) if o >= 0}
    wrong = [0, 0]
    if decoder_cls is P.NodeDecoder:
        def judge(out):
            for o, a, d, q in zip(out.offset.tolist(), out.angle_q6.tolist(), out.dist_q2.tolist(),
                                  out.quality.tolist()):
                u = where.get(o)
                if u is None or ref.get(u) != (a, d, q):
                    wrong[0] += 1
                    r = ref.get(o // unit) if in_place and o % unit == 0 else None
                    wrong[1] += r is not None and r[0] == a and r[2] == q and r[1] != d
    else:
        k = P.CAPSULE_SAMPLES

        def judge(out):
            a, d = out.angle_q6.tolist(), out.dist_mm.tolist()
            for i, o in enumerate(out.capsule_offset.tolist()):
                got = list(zip(a[i * k:(i + 1) * k], d[i * k:(i + 1) * k]))
                u = where.get(o)
                want = ref.get(u) if u is not None else None
                wrong[0] += len(got) if want is None else sum(g != w for g, w in zip(got, want))
    return judge, wrong


def run(scale: float = 1.0, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    rows = []
    n_random = int(1_000_000 * scale)
    for name, cls in (("nodes", P.NodeDecoder), ("capsules", P.CapsuleDecoder)):
        junk = rng.integers(0, 256, n_random, dtype=np.uint8).tobytes()
        exc, longest, growth, emitted = _feed_all(cls(), junk, rng, lambda out: None)
        rows.append({"decoder": name, "input": f"{n_random} random bytes", "ratio": None, "exceptions": exc,
                     "hangs": int(longest > HANG_S), "longest_feed_ms": 1e3 * longest,
                     "memory_growth_B": growth, "emitted": emitted, "wrong": emitted, "wrong_pct": None})
    n_samples = int(200_000 * scale)
    for name, cls, make, unit in (("nodes", P.NodeDecoder, node_stream, P.NODE_SIZE),
                                  ("capsules", P.CapsuleDecoder, capsule_stream, P.CAPSULE_SIZE)):
        raw = make(n_samples, seed)
        ref = _reference(cls, raw, unit)
        for ratio in RATIOS:
            for kind in KINDS:
                data, new = corrupt(raw, ratio, kind, rng, unit)
                judge, wrong = _judge(cls, new, ref, unit, in_place=kind == "flipped")
                exc, longest, growth, emitted = _feed_all(cls(), data, rng, judge)
                rows.append({"decoder": name, "input": f"{kind} {100 * ratio:g} %", "ratio": ratio,
                             "exceptions": exc, "hangs": int(longest > HANG_S), "longest_feed_ms": 1e3 * longest,
                             "memory_growth_B": growth, "emitted": emitted, "wrong": wrong[0],
                             "wrong_pct": 100.0 * wrong[0] / max(emitted, 1),
                             "distance_only_pct": 100.0 * wrong[1] / max(emitted, 1)})
    worst_low = max(r["wrong_pct"] for r in rows if r["ratio"] == 0.001)
    targets = {
        "C1 exceptions": (sum(r["exceptions"] for r in rows), 0),
        "C1 hangs": (sum(r["hangs"] for r in rows), 0),
        "C1 runs with memory growth": (sum(r["memory_growth_B"] > MEMORY_SLACK_B for r in rows), 0),
        "C1 wrong samples at 0.1 % corruption (worst %)": (round(worst_low, 4), 0.1),
    }
    return {"rows": rows, "targets": targets}


def report(res: dict) -> list[str]:
    lines = [f"{'decoder':9s} {'input':22s} {'emitted':>9s} {'wrong':>8s} {'wrong %':>8s} {'exc':>4s} "
             f"{'hang':>4s} {'max feed ms':>11s} {'mem +KB':>8s}"]
    for r in res["rows"]:
        wp = "-" if r["wrong_pct"] is None else f"{r['wrong_pct']:.3f}"
        lines.append(f"{r['decoder']:9s} {r['input']:22s} {r['emitted']:9d} {r['wrong']:8d} {wp:>8s} "
                     f"{r['exceptions']:4d} {r['hangs']:4d} {r['longest_feed_ms']:11.2f} "
                     f"{r['memory_growth_B'] / 1024:8.1f}")
    for r in res["rows"]:
        if r["decoder"] == "nodes" and r["input"] == "flipped 0.1 %":
            lines.append(f"  nodes, flipped 0.1 %: {r['distance_only_pct']:.3f} % of the samples are wrong in the "
                         "distance alone, which the standard format does not check: no decoder can refuse them")
    return lines
