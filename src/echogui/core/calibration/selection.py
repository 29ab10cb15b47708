"""Which returns are the board: samples chosen by their consistency with the one board plane.

A per-pose RANSAC line only knows its own pose: with a table top or the floor in the sector,
the line's band also takes in the table's returns near the fold where the board rests on
it, and mixed pixels at the board's edges (a footprint straddling a depth edge returns a
range between the two surfaces). Once a first solve has placed the board plane in {B}, every
pose's returns are judged against that plane instead (`select_all`, called by the pipeline
for `select_rounds` rounds of select -> solve):

1. In each pose's scan plane the board plane becomes a line, and each return gets its range
   residual e = rho - rho_board along its own ray (range noise acts along the ray, so e has
   one scale per pose). A return is in the board's band when |e| <= `select_sigma` x the
   pose's robust scale (MAD of e over the previous selection).
2. Other surfaces are found where they are unmistakable, among returns well clear of the
   band: planes in {B} over all poses (the table top: seen by many poses), then lines within
   each pose (anything else). A return in the band that another surface explains as well -
   within the same band, and near that surface's own returns - is ambiguous and set aside.
   Where a plane folds onto the board (board on one side of their line, table on the other)
   the side decides instead.
3. A line fitted to e(angle) over a few degrees of board returns must stay at zero in offset
   and in tilt: a surface meeting the board at a small angle (the fold crossed obliquely,
   the board's thickness step onto the table) passes the band and the surface tests where
   its trace crosses the board's, not this one.
4. Returns within `edge_margin_deg` of where the board ends in angle are set aside: mixed
   pixels that happen to land inside the band sit there. Every return of the pose takes part
   in finding the board's angular extent (also outside the sector, so that the sector's own
   ends are not taken for edges); only sector returns are used.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from echogui.core.calibration.lines import ransac_line
from echogui.core.geometry import polar_to_lidar_points, sector_mask, transform_points, valid_return_mask

MAD_TO_SIGMA = 1.4826


@dataclass
class PoseSelection:
    """The board returns of one pose and what was set aside (counts of sector returns)."""

    pose: int
    sample_index: np.ndarray  # capture sample indices of the board returns used
    points_L: np.ndarray  # (n, 3)
    scale_m: float  # robust 1-sigma of the range residual
    n_sector: int  # valid returns in the sector
    n_other_surface: int  # on another surface, or ambiguous between it and the board
    n_edge: int  # consistent with the board but within the edge margin (mixed pixels)
    n_scattered: int  # on neither: outliers, mixed pixels away from the band
    surfaces: list = field(default_factory=list)  # names of the other surfaces it saw

    @property
    def n_used(self) -> int:
        return int(self.sample_index.size)

    def to_dict(self) -> dict:
        return {"pose": self.pose, "sector_returns": self.n_sector, "board": self.n_used,
                "other_surfaces": self.n_other_surface, "edge": self.n_edge,
                "scattered": self.n_scattered, "surfaces": list(self.surfaces),
                "scale_m": float(self.scale_m)}


@dataclass
class _Pose:
    """One pose's returns and their residuals to the board (first pass)."""

    pose: int
    sample_index: np.ndarray
    angle_deg: np.ndarray
    range_m: np.ndarray
    T_B_L: np.ndarray
    valid: np.ndarray
    in_sector: np.ndarray
    near_sector: np.ndarray
    u: np.ndarray  # (n, 2) unit rays
    e: np.ndarray  # range residual to the board (NaN: invalid)
    band: float
    scale: float

    def off_band(self, bands: float = 1.0) -> np.ndarray:
        """Valid returns near the sector farther than `bands` bands from the board."""
        return self.valid & self.near_sector & (np.abs(np.nan_to_num(self.e, nan=np.inf)) > bands * self.band)


def _line_range(u: np.ndarray, n_L: np.ndarray, c: float) -> np.ndarray:
    """Range along unit rays (N,2) to the line n_L . p + c = 0 (NaN when the ray meets it
    behind the LiDAR or at grazing incidence)."""
    D = u @ n_L
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = -c / D
    return np.where((np.abs(D) > 0.05 * np.linalg.norm(n_L)) & (rho > 0), rho, np.nan)


def _plane_in_L(T_B_L: np.ndarray, n_B: np.ndarray, d_B: float):
    """The plane n_B . x + d_B = 0 as the line n_L . p + c = 0 of the scan plane."""
    n3 = T_B_L[:3, :3].T @ n_B
    return n3[:2], float(n_B @ T_B_L[:3, 3] + d_B)


