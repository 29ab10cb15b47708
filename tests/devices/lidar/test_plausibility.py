"""The plausibility check of standard nodes (devices.lidar.plausibility): spikes and jumps the
node format cannot see are dropped, real edges and mixed pixels kept, streaming unchanged."""

import time

import numpy as np

from echogui.devices.lidar import protocol as P
from echogui.devices.lidar.c1 import RPLidarC1
from echogui.devices.lidar.plausibility import CheckedNodeDecoder, SampleCheck
from echogui.devices.sim.c1_emulator import C1Emulator

N = 2000


def _stream(r, angle=None, start=None, quality=40):
    angle = (np.arange(len(r)) * 0.72 + 10.0) % 360 if angle is None else np.asarray(angle, float)
    start = np.r_[False, np.diff(angle) < 0] if start is None else start
    return P.encode_nodes(angle, r, np.where(np.asarray(r) > 0, quality, 0), start)


def _run(raw, chunk=None, **kw):
    dec = CheckedNodeDecoder(check=SampleCheck(**kw))
    chunk = chunk or len(raw)
    parts = [dec.feed(raw[i:i + chunk]) for i in range(0, len(raw), chunk)]
    parts.append(dec.flush())
    return P.Nodes.concat(parts), dec.check.counters


def _wall(n=N, seed=0, r0=1.0, slope_m=0.0):
    """A surface seen with the C1's noise (2 mm + 0.2 %): flat, or ranges rising along it."""
    rng = np.random.default_rng(seed)
    r = r0 + slope_m * np.arange(n)
    return r + rng.normal(0, 0.002 + 0.002 * r)


def test_clean_noisy_surfaces_lose_nothing():
    for r in (_wall(r0=0.4), _wall(r0=3.0, seed=1), _wall(r0=0.5, slope_m=0.003, seed=2),
              _wall(r0=2.0, slope_m=-0.0008, seed=3)):
        out, c = _run(_stream(r))
        assert c.dropped == 0 and len(out) == N - 1  # (the decoder holds the very last node)


