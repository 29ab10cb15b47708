"""Where the torso lies on the scan, from its geometry alone: the midline (with the yaw of the
body on the bed), the top of the chest above the bed, and how far the trunk reaches along the
head axis. It gives the shape model its starts; arms (along the sides or abducted), hands
resting on the abdomen, the head and the bed's remnants are told apart by height.

A height map (1 cm cells, the highest point above the bed in each) is thresholded at half the
chest's height (the median of the rows' maxima: robust to a hand lying on the abdomen, which
raises a few rows only), and its largest connected region is the trunk; an arm lying on the
bed is lower than that everywhere but at the armpit. The midline is the line the trunk's
height map is most symmetric about (mirror image compared cell by cell, differences
truncated, so a hand or a forearm lying on one side costs only its own cells), searched
X
mean / 24 mm worst lateral error at the PMI's level and 2.6° / 15° in yaw, where the rows'
centres alone were 21 / 64 mm (a forearm across the abdomen widens the rows it crosses).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CELL_M = 0.01


@dataclass
class TorsoFrame:
    left: np.ndarray            # unit axes in {B}: patient's left, head, anterior
    head: np.ndarray
    anterior: np.ndarray
    bed_offset_m: float         # the bed plane's position along anterior (height 0)
    midline_a_m: float          # midline: lateral = a + b * (head coordinate)
    midline_b: float
    top_m: float                # the chest's height above the bed (median of the rows' maxima)
    head_range_m: tuple         # (lo, hi) head coordinates of the trunk's wide rows
    width_m: float              # median width of the trunk's wide rows at half height

    @property
    def yaw_rad(self) -> float:
        return float(np.arctan(self.midline_b))

    def lateral_at(self, v: float) -> float:
        return self.midline_a_m + self.midline_b * v


class TorsoError(RuntimeError):
    """No trunk could be found on the scan."""


def find_torso(points: np.ndarray, head: np.ndarray, anterior: np.ndarray, bed_plane=None,
               threshold: float = 0.5, min_row_width_m: float = 0.12, width_band: float = 0.3,
               upper_fraction: float = 1.0, cell_m: float = CELL_M, contiguous: bool = False) -> TorsoFrame:
    """The trunk's frame on a preprocessed cloud (points (N,3) in {B}); `bed_plane` (a, b, c, d)
    with its normal toward anterior (preprocessing's), or None: the lowest 1 % of the points.
    `cell_m`: the height map's cell, larger than the spacing of the scan lines (a first look's
    fast pass draws them 2.5 cm apart: core.first_look). `contiguous`: the trunk's range is the
    longest run of consecutive wide rows (a head on a pillow beyond a narrow neck is not the
    trunk), not every wide row's."""
    left = np.cross(head, anterior)
    u, v, w = points @ left, points @ head, points @ anterior
    if bed_plane is not None and np.all(np.isfinite(bed_plane)):
        n = np.asarray(bed_plane[:3], float)
        bed = -float(bed_plane[3]) * float(n @ anterior)
    else:
        bed = float(np.percentile(w, 1))
    h = w - bed
    i = np.floor((u - u.min()) / cell_m).astype(int)
    j = np.floor((v - v.min()) / cell_m).astype(int)
    H = np.full((i.max() + 1, j.max() + 1), -np.inf)
    np.maximum.at(H, (i, j), h)
    row_max = H.max(axis=0)
    rows = row_max > 0.05
    if rows.sum() < 5:
        raise TorsoError("nothing on the scan stands 5 cm above the bed")
    top = float(np.median(row_max[rows]))
    mask = H >= threshold * top
    from scipy import ndimage

    lab, nl = ndimage.label(mask)
    if nl == 0:
        raise TorsoError("no trunk on the scan")
    sizes = ndimage.sum(mask, lab, range(1, nl + 1))
    trunk = lab == (1 + int(np.argmax(sizes)))
    centres, widths, vs = [], [], []
    for jj in range(trunk.shape[1]):
        col = np.flatnonzero(trunk[:, jj])
        if len(col) == 0:
            continue
        runs = np.split(col, np.flatnonzero(np.diff(col) > 1) + 1)
        r = max(runs, key=len)
        lo, hi = u.min() + r[0] * cell_m, u.min() + (r[-1] + 1) * cell_m
        centres.append(0.5 * (lo + hi))
        widths.append(hi - lo)
        vs.append(v.min() + (jj + 0.5) * cell_m)
    centres, widths, vs = map(np.asarray, (centres, widths, vs))
    wide = widths >= max(min_row_width_m, 0.7 * float(np.median(widths)))
    if wide.sum() < 5:
        raise TorsoError("the trunk on the scan is too short or too narrow")
    if contiguous:
        wide = _longest_run(wide, vs, 1.5 * cell_m)
    v_lo, v_hi = float(vs[wide].min()), float(vs[wide].max())
    # the midline from the rows of a typical width (a forearm bridging out to the arm widens a
    # row; an arm lying against the flank too) and, optionally, from the upper (chest) rows only
    w_med = float(np.median(widths[wide]))
    use = wide & (np.abs(widths - w_med) <= width_band * w_med) & (vs >= v_hi - upper_fraction * (v_hi - v_lo))
    if use.sum() < 5:
        use = wide
    a, b = _robust_line(vs[use], centres[use])
    a, b = _symmetric_line(H, trunk, u.min(), v.min(), a, b, v_lo, v_hi, cell_m=cell_m)
    return TorsoFrame(left=left, head=np.asarray(head, float), anterior=np.asarray(anterior, float), bed_offset_m=bed,
                      midline_a_m=a, midline_b=b, top_m=top, head_range_m=(v_lo, v_hi), width_m=w_med)