def _edge_mask(a_deg: np.ndarray, board: np.ndarray, margin_deg: float) -> np.ndarray:
    """True where a board return lies within `margin_deg` of the board's end in angle: on
    either side, within twice the margin, most returns (all revolutions pooled) are not
    board, so the return is within the margin of the transition."""
    order = np.argsort(a_deg, kind="stable")
    a = a_deg[order]
    cum = np.concatenate([[0], np.cumsum(board[order])])
    w = 2.0 * margin_deg
    i0 = np.searchsorted(a, a - w, side="left")
    i1 = np.searchsorted(a, a, side="left")
    j0 = np.searchsorted(a, a, side="right")
    j1 = np.searchsorted(a, a + w, side="right")
    with np.errstate(invalid="ignore", divide="ignore"):
        left = (cum[i1] - cum[i0]) / (i1 - i0)
        right = (cum[j1] - cum[j0]) / (j1 - j0)
    # An empty window (nothing returned on that side at all) is an edge too.
    near = ~((left >= 0.5) & (right >= 0.5))
    out = np.zeros(a_deg.size, dtype=bool)
    out[order] = near
    return out & board


def _local_misfit(a_deg: np.ndarray, board: np.ndarray, e: np.ndarray, half_deg: float,
                  scale_m: float, k: float, floor_m: float) -> np.ndarray:
    """Board returns where the board's line does not explain the neighbourhood: a straight
    line fitted to e(angle) over the board returns within +-`half_deg` (all revolutions
    pooled) departs from zero at the return's angle, or tilts over the window, by more than
    `k` of its own standard errors (at range-residual scale `scale_m`) and more than
    `floor_m`. A surface that meets the board at a small angle (the table at a fold seen
    obliquely) passes a test of the mean where its trace crosses the board's; its slope
    gives it away."""
    order = np.argsort(a_deg, kind="stable")
    a = a_deg[order]
    b = board[order].astype(float)
    x = a - a.mean()
    y = np.where(board[order], np.nan_to_num(e[order]), 0.0)

    def csum(v):
        return np.concatenate([[0.0], np.cumsum(v)])

    S0, S1, S2, Sy, Sxy = (csum(b), csum(b * x), csum(b * x * x), csum(y), csum(y * x))
    i0 = np.searchsorted(a, a - half_deg, side="left")
    i1 = np.searchsorted(a, a + half_deg, side="right")
    n, sx, sxx, sy, sxy = (S[i1] - S[i0] for S in (S0, S1, S2, Sy, Sxy))
    with np.errstate(invalid="ignore", divide="ignore"):
        det = n * sxx - sx * sx
        slope = (n * sxy - sx * sy) / det
        xm = sx / n
        at = sy / n + slope * (x - xm)  # the local line at this return's angle
        var_slope = scale_m**2 * n / det
        var_at = scale_m**2 * (1.0 / n + (x - xm) ** 2 * n / det)
        bad = ((np.abs(at) > np.maximum(k * np.sqrt(var_at), floor_m))
               | (np.abs(slope) * half_deg > np.maximum(k * np.sqrt(var_slope) * half_deg, floor_m)))
    bad &= n >= 4
    out = np.zeros(a_deg.size, dtype=bool)
    out[order] = bad
    return out & board


def ransac_plane(P: np.ndarray, rng: np.random.Generator, iterations: int, threshold_m: float,
                 max_score_points: int = 4000):
    """Best plane through 3D points P (N,3) -> (normal, offset, inlier mask) or None: MSAC
    over three-point samples, scored on a fixed random subset, refitted by total least
    squares on its inliers twice."""
    n_pts = len(P)
    if n_pts < 3:
        return None
    idx = rng.integers(0, n_pts, size=(iterations, 3))
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    nrm = np.cross(b - a, c - a)
    length = np.linalg.norm(nrm, axis=1)
    good = length > 1e-9
    if not good.any():
        return None
    nrm = nrm[good] / length[good, None]
    off = -np.einsum("ij,ij->i", nrm, a[good])
    sub = P if n_pts <= max_score_points else P[rng.choice(n_pts, max_score_points, replace=False)]
    score = np.minimum((sub @ nrm.T + off) ** 2, threshold_m**2).sum(axis=0)
    best = int(np.argmin(score))
    n, d = nrm[best], float(off[best])
    inl = np.abs(P @ n + d) < threshold_m
    for _ in range(2):
        if inl.sum() < 3:
            break
        c0 = P[inl].mean(axis=0)
        n = np.linalg.svd(P[inl] - c0, full_matrices=False)[2][-1]
        d = float(-n @ c0)
        inl = np.abs(P @ n + d) < threshold_m
    return n, d, inl