def test_spikes_are_dropped_wherever_they_stand_out():
    for r0, slope in ((0.4, 0.0), (3.0, 0.0), (0.6, 0.001)):  # near, far, a slope out to 2.6 m
        r = _wall(r0=r0, slope_m=slope)
        hit = np.arange(50, N - 50, 97)
        r[hit] += np.where(np.arange(hit.size) % 2, 0.2, -0.1)  # high-byte hits: >= 64 mm
        r[hit + 3] *= 1.025  # a low-byte hit well above the threshold (10 mm + 1.0 %)
        r[hit + 3] += 0.02
        out, c = _run(_stream(r))
        kept = set((out.offset // P.NODE_SIZE).tolist())
        assert not kept & set(hit.tolist()) and not kept & set((hit + 3).tolist())
        assert c.range_spikes == 2 * hit.size and c.dropped == 2 * hit.size
        assert len(out) == N - 1 - 2 * hit.size  # nothing else lost


def test_edges_mixed_pixels_corners_and_dropouts_are_kept():
    r = _wall(r0=1.0)
    r[500:] += 0.5  # a depth edge, far
    r[1000:] -= 0.04  # a small one (40 mm, neighbours disagree by about 3 sigma of it)
    r[1200] = r[1199] + 0.2  # a mixed pixel between two surfaces: an edge there
    r[1201:] += 0.4
    r[1400:1600] += 0.004 * np.arange(200)  # a corner: a slope starting at 1400
    r[1600:] += 0.8
    r[::41] = 0.0  # dropouts
    out, c = _run(_stream(r))
    assert c.dropped == 0 and len(out) == N - 1


def test_a_spike_beside_a_dropout_is_still_dropped():
    r = _wall(r0=1.0)
    r[300], r[301] = 0.0, r[301] + 0.3  # the left neighbour has no return
    r[600], r[601] = r[600] + 0.3, 0.0  # the right one
    out, c = _run(_stream(r))
    assert c.range_spikes == 2 and not {301, 600} & set((out.offset // P.NODE_SIZE).tolist())


def test_angle_jumps_and_false_starts_are_dropped_not_their_neighbours():
    angle = (np.arange(N) * 0.72 + 10.0) % 360
    start = np.r_[False, np.diff(angle) < 0]
    bad_a = np.array([200, 800, 1300])
    angle[bad_a] += np.array([0.5, -0.4, 1.2])  # each passes the decoder's step check
    bad_s = np.array([420, 1700])
    start[bad_s] = True  # S flipped on mid-revolution
    out, c = _run(_stream(_wall(r0=1.0), angle=angle, start=start))
    kept = set((out.offset // P.NODE_SIZE).tolist())
    assert c.angle_jumps == 3 and c.false_starts == 2 and c.range_spikes == 0
    assert not kept & (set(bad_a.tolist()) | set(bad_s.tolist())) and len(out) == N - 1 - 5
    assert out.start_flag.sum() == start.sum() - 2  # the true starts (at 0 deg) stay


def test_decisions_do_not_depend_on_how_reads_split_the_stream():
    r = _wall(r0=1.0)
    r[::53] += 0.3
    raw = _stream(r)
    whole, c1 = _run(raw)
    for chunk in (1, 3, 5, 7, 64, 4096):
        part, c2 = _run(raw, chunk=chunk)
        assert np.array_equal(part.offset, whole.offset) and np.array_equal(part.dist_q2, whole.dist_q2)
        assert c2 == c1


def test_streaming_holds_two_nodes_and_the_end_of_a_stream_does_not_wait():
    chk = SampleCheck()
    raw = _stream(_wall(r0=1.0, n=10))
    nodes, _ = P.decode_nodes(raw)
    got = []
    for k in range(len(nodes)):
        got.append(len(chk.feed(P.Nodes(*(f[k:k + 1] for f in (nodes.angle_q6, nodes.dist_q2, nodes.quality,
                                                                   nodes.start_flag, nodes.offset))))))
        assert chk.pending == min(k + 1, 2)  # one node in, one node out, two behind
    assert got == [0, 0] + [1] * 8
    assert len(chk.feed(P.Nodes.empty())) == 0 and chk.pending == 2  # nothing new: nothing decided
    assert len(chk.flush()) == 2 and chk.pending == 0  # the end: the held ones come out
    assert len(chk.flush()) == 0


def test_the_driver_drops_spikes_and_counts_them(tmp_path):
    class Spiky:  # a circular room at 1.5 m with every 101st return 0.3 m off
        def __init__(self):
            self.k = 0

        def __call__(self, t_emit):
            idx = np.arange(self.k, self.k + len(t_emit))
            self.k += len(t_emit)
            angle = (idx % 500) * 0.72
            r = 1.5 + 0.0005 * np.sin(idx)
            r = np.where(idx % 101 == 50, r + 0.3, r)
            return angle, r, np.full(len(idx), 40, np.uint8), idx % 500 == 0

    with C1Emulator(tmp_path / "ttyC1", Spiky(), spinup_s=0.1) as emu, RPLidarC1(emu.path) as dev:
        dev.start_scan()
        got, t0 = [], time.monotonic()
        while sum(map(len, got)) < 3000 and time.monotonic() - t0 < 6:
            b = dev.read(0.3)
            if b is not None:
                got.append(b)
        st = dev.stats()
        dev.stop_scan()
    r = np.concatenate([b.range_m for b in got])
    t = np.concatenate([b.t for b in got])
    assert r.size >= 3000 and np.all(np.abs(r - 1.5) < 0.01)  # no spike got through
    assert np.all(np.diff(t) > 0)
    assert st.implausible_samples == st.range_spikes >= 25 and st.angle_jumps == st.false_starts == 0
    # the timestamps keep the sample grid across a dropped sample: 200 us apart, 400 us over one
    dt = np.diff(t)
    assert abs(np.median(dt) - 200e-6) < 5e-6 and np.mean(np.abs(dt[dt > 300e-6] - 400e-6) < 20e-6) > 0.8
