"""C1 stream corruption: random bytes and real frames with bytes flipped, inserted or deleted,
fed to the driver's decoders in random chunk sizes: standard nodes as the driver emits them
(`plausibility.CheckedNodeDecoder`: the decoder, then the plausibility check), the bare node
decoder for comparison, and dense capsules.

Real frames (standard nodes): what a C1 sends in the app, from the simulator: half a
calibration over the board, half the chest sweeps (devices.sim.capture, default noise model:
outliers, mixed pixels and dropouts included), N_STREAMS streams of 2 x 10^5 samples (seeds
seed .. seed+4) pooled per row: 10^6 samples, whose wrong count at 0.1 % corruption (about
900) is known to a few per cent; each stream's own rate is printed too. Dense capsules: random
ranges (their checksum covers every byte), one stream of 2 x 10^5.

Wrong: a sample emitted whose angle or distance differs from the true one, i.e. what the
clean stream decodes to at the node or capsule the sample's bytes start at (any difference:
both are integers of the format's quantum, 1/64 deg and 0.25 mm); a sample from bytes where
no node or capsule starts is wrong. A sample right in both but wrong only in its quality or
start flag is counted apart ("meta"). Lost: true samples not emitted.
Hangs: a feed that takes over HANG_S of CPU time, or over HANG_WALL_S of wall time (the
decoders are pure computations: no I/O, no locks; on a loaded machine at nice 15 a feed's wall
time is mostly waiting for a core). Memory growth: traced memory at the end of a run over
what it was after its first tenth (outputs are counted, not kept), beyond MEMORY_SLACK_B.
"""

from __future__ import annotations

import time
import tracemalloc

import numpy as np

from echogui.devices.lidar import protocol as P
from echogui.devices.lidar.plausibility import CheckedNodeDecoder

HANG_S = 2.0
HANG_WALL_S = 20.0
NOISE_SIGMA_Q2 = (2.0 * 4, 0.002)  # the C1's range noise, 2 mm + 0.2 % of the range, in q2 (0.25 mm)
MEMORY_SLACK_B = 1 << 20
RATIOS = (0.001, 0.01, 0.1)
N_STREAMS = 5  # independent real-frame streams (seeds seed .. seed+4) pooled in each node row
KINDS = ("flipped", "inserted", "deleted")


def node_stream(n: int, seed: int, model=None) -> bytes:
    """n samples of real frames (see the module docstring) as standard nodes; `model`: the
    simulator's C1Model (its default noise model if None)."""
    from echogui.devices.sim.capture import SimOptions, simulate_calibration, simulate_sweeps
    from echogui.devices.sim.sensor import C1Model

    half = n // 2
    m = C1Model() if model is None else model
    cal, _ = simulate_calibration(SimOptions(seed=seed, model=m, revolutions=max(0.1, half / (20 * 500))))
    sweeps, _ = simulate_sweeps(SimOptions(seed=seed, model=m, speed_m_s=0.05 if n - half > 40_000 else 0.5))
    a = np.concatenate([cal["angle_deg"][:half], sweeps.angle_deg[:n - half]])
    r = np.concatenate([cal["range_m"][:half], sweeps.range_m[:n - half]])
    q = np.concatenate([cal["quality"][:half], sweeps.quality[:n - half]])
    start = np.r_[False, (np.diff(a) < -180) & (a[1:] < 1.0)]  # the wraps (not the jumps between poses)
    return P.encode_nodes(a, r, q, start)