def _sequential(fit, left: np.ndarray, params):
    """Sequential RANSAC: yields ((model...), inlier indices) of the best model among the
    returns still `left`, removes its inliers, and again, up to `select_max_surfaces`
    models while each holds `select_min_surface_returns` returns. `fit(indices)` -> (model
    ..., inlier mask over the indices) or None."""
    left = left.copy()
    for _ in range(params.select_max_surfaces):
        cand = np.flatnonzero(left)
        if cand.size < params.select_min_surface_returns:
            return
        found = fit(cand)
        if found is None or found[-1].sum() < params.select_min_surface_returns:
            return
        left[cand[found[-1]]] = False
        yield found[:-1], cand[found[-1]]


@dataclass
class Surface:
    """A plane n . x + d = 0 in {B} other than the board, `points` its clear returns seen by
    `n_poses` poses. `fold`: where it meets the board along one line with the board wholly on
    one side, (p0, w, side): a point of the line, the in-board direction across it, and the
    sign of w . (x - p0) on the board's side; None otherwise."""

    n: np.ndarray
    d: float
    points: np.ndarray
    n_poses: int
    fold: tuple | None = None

    def side_of_fold(self, x: np.ndarray, margin_m: float) -> np.ndarray:
        """Per point: +1 farther than `margin_m` on the board's side of the fold and within
        the board's extent along it, -1 as far on the other side (within that extent), 0
        elsewhere or when the surface does not fold onto the board."""
        out = np.zeros(len(x), dtype=int)
        if self.fold is None:
            return out
        p0, u, w, side, u_lo, u_hi = self.fold
        along = (x - p0) @ u
        across = side * ((x - p0) @ w)
        within = (along >= u_lo) & (along <= u_hi)
        out[within & (across > margin_m)] = 1
        out[within & (across < -margin_m)] = -1
        return out


def _fold(n_o: np.ndarray, d_o: float, support: np.ndarray, n_B: np.ndarray, d_B: float,
          board_pts: np.ndarray, away_m: float, params) -> tuple | None:
    """The fold between the board and another plane: along the stretch of their intersection
    line where the board is, the board's returns (those not near the other plane) lie on one
    side and the other plane's clear returns on the other: a board resting on a table.
    -> (p0, u, w, side, u_lo, u_hi) (a point of the line, its direction, the in-board
    direction across it, the board's side, the board's extent along u) or None. A plane that
    crosses the board, with board on both sides, is no fold."""
    u = np.cross(n_B, n_o)
    if np.linalg.norm(u) < np.sin(np.radians(params.select_min_surface_angle_deg)):
        return None
    u /= np.linalg.norm(u)
    # A point on both planes: least norm solution of [n_B; n_o] x = [-d_B; -d_o].
    p0 = np.linalg.lstsq(np.stack([n_B, n_o]), -np.array([d_B, d_o]), rcond=None)[0]
    w = np.cross(n_B, u)  # in the board's plane, across the line
    b = board_pts[np.abs(board_pts @ n_o + d_o) > away_m]
    b = b[np.abs((b - p0) @ w) < params.select_fold_reach_m]
    if len(b) < params.select_min_plane_returns or len(support) == 0:
        return None
    # The board's extent along the line; percentiles, as the band also holds a few returns
    # of other things where their surfaces cross the board's plane.
    u_lo, u_hi = (float(v) for v in np.percentile((b - p0) @ u, [2.0, 98.0]))
    side = 1.0 if np.median((b - p0) @ w) > 0 else -1.0
    o = support[((support - p0) @ u >= u_lo) & ((support - p0) @ u <= u_hi)]
    o = o[np.abs((o - p0) @ w) < params.select_fold_reach_m]
    if len(o) < params.select_min_plane_returns:
        return None
    if (np.mean(side * ((b - p0) @ w) > 0) < params.select_fold_purity
            or np.mean(side * ((o - p0) @ w) < 0) < params.select_fold_purity):
        return None
    return p0, u, w, side, u_lo, u_hi