def _longest_run(wide: np.ndarray, vs: np.ndarray, max_step: float) -> np.ndarray:
    """`wide` kept only on its longest run of rows each within `max_step` of the previous."""
    idx = np.flatnonzero(wide)
    runs = np.split(idx, np.flatnonzero(np.diff(vs[idx]) > max_step) + 1)
    best = max(runs, key=lambda r: vs[r[-1]] - vs[r[0]])
    out = np.zeros_like(wide)
    out[best] = True
    return out


def _robust_line(x, y, iterations: int = 10, max_slope: float = np.tan(np.radians(20.0))):
    """y = a + b x by iteratively reweighted least squares (Cauchy), the slope bounded."""
    A = np.c_[np.ones(len(x)), x - x.mean()]
    wt = np.ones(len(x))
    coef = np.array([np.median(y), 0.0])
    for _ in range(iterations):
        coef = np.linalg.lstsq(A * wt[:, None], y * wt, rcond=None)[0]
        r = y - A @ coef
        s = 1.4826 * float(np.median(np.abs(r))) + 1e-4
        wt = 1.0 / np.sqrt(1.0 + (r / (2.0 * s)) ** 2)
    b = float(np.clip(coef[1], -max_slope, max_slope))
    a = float(coef[0] - b * x.mean()) if b == coef[1] else float(np.median(y - b * x))
    return a, b


def _symmetric_line(H, trunk, u0, v0, a, b, v_lo, v_hi, cap_m: float = 0.03, span_m: float = 0.12,
                    yaw_span_deg: float = 16.0, cell_m: float = CELL_M):
    """The line u = a + b v about which the trunk's heights are most symmetric: a mirror
    reflection of every trunk cell, the truncated height difference to the cell it lands on
    (cap_m where it lands off the trunk), coarse (1 cm, 2 deg) then fine (2.5 mm, 0.5 deg)."""
    I, J = np.nonzero(trunk)
    u = u0 + (I + 0.5) * cell_m
    v = v0 + (J + 0.5) * cell_m
    h = H[I, J]
    Hf = np.where(trunk, H, -1.0)
    vm = 0.5 * (v_lo + v_hi)
    best = (np.inf, a + b * vm, float(np.degrees(np.arctan(b))))

    def search(c0, yaw0, c_span, c_step, y_span, y_step):
        nonlocal best
        cs = np.arange(c0 - c_span, c0 + c_span + 1e-9, c_step)
        for yaw in np.arange(yaw0 - y_span, yaw0 + y_span + 1e-9, y_step):
            th = np.radians(yaw)
            nx, ny = np.cos(th), -np.sin(th)              # unit normal of the line
            d = (u[None] - cs[:, None]) * nx + (v - vm)[None] * ny
            Im = np.floor((u[None] - 2 * d * nx - u0) / cell_m).astype(int)
            Jm = np.floor((v[None] - 2 * d * ny - v0) / cell_m).astype(int)
            ok = (Im >= 0) & (Im < H.shape[0]) & (Jm >= 0) & (Jm < H.shape[1])
            hm = np.full(Im.shape, -1.0)
            hm[ok] = Hf[Im[ok], Jm[ok]]
            dh = np.where(hm > 0, np.minimum(np.abs(h[None] - hm), cap_m), cap_m)
            score = np.mean(dh ** 2, axis=1)
            k = int(np.argmin(score))
            if score[k] < best[0]:
                best = (float(score[k]), float(cs[k]), float(yaw))

    search(a + b * vm, float(np.degrees(np.arctan(b))), span_m, 0.01, yaw_span_deg, 2.0)
    search(best[1], best[2], 0.01, 0.0025, 2.0, 0.5)
    bb = float(np.tan(np.radians(best[2])))
    return best[1] - bb * vm, bb