def capsule_stream(n: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    m = max(2, n // P.CAPSULE_SAMPLES)
    angle = (np.arange(m * P.CAPSULE_SAMPLES) * 0.72 + rng.uniform(0, 360)) % 360
    r = rng.uniform(0.2, 8.0, angle.size)
    return P.encode_capsules(angle[::P.CAPSULE_SAMPLES], r, np.arange(m) == 0)


def corrupt(raw: bytes, ratio: float, kind: str, rng, unit: int):
    """(corrupted bytes, new offset of each original unit's first byte, whether the corruption
    hit the unit)."""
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
    return out.tobytes(), new.astype(np.int64), damaged


def _feed_all(decoder, data: bytes, rng, on_out) -> tuple[int, tuple[float, float], int, int]:
    """Feed `data` in random chunks of 1..4096 bytes: (exceptions, longest feed (CPU s, wall
    s), memory growth B, samples emitted); `on_out(result)` sees each output."""
    exceptions, longest, longest_wall, emitted = 0, 0.0, 0.0, 0
    tracemalloc.start()
    early = None
    pos, n = 0, len(data)
    while pos < n:
        size = int(rng.integers(1, 4097))
        chunk = data[pos:pos + size]
        pos += size
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            out = decoder.feed(chunk)
        except Exception:  # noqa: BLE001 - counted: a decoder must never raise on bytes
            exceptions += 1
            out = None
        longest = max(longest, time.thread_time() - c0)
        longest_wall = max(longest_wall, time.perf_counter() - t0)
        if out is not None:
            emitted += len(out)
            on_out(out)
        if early is None and pos >= n // 10:
            early = tracemalloc.get_traced_memory()[0]
    if hasattr(decoder, "flush"):  # the end of the stream: what the check still holds
        out = decoder.flush()
        emitted += len(out)
        on_out(out)
    growth = tracemalloc.get_traced_memory()[0] - (early or 0)
    tracemalloc.stop()
    return exceptions, (longest, longest_wall), max(growth, 0), emitted


def _reference(decoder_cls, raw: bytes, unit: int) -> dict:
    """What the clean stream decodes to, by unit: nodes (angle, distance, quality, start),
    capsules [(angle, distance)] * 40."""
    if decoder_cls is not P.CapsuleDecoder:
        out = P.NodeDecoder().feed(raw)
        return {int(o) // unit: (int(a), int(d), int(q), bool(s)) for o, a, d, q, s in
                zip(out.offset, out.angle_q6, out.dist_q2, out.quality, out.start_flag)}
    out = decoder_cls().feed(raw)
    k = P.CAPSULE_SAMPLES  # capsule_offset has one entry per capsule, i.e. per k samples
    return {int(o) // unit: list(zip(out.angle_q6[i * k:(i + 1) * k].tolist(), out.dist_mm[i * k:(i + 1) * k].tolist()))
            for i, o in enumerate(out.capsule_offset.tolist())}


def _judge(decoder_cls, new_offsets, ref, unit):
    """A function counting the samples of one decoder output: [wrong, of them wrong in the
    distance alone (angle right), right but wrong in quality or start flag, right, wrong
    beyond the noise]. A node whose angle is right but whose distance is not was hit in its two
    distance bytes, which no check of the standard format covers; beyond the noise: wrong in
    the angle, or in the distance by more than 3 sigma of the C1's range noise (2 mm + 0.2 %)."""
    where = {int(o): u for u, o in enumerate(new_offsets.tolist())}
    counts = [0, 0, 0, 0, 0]
    if decoder_cls is not P.CapsuleDecoder:
        def judge(out):
            for o, a, d, q, s in zip(out.offset.tolist(), out.angle_q6.tolist(), out.dist_q2.tolist(),
                                     out.quality.tolist(), out.start_flag.tolist()):
                u = where.get(o)
                r = ref.get(u) if u is not None else None
                if r is None or r[0] != a or r[1] != d:
                    counts[0] += 1
                    dist_only = r is not None and r[0] == a
                    counts[1] += dist_only
                    counts[4] += not dist_only or abs(d - r[1]) > 3 * (NOISE_SIGMA_Q2[0] + NOISE_SIGMA_Q2[1] * r[1])
                elif r[2] != q or r[3] != s:
                    counts[2] += 1
                else:
                    counts[3] += 1
    else:
        k = P.CAPSULE_SAMPLES

        def judge(out):
            a, d = out.angle_q6.tolist(), out.dist_mm.tolist()
            for i, o in enumerate(out.capsule_offset.tolist()):
                got = list(zip(a[i * k:(i + 1) * k], d[i * k:(i + 1) * k]))
                u = where.get(o)
                want = ref.get(u) if u is not None else None
                bad = len(got) if want is None else sum(g != w for g, w in zip(got, want))
                counts[0] += bad
                counts[4] += bad
                counts[3] += len(got) - bad
    return judge, counts


class _Tapped(CheckedNodeDecoder):
    """The driver's path, keeping the bare decoder's last output (`last_bare`) on the way."""

    def __init__(self):
        super().__init__()
        self.bare, self.last_bare = 0, P.Nodes.empty()

    def feed(self, data: bytes) -> P.Nodes:
        self.last_bare = self.decoder.feed(data)
        self.bare += len(self.last_bare)
        return self.check.feed(self.last_bare)

    def flush(self) -> P.Nodes:
        self.last_bare = P.Nodes.empty()
        return super().flush()


def run(scale: float = 1.0, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    rows = []
    n_random = int(1_000_000 * scale)
    for name, cls in (("nodes", CheckedNodeDecoder), ("capsules", P.CapsuleDecoder)):
        junk = rng.integers(0, 256, n_random, dtype=np.uint8).tobytes()
        exc, longest, growth, emitted = _feed_all(cls(), junk, rng, lambda out: None)
        rows.append({"decoder": name, "input": f"{n_random} random bytes", "ratio": None, "exceptions": exc,
                     **_timing(longest),
                     "memory_growth_B": growth, "emitted": emitted, "wrong": emitted, "wrong_pct": None})
    n_samples = int(200_000 * scale)
    bare_rows = []
    # The node rows pool N_STREAMS streams: one stream's wrong count at 0.1 % (about 180
    # samples) moved by +-15 % between corruption draws, as much as the 0.1 % target's margin.
    node_streams = [node_stream(n_samples, seed + k) for k in range(N_STREAMS)]
    raw_caps = capsule_stream(n_samples, seed)
    for name, unit in (("nodes", P.NODE_SIZE), ("capsules", P.CAPSULE_SIZE)):
        raws = node_streams if unit == P.NODE_SIZE else [raw_caps]
        cls = P.CapsuleDecoder if unit == P.CAPSULE_SIZE else P.NodeDecoder
        refs = [_reference(cls, raw, unit) for raw in raws]
        samples = sum(len(ref) for ref in refs) * (P.CAPSULE_SAMPLES if unit == P.CAPSULE_SIZE else 1)
        for ratio in RATIOS:
            for kind in KINDS:
                pooled = {"exc": 0, "cpu": 0.0, "wall": 0.0, "growth": 0, "emitted": 0, "c": np.zeros(5, int),
                          "bare": 0, "c_bare": np.zeros(5, int), "dropped": 0, "draws": []}
                for raw, ref in zip(raws, refs):
                    data, new, _ = corrupt(raw, ratio, kind, rng, unit)
                    judge, c = _judge(cls, new, ref, unit)
                    on_out = judge
                    if unit == P.NODE_SIZE:  # the driver's path, and the bare decoder inside it
                        judge_bare, c_bare = _judge(cls, new, ref, unit)
                        dec = _Tapped()

                        def on_out(out, judge=judge, judge_bare=judge_bare, dec=dec):
                            judge(out)
                            judge_bare(dec.last_bare)
                    else:
                        dec = cls()
                    exc, (cpu, wall), growth, emitted = _feed_all(dec, data, rng, on_out)
                    pooled["exc"] += exc
                    pooled["cpu"], pooled["wall"] = max(pooled["cpu"], cpu), max(pooled["wall"], wall)
                    pooled["growth"] = max(pooled["growth"], growth)
                    pooled["emitted"] += emitted
                    pooled["c"] += c
                    pooled["draws"].append(100.0 * c[0] / max(emitted, 1))
                    if unit == P.NODE_SIZE:
                        pooled["bare"] += dec.bare
                        pooled["c_bare"] += c_bare
                        pooled["dropped"] += dec.check.counters.dropped
                common = {"input": f"{kind} {100 * ratio:g} %", "ratio": ratio, "exceptions": pooled["exc"],
                          **_timing((pooled["cpu"], pooled["wall"])), "memory_growth_B": pooled["growth"]}
                rows.append({"decoder": name, **common, **_counts(pooled["c"].tolist(), pooled["emitted"], samples),
                             "draws_pct": pooled["draws"]})
                if unit == P.NODE_SIZE:
                    rows[-1]["implausible"] = pooled["dropped"]
                    bare_rows.append({"decoder": "bare nodes", **common,
                                      **_counts(pooled["c_bare"].tolist(), pooled["bare"], samples)})
    rows += bare_rows
    from echogui.devices.sim.sensor import C1Model

    rows.append(_clean_drops(node_streams[0], rng, "clean"))
    good_only = node_stream(n_samples, seed, C1Model(outlier_p=0.0, mixed_pixel_p=0.0))
    rows.append(_clean_drops(good_only, rng, "clean, no outliers/mixed"))
    worst_low = max(r["wrong_pct"] for r in rows if r["ratio"] == 0.001 and r["decoder"] != "bare nodes")
    targets = {
        "C1 exceptions": (sum(r["exceptions"] for r in rows), 0),
        "C1 hangs": (sum(r["hangs"] for r in rows), 0),
        "C1 runs with memory growth": (sum(r["memory_growth_B"] > MEMORY_SLACK_B for r in rows), 0),
        "C1 wrong samples at 0.1 % corruption (worst %)": (round(worst_low, 4), 0.1),
    }
    return {"rows": rows, "targets": targets}


def _timing(longest: tuple[float, float]) -> dict:
    cpu, wall = longest
    return {"hangs": int(cpu > HANG_S or wall > HANG_WALL_S), "longest_feed_ms": 1e3 * cpu,
            "longest_feed_wall_ms": 1e3 * wall}


def _counts(c: list, emitted: int, samples: int) -> dict:
    return {"emitted": emitted, "wrong": c[0], "wrong_pct": 100.0 * c[0] / max(emitted, 1),
            "distance_only_pct": 100.0 * c[1] / max(emitted, 1), "meta_pct": 100.0 * c[2] / max(emitted, 1),
            "beyond_noise_pct": 100.0 * c[4] / max(emitted, 1),
            "lost_pct": 100.0 * (samples - c[2] - c[3]) / max(samples, 1)}


def _clean_drops(raw: bytes, rng, what: str) -> dict:
    """The driver's path on clean real frames: what the plausibility check drops there. With
    the default noise model that includes its outliers (1 %, up to 60 mm off) and mixed pixels;
    without them, every sample dropped was a good one."""
    dec = CheckedNodeDecoder()
    exc, longest, growth, emitted = _feed_all(dec, raw, rng, lambda out: None)
    n = len(raw) // P.NODE_SIZE
    c = dec.check.counters
    return {"decoder": "nodes", "input": what, "ratio": 0.0, "exceptions": exc, **_timing(longest),
            "memory_growth_B": growth, "emitted": emitted, "wrong": 0,
            "wrong_pct": 0.0, "implausible": c.dropped, "dropped_pct": 100.0 * c.dropped / max(n, 1),
            "lost_pct": 100.0 * (n - emitted) / n}


def report(res: dict) -> list[str]:
    lines = [f"{'decoder':10s} {'input':22s} {'emitted':>9s} {'wrong':>8s} {'wrong %':>8s} {'dist %':>7s} "
             f"{'meta %':>7s} {'>3σ %':>7s} {'lost %':>7s} {'dropped':>7s} {'exc':>4s} {'hang':>4s} "
             f"{'max feed ms':>11s} {'(wall)':>8s} {'mem +KB':>8s}"]

    def pct(r, k):
        return "-" if r.get(k) is None else f"{r[k]:.3f}"
    for r in res["rows"]:
        lines.append(f"{r['decoder']:10s} {r['input']:22s} {r['emitted']:9d} {r['wrong']:8d} {pct(r, 'wrong_pct'):>8s} "
                     f"{pct(r, 'distance_only_pct'):>7s} {pct(r, 'meta_pct'):>7s} {pct(r, 'beyond_noise_pct'):>7s} "
                     f"{pct(r, 'lost_pct'):>7s} "
                     f"{r.get('implausible', '-')!s:>7s} {r['exceptions']:4d} {r['hangs']:4d} "
                     f"{r['longest_feed_ms']:11.2f} {r.get('longest_feed_wall_ms', 0):8.0f} "
                     f"{r['memory_growth_B'] / 1024:8.1f}")
    for r in res["rows"]:
        if r["decoder"] == "nodes" and r.get("ratio") == 0.001 and r.get("draws_pct"):
            lines.append(f"  nodes {r['input']}: wrong % of each of the {len(r['draws_pct'])} streams pooled: "
                         + ", ".join(f"{d:.3f}" for d in r["draws_pct"]))
    for r in res["rows"]:
        if r["input"].startswith("clean"):
            lines.append(f"  {r['input']}: the plausibility check dropped {r['implausible']} of "
                         f"{r['emitted'] + r['implausible']} samples ({r['dropped_pct']:.3f} %)")
    lines.append("  nodes: as the driver emits them (decoder + plausibility check); bare nodes: the decoder alone; "
                 "wrong: angle or distance differs from the true sample; dist %: of them, angle right and distance "
                 "wrong (the two bytes no check of the format covers); meta %: right but quality or start flag wrong; "
                 ">3σ %: wrong in the angle or by more than 3 sigma of the range noise; "
                 "dropped: samples the plausibility check dropped; max feed ms: CPU time of the longest feed "
                 "(its wall time beside)")
    return lines