def other_planes(poses: list[_Pose], n_B: np.ndarray, d_B: float, params,
                 rng: np.random.Generator) -> list[Surface]:
    """Planes in {B} other than the board, seen by at least two poses. They are fitted to
    every pose's returns that lie well clear of the band (two bands: a plane through the
    board's own tail, parallel to it, would claim half the board) and within
    `select_surface_reach_m` of the board's returns: only surfaces next to the board can be
    confused with it, and a plane fitted over the whole room (the table top and a bed 4 cm
    higher make one tilted compromise) fits neither."""
    pts, board = [], []
    for p in poses:
        x = transform_points(p.T_B_L, polar_to_lidar_points(p.angle_deg, p.range_m))
        pts.append(x[p.off_band(2.0)])
        board.append(x[p.in_sector & (np.abs(np.nan_to_num(p.e, nan=np.inf)) <= p.band)])
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    owner = np.concatenate([np.full(len(x), i) for i, x in enumerate(pts)]) if pts else np.zeros(0, int)
    Bp = np.concatenate(board) if board else np.zeros((0, 3))
    if len(P) and len(Bp):
        dist, _ = cKDTree(Bp).query(P, distance_upper_bound=params.select_surface_reach_m)
        near = np.isfinite(dist)
        P, owner = P[near], owner[near]
    planes = []
    found = _sequential(lambda c: ransac_plane(P[c], rng, params.select_plane_iterations, params.ransac_threshold_m),
                        np.ones(len(P), dtype=bool), params)
    for (n, d), inl in found:
        # A surface, not a chance alignment of scattered returns (outliers, mixed pixels):
        # at least two poses see it with `select_min_plane_returns` each.
        who, count = np.unique(owner[inl], return_counts=True)
        seen_by = who[count >= params.select_min_plane_returns]
        if seen_by.size >= 2:
            support = P[inl[np.isin(owner[inl], seen_by)]]
            away = 2.0 * float(np.median([q.band for q in poses]))
            planes.append(Surface(n, d, support, int(seen_by.size),
                                  _fold(n, d, support, n_B, d_B, Bp, away, params)))
    return planes


def _first_pass(pose: int, sample_index, angle_deg, range_m, T_B_L, n_B, d_B, scale_m, params) -> _Pose:
    valid = valid_return_mask(range_m, params.min_range_m, params.max_range_m)
    lo, hi = params.sector_deg
    in_sector = sector_mask(angle_deg, lo, hi)
    near_sector = sector_mask(angle_deg, lo - params.select_surface_margin_deg, hi + params.select_surface_margin_deg)
    a = np.radians(angle_deg)
    u = np.stack([np.cos(a), np.sin(a)], axis=1)
    n_L, c = _plane_in_L(T_B_L, n_B, d_B)
    e = np.where(valid, range_m - _line_range(u, n_L, c), np.nan)
    if scale_m is None:  # robust scale from the returns near the plane
        near = np.abs(e) < params.ransac_threshold_m
        scale_m = MAD_TO_SIGMA * float(np.median(np.abs(e[near]))) if near.sum() >= 10 else params.ransac_threshold_m
    scale_m = max(scale_m, params.select_min_scale_m)
    return _Pose(pose, sample_index, angle_deg, range_m, T_B_L, valid, in_sector, near_sector, u, e,
                 params.select_sigma * scale_m, scale_m)


