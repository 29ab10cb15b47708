"""What the standard 5-byte node format cannot check: a plausibility check of decoded samples.

The node format checks S/S-bar and C and nothing else: a flipped byte in a node's two distance
bytes, or in the angle bits that keep the decoder's step check, gives a well-formed node with a
wrong value. A sample's neighbours in the same revolution can tell: the head turns at a steady
rate (about 0.72 deg a sample) and a surface is continuous at that spacing. `SampleCheck` drops

- a range spike, with the threshold T = `spike_m` + `spike_rel` * range (10 mm + 1.0 % of the
  range: 5 sigma of the C1's range noise, sigma about 2 mm + 0.2 % of the range; a return's
  distance from its neighbours' mean has 1.2 sigma, so noise alone crosses it in about 3 of
  10^4 clean returns, 6 sigma let through a third more of the hits). A return is a spike when it is more than T from both its nearest
  returns on either side while those two agree within T (a lone spike); or, on a slope, when
  the lines through the two returns on each side and the chord between its neighbours all
  agree where it is (no edge or corner there) and it is more than T off all three; or when it
  lies outside its neighbours' range by T more than they differ and on neither side's line (a
  spike beside an edge). A real depth edge has neighbours that disagree and a return on either
  side of it lies on that side's line; a mixed pixel lies between its neighbours; a corner lies
  on both lines: all are kept;
- an angle jump: five nodes contiguous in the stream whose outer pairs' lines agree within
  `angle_tol_deg`, the middle one off both (so the one that jumped is this one, not a
  neighbour);
- a false start: the start-of-revolution flag (S, one bit pair of the node's first byte) on a
  node whose angle is not within `start_window_deg` of 0.

Each node is decided when the two after it have arrived (two samples, 0.4 ms, of delay);
`flush()` (or `check(..., final=True)`) decides the held ones without them (kept unless their
start flag is false). Neighbours are used only where they have returns and lie within
`max_span_deg`; a node without them (the first nodes of a stream, beside gaps and dropouts) is
kept. Decisions depend only on neighbouring nodes, never on how reads split the stream. Dense
capsules need none of this: their checksum covers every byte.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from . import protocol as P

_FULL = P.ANGLE_Q6_FULL_TURN
_HALF = _FULL // 2


@dataclass
class CheckCounters:
    samples_in: int = 0
    samples_out: int = 0
    range_spikes: int = 0  # returns that disagree with both agreeing neighbours
    angle_jumps: int = 0  # angles off the line of their neighbours
    false_starts: int = 0  # start flags away from 0 deg

    @property
    def dropped(self) -> int:
        return self.range_spikes + self.angle_jumps + self.false_starts


def select(nodes: P.Nodes, idx) -> P.Nodes:
    """The nodes at `idx` (a mask, indices or a slice)."""
    return P.Nodes(*(getattr(nodes, f.name)[idx] for f in fields(P.Nodes)))


def _centred(d: np.ndarray) -> np.ndarray:
    """Angle differences (q6) into [-180, 180) deg."""
    return (d + _HALF) % _FULL - _HALF


@dataclass
class SampleCheck:
    """Streaming plausibility check of decoded standard nodes (see the module docstring)."""

    spike_m: float = 0.010
    spike_rel: float = 0.010
    angle_tol_deg: float = 0.15
    start_window_deg: float = 5.0
    max_span_deg: float = 3.0
    counters: CheckCounters = field(default_factory=CheckCounters)

    def __post_init__(self) -> None:
        self._tol_q6 = self.angle_tol_deg * 64.0
        self._start_q6 = self.start_window_deg * 64.0
        self._span_q6 = self.max_span_deg * 64.0
        self.reset()

    def reset(self) -> None:
        """Forget the stream (a new scan starts)."""
        self._tail = P.Nodes.empty()  # up to 4 nodes: the last 2 decided + the undecided (<= 2)
        self._decided = 0  # how many of the tail are decided

    @property
    def pending(self) -> int:
        """Nodes received, not yet decided (they wait for their right neighbours)."""
        return len(self._tail) - self._decided

    def check(self, nodes: P.Nodes, final: bool = False) -> tuple[P.Nodes, np.ndarray]:
        """(the nodes now decided, in order; which of them are plausible). `final`: decide the
        held nodes too, without their right neighbours (the end of a stream, or a pause in it):
        they are kept unless their start flag is false."""
        self.counters.samples_in += len(nodes)
        if not len(nodes) and (not final or not self.pending):
            return P.Nodes.empty(), np.zeros(0, bool)
        w = P.Nodes.concat([self._tail, nodes]) if len(self._tail) else nodes
        h, n = self._decided, len(w)
        u = max(h, n - _AHEAD)  # the first node still undecided after the rules below
        keep = self._judge(w, h, u)
        if final and u < n:
            a = w.angle_q6[u:].astype(np.int64)
            none = np.zeros(n - u, bool)
            keep = np.concatenate([keep, self._count(~self._start_ok(a, w.start_flag[u:]), none, none)])
            u = n
        self._keep_tail(w, u)
        return select(w, slice(h, u)), keep

    def feed(self, nodes: P.Nodes, final: bool = False) -> P.Nodes:
        """The plausible nodes of those now decided (see `check`)."""
        decided, keep = self.check(nodes, final)
        return decided if keep.all() else select(decided, keep)

    def flush(self) -> P.Nodes:
        """`feed` of nothing, deciding the held nodes."""
        return self.feed(P.Nodes.empty(), final=True)

    def _keep_tail(self, w: P.Nodes, u: int) -> None:
        ts = max(0, u - _BEHIND)
        self._tail = select(w, np.arange(ts, len(w)))  # a copy: no view into the last buffer
        self._decided = u - ts

    # -- the rules -------------------------------------------------------------------------------
    def _start_ok(self, a: np.ndarray, s: np.ndarray) -> np.ndarray:
        return ~s | (np.abs(_centred(a)) <= self._start_q6)

    def _count(self, false_start, jump, spike) -> np.ndarray:
        c = self.counters
        c.false_starts += int(np.count_nonzero(false_start))
        c.angle_jumps += int(np.count_nonzero(jump & ~false_start))
        c.range_spikes += int(np.count_nonzero(spike & ~jump & ~false_start))
        keep = ~(false_start | jump | spike)
        c.samples_out += int(np.count_nonzero(keep))
        return keep

    def _judge(self, w: P.Nodes, h: int, u: int) -> np.ndarray:
        """Plausibility of nodes w[h:u] (each has two nodes after it in w)."""
        if u <= h:
            return np.zeros(0, bool)
        a = w.angle_q6.astype(np.int64)
        d = w.dist_q2.astype(np.float64)
        off = w.offset
        start = w.start_flag[h:u]
        if h < _BEHIND:  # the start of a stream: no returns before it
            pad = _BEHIND - h
            a, d = np.r_[np.zeros(pad, np.int64), a], np.r_[np.zeros(pad), d]
            off = np.r_[np.full(pad, -(1 << 40), np.int64), off]
            h, u = h + pad, u + pad

        def at(k):  # the neighbours k nodes after (before, k < 0) each judged node
            return slice(h + k, u + k)

        ai, di = a[at(0)], d[at(0)]
        false_start = ~self._start_ok(ai, start)

        def near(aj, dj, ak, dk):  # node j before k, both returns, at most max_span apart in angle
            s = _centred(ak - aj)
            return (s > 0) & (s <= self._span_q6) & (dj > 0) & (dk > 0)

        a1, a2, b1, b2 = a[at(-1)], a[at(-2)], a[at(1)], a[at(2)]
        d1, d2, e1, e2 = d[at(-1)], d[at(-2)], d[at(1)], d[at(2)]
        # The nearest return on each side (a dropout next to a node is skipped).
        lp, rp = d1 > 0, e1 > 0
        dp, ap = np.where(lp, d1, d2), np.where(lp, a1, a2)
        dn, an = np.where(rp, e1, e2), np.where(rp, b1, b2)
        thr = self.spike_m * P.DIST_Q2_PER_M + self.spike_rel * 0.5 * (dp + dn)
        three = near(ap, dp, ai, di) & near(ai, di, an, dn)
        # Off both neighbours, which agree with each other: a lone spike.
        spike = three & (np.abs(di - dp) > thr) & (np.abs(di - dn) > thr) & (np.abs(dn - dp) <= thr)
        # On a slope (neighbours apart): five nodes in a row whose lines through the two on
        # each side and the chord between the neighbours all agree where the middle one is (no
        # edge or corner between them), the middle one off all three.
        five = three & lp & rp & near(a2, d2, a1, d1) & near(b1, e1, b2, e2)
        left, right, mid = 2 * dp - d2, 2 * dn - e2, 0.5 * (dp + dn)
        smooth = five & (np.abs(left - right) <= 2 * thr) & (np.abs(mid - 0.5 * (left + right)) <= thr)
        spike |= smooth & (np.abs(di - mid) > thr) & (np.abs(di - left) > thr) & (np.abs(di - right) > thr)
        # Far outside its neighbours (by T more than they differ), on neither side's line: a
        # spike beside an edge or on a steep slope (a high-byte hit is 64 mm or more off).
        gap = np.abs(dn - dp)
        outside = np.maximum(np.minimum(dp, dn) - di, di - np.maximum(dp, dn))
        lined = (lp & near(a2, d2, a1, d1) & (np.abs(di - left) <= thr)) | (
            rp & near(b1, e1, b2, e2) & (np.abs(di - right) <= thr))
        spike |= three & (outside > thr + gap) & ~lined

        # Angle jumps: five contiguous nodes whose outer lines agree, the middle one off them.
        contiguous = off[at(2)] - off[at(-2)] == 4 * P.NODE_SIZE
        la = a1 + _centred(a1 - a2)
        ra = b1 - _centred(b2 - b1)
        step = _centred(b1 - a1)
        lines = contiguous & (step > 0) & (step <= self._span_q6) & (np.abs(_centred(la - ra)) <= self._tol_q6)
        jump = lines & (np.abs(_centred(ai - la)) > self._tol_q6) & (np.abs(_centred(ai - ra)) > self._tol_q6)
        return self._count(false_start, jump, spike)


_AHEAD, _BEHIND = 2, 2  # neighbours a node is judged with, on each side


class CheckedNodeDecoder:
    """A standard-scan byte stream to plausible samples: `protocol.NodeDecoder`, then
    `SampleCheck` (what the C1 driver emits in standard mode)."""

    def __init__(self, decoder: P.NodeDecoder | None = None, check: SampleCheck | None = None):
        self.decoder = decoder if decoder is not None else P.NodeDecoder()
        self.check = check if check is not None else SampleCheck()

    def feed(self, data: bytes) -> P.Nodes:
        return self.check.feed(self.decoder.feed(data))

    def flush(self) -> P.Nodes:
        return self.check.flush()