def _second_pass(p: _Pose, n_B: np.ndarray, planes: list, trees: list, params,
                 rng: np.random.Generator) -> PoseSelection:
    band = p.band
    board = np.abs(p.e) <= band  # NaN compares False
    ambiguous = np.zeros_like(board)
    on_other = np.zeros_like(board)
    surfaces = []
    x_B = None
    for j, (surf, tree) in enumerate(zip(planes, trees)):
        n_L, c = _plane_in_L(p.T_B_L, surf.n, surf.d)
        near_o = np.abs(p.range_m - _line_range(p.u, n_L, c)) <= band
        near_o &= p.valid
        if not near_o.any():
            continue
        if x_B is None:
            x_B = transform_points(p.T_B_L, polar_to_lidar_points(p.angle_deg, p.range_m))
        check = np.flatnonzero(near_o & board)
        if check.size:
            # Ambiguous near the surface's own returns: those of every pose that saw it
            # clearly, and this pose's on it and off the board's band. At a fold, on the
            # table's side of the line the whole band is the table's (however far its clear
            # returns), and on the board's side it is the board's.
            dist, _ = tree.query(x_B[check], distance_upper_bound=params.select_surface_reach_m)
            far = ~np.isfinite(dist)
            own = near_o & ~board
            if own.any() and far.any():
                d2, _ = cKDTree(x_B[own]).query(x_B[check[far]], distance_upper_bound=params.select_surface_reach_m)
                far[np.flatnonzero(far)[np.isfinite(d2)]] = False
            side = surf.side_of_fold(x_B[check], params.select_fold_margin_m)
            near_o[check[(far & (side >= 0)) | (side > 0)]] = False
        amb = near_o & board
        if np.any(near_o & p.in_sector):
            surfaces.append(f"plane {j}")
        on_other |= near_o & ~board
        ambiguous |= amb
    # Surfaces of this pose alone (not planes seen by several poses) as lines in its scan
    # plane, from every return off the band: in a scan that crosses the fold obliquely the
    # table's trace may never leave twice the band. (The board's own tail, a few returns a
    # pose, holds far fewer than `select_min_surface_returns`.)
    pts = polar_to_lidar_points(p.angle_deg, p.range_m)[:, :2]
    rest = p.off_band(1.0) & ~on_other
    min_cross = np.sin(np.radians(params.select_min_surface_angle_deg))
    n_b, _ = _plane_in_L(p.T_B_L, n_B, 0.0)
    found = _sequential(lambda c: ransac_line(pts[c], rng, params.ransac_iterations, band),
                        rest if params.select_use_surfaces else np.zeros_like(rest), params)
    for (n2, c2), inl in found:
        on_other[inl] = True
        surfaces.append("line")
        # Only a line that crosses the board's can be confused with it, near where they meet
        # and near its own returns.
        if abs(n2[0] * n_b[1] - n2[1] * n_b[0]) < min_cross * np.linalg.norm(n_b):
            continue
        amb = np.flatnonzero(board & (np.abs(p.range_m - _line_range(p.u, n2, c2)) <= band))
        if amb.size:
            dist, _ = cKDTree(pts[inl]).query(pts[amb], distance_upper_bound=params.select_surface_reach_m)
            ambiguous[amb[np.isfinite(dist)]] = True
    a_rel = np.mod(p.angle_deg - np.mean(params.sector_deg) + 180.0, 360.0) - 180.0
    edge = _edge_mask(a_rel, board, params.edge_margin_deg) if params.edge_margin_deg > 0 else np.zeros_like(board)
    if params.select_local_sigma > 0:
        ambiguous |= _local_misfit(a_rel, board, p.e, params.select_window_deg, p.scale,
                                   params.select_local_sigma, params.select_local_floor_m)
    use = board & ~ambiguous & ~edge & p.in_sector
    s = p.in_sector & p.valid
    # The next round's band comes from what is used.
    new_scale = MAD_TO_SIGMA * float(np.median(np.abs(p.e[use]))) if use.sum() >= 10 else p.scale
    return PoseSelection(
        pose=p.pose, sample_index=p.sample_index[use],
        points_L=polar_to_lidar_points(p.angle_deg[use], p.range_m[use]),
        scale_m=max(new_scale, params.select_min_scale_m), n_sector=int(s.sum()),
        n_other_surface=int(np.sum(s & (on_other | ambiguous))),
        n_edge=int(np.sum(s & edge & ~ambiguous)),
        n_scattered=int(np.sum(s & ~board & ~on_other)), surfaces=surfaces)


def select_all(capture: dict, tcp: np.ndarray, T_C_L: np.ndarray, n_B: np.ndarray, d_B: float,
               poses: list[int], scales: dict, params) -> tuple[dict[int, PoseSelection], list]:
    """The board returns of each of `poses` given the current estimate (T_C_L and the board
    plane n_B . x + d_B = 0): ({pose: PoseSelection}, [Surface] the other planes).
    `scales` maps a pose to its scale from the previous round (missing: estimated). Random
    draws come from streams seeded by (seed, pose), as the line fits' do."""
    pose_index = np.asarray(capture["pose_index"])
    angle = np.asarray(capture["angle_deg"], dtype=float)
    rng_m = np.asarray(capture["range_m"], dtype=float)
    K = len(tcp)
    order = np.argsort(pose_index, kind="stable")
    bounds = np.searchsorted(pose_index[order], np.arange(K + 1))
    first = []
    for k in poses:
        sel = order[bounds[k]:bounds[k + 1]]
        first.append(_first_pass(k, sel, angle[sel], rng_m[sel], tcp[k] @ T_C_L, n_B, d_B,
                                 scales.get(k), params))
    planes = (other_planes(first, n_B, d_B, params, np.random.default_rng([params.seed, K, 2]))
              if params.select_use_surfaces else [])
    trees = [cKDTree(surf.points) for surf in planes]
    out = {p.pose: _second_pass(p, n_B, planes, trees, params, np.random.default_rng([params.seed, p.pose, 1]))
           for p in first}
    return out, planes
