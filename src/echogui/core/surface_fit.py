"""The chest surface fitted to the body's returns: robust local quadrics (moving least squares
on nodes), and every measured point moved onto it.

A LiDAR return is the skin plus range noise along the ray (the C1: 2 mm + 0.2 %, so 3-4 mm
at a 0.5 m stand-off) and, at depth edges, mixed pixels between two surfaces. Here the skin
is estimated where the data are and nowhere else:

1. nodes: the body points' means on a `node_m` grid (one node per cell that holds a
   surface's worth of returns, not a stray one);
2. at each node, a quadric height field z = f(x, y) in the node's local frame (x, y along
   the tangent plane of the weighted PCA of its neighbours, z along the normal), fitted by
   weighted least squares over the points within `radius_m` (Gaussian weights), `iterations`
   fits, each after the first with Cauchy weights on the residuals in units of the
   node's robust scale (1.4826 MAD): a returned mixed pixel, a residual outlier, the edge of
   an arm lying next to the flank weigh little; no quadric where the returns are too few or
   far sparser than elsewhere (scattered returns are no surface);
3. each point: its `blend` nearest nodes' surfaces, the point moved onto each along that
   node's normal, the results blended with Gaussian weights of the distance to the nodes
   (no seams between neighbourhoods); its normal from the quadrics' gradients, blended
   the same way. A point farther from the blended surface than `gate_sigma` robust scales
   (at least `gate_min_m`) is not skin (the veil of mixed pixels behind the body's outline,
   residual outliers) and is dropped, as is one whose nearest valid node is farther than
   half the radius (too sparse to fit).

One output point per kept measured point: the sweeps' sampling and coverage stay as they
were, nothing is invented where they saw nothing. Deterministic (no random draws, k-d tree
queries and numpy only); ~0.15 s CPU for 10 k body points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class SurfaceFitParams:
    # Node spacing: a node per 10 mm cell, several within each point's blend. 8 mm measured
    # the same surface (Table II's captures) for 0.1 s more CPU; 12 mm the same again.
    node_m: float = 0.010
    # Neighbourhood of a node's quadric. The noise left on the fitted surface falls as the
    # square root of the points in it; the curvature a quadric cannot follow grows with it.
    # On the mannequin benchmark (Table II, chest region, 1.5x the C1's noise at the
    # farthest stand-off) RMSE 1.25 / 1.04 / 0.91 mm at 25 / 30 / 35 mm; 30 mm keeps the
    # ~60 points a neighbourhood holds on the 4 mm grid and 0.1 s less CPU than 35.
    radius_m: float = 0.030
    # ~60 points in a 30 mm disc on the 4 mm grid, more where the sweeps overlap: 96 keeps
    # those within the nearest 96 (128 measured the same for 0.05 s more)
    max_neighbours: int = 96
    min_neighbours: int = 12      # fewer: no quadric (6 parameters) worth fitting
    # ... nor in a cell or neighbourhood this much sparser than the median's: scattered
    # returns (a veil of mixed pixels behind the outline) are no surface to fit.
    min_density_ratio: float = 0.25
    iterations: int = 2           # fits: the first weighted, then one Cauchy re-weighting (3: the same)
    cauchy_c: float = 2.5         # in robust scales: ~95 % efficiency on Gaussian noise
    sigma_floor_m: float = 0.001  # no scale below the C1's range quantisation and bias
    blend: int = 4                # nearest nodes blended per point
    gate_sigma: float = 3.0
    gate_min_m: float = 0.004


@dataclass
class SurfaceFit:
    points: np.ndarray     # (M,3) kept points moved onto the fitted surface
    normals: np.ndarray    # (M,3) unit, toward `outward`
    keep: np.ndarray       # (N,) bool over the input points
    residual_m: np.ndarray  # (N,) signed distance of each input point to the surface (along the normal)
    sigma_m: np.ndarray    # (N,) the local robust scale of the returns about the surface
    nodes: np.ndarray      # (K,3) node positions (where a quadric was fitted)


def _grid_means(points: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """(means (C,3), counts (C,)) of the points in each occupied `cell` of a grid."""
    key = np.floor(points / cell).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    cnt = np.bincount(inv)
    return np.stack([np.bincount(inv, points[:, i]) for i in range(3)], axis=1) / cnt[:, None], cnt


def _tangent_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(n, a)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(n, u)


def _nothing(P: np.ndarray, nodes: np.ndarray) -> SurfaceFit:
    return SurfaceFit(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(len(P), bool), np.full(len(P), np.inf),
                      np.full(len(P), np.nan), nodes)


def fit_surface(points: np.ndarray, outward: np.ndarray, params: SurfaceFitParams = SurfaceFitParams()) -> SurfaceFit:
    """Robust local quadrics through `points` (N,3), normals turned toward `outward` (3,)."""
    P = np.asarray(points, dtype=float)
    outward = np.asarray(outward, dtype=float)
    p = params
    nodes, in_cell = _grid_means(P, p.node_m)
    # A node only where the returns are dense: a cell holding a stray return or two of a veil
    # would centre a neighbourhood on the veil, whose Gaussian weights then favour it.
    nodes = nodes[in_cell >= max(2.0, p.min_density_ratio * np.median(in_cell))]
    if len(nodes) == 0:
        return _nothing(P, nodes)
    d, idx = cKDTree(P).query(nodes, k=min(p.max_neighbours, len(P)), distance_upper_bound=p.radius_m)
    d, idx = d.reshape(len(nodes), -1), idx.reshape(len(nodes), -1)
    valid = np.isfinite(d)
    count = valid.sum(axis=1)
    ok = count >= max(p.min_neighbours, p.min_density_ratio * np.median(count))
    nodes, d, idx, valid = nodes[ok], d[ok], idx[ok], valid[ok]
    if len(nodes) == 0:
        return _nothing(P, nodes)
    Q = P[np.where(valid, idx, 0)] - nodes[:, None, :]
    w0 = np.where(valid, np.exp(-(d / (0.5 * p.radius_m)) ** 2), 0.0)
    # The node's frame: the weighted PCA of its neighbourhood.
    X = Q - (np.einsum("nk,nki->ni", w0, Q) / w0.sum(axis=1, keepdims=True))[:, None, :]
    _, V = np.linalg.eigh(np.einsum("nk,nki,nkj->nij", w0, X, X, optimize=True))
    n = V[:, :, 0] * np.where(V[:, :, 0] @ outward < 0, -1.0, 1.0)[:, None]
    u, v = _tangent_basis(n)
    x, y, z = (np.einsum("nki,ni->nk", Q, a) for a in (u, v, n))
    A = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=2)
    w = w0
    half = valid.sum(axis=1)[:, None] // 2
    for _ in range(max(1, p.iterations)):
        M = np.einsum("nk,nkp,nkq->npq", w, A, A, optimize=True) + 1e-12 * np.eye(6)
        coef = np.linalg.solve(M, np.einsum("nk,nkp,nk->np", w, A, z, optimize=True)[..., None])[..., 0]
        r = z - np.einsum("nkp,np->nk", A, coef)
        med = np.take_along_axis(np.sort(np.where(valid, np.abs(r), np.inf), axis=1), half, axis=1)[:, 0]
        scale = np.maximum(1.4826 * med, p.sigma_floor_m)
        t = r / (p.cauchy_c * scale[:, None])
        w = w0 / (1.0 + t * t)

    # Every point onto its nearest nodes' quadrics, blended.
    b = min(p.blend, len(nodes))
    dn, jn = cKDTree(nodes).query(P, k=b)
    dn, jn = dn.reshape(len(P), b), jn.reshape(len(P), b)
    R = P[:, None, :] - nodes[jn]
    N, U, W, C = n[jn], u[jn], v[jn], coef[jn]
    px, py, pz = (np.einsum("nbi,nbi->nb", R, a) for a in (U, W, N))
    f = C[..., 0] + C[..., 1] * px + C[..., 2] * py + C[..., 3] * px * px + C[..., 4] * px * py + C[..., 5] * py * py
    fx = C[..., 1] + 2.0 * C[..., 3] * px + C[..., 4] * py
    fy = C[..., 2] + C[..., 4] * px + 2.0 * C[..., 5] * py
    res = pz - f
    wb = np.exp(-(dn / p.node_m) ** 2) + 1e-300
    wb /= wb.sum(axis=1, keepdims=True)
    moved = np.einsum("nb,nbi->ni", wb, P[:, None, :] - res[..., None] * N)
    g = N - fx[..., None] * U - fy[..., None] * W
    g /= np.linalg.norm(g, axis=2, keepdims=True)
    # On a flank (normal across `outward`) neighbouring nodes' normals may point opposite
    # ways: turn each to the nearest node's before blending, or they cancel.
    g *= np.where(np.einsum("nbi,ni->nb", g, g[:, 0]) < 0, -1.0, 1.0)[..., None]
    nrm = np.einsum("nb,nbi->ni", wb, g)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    nrm[nrm @ outward < 0] *= -1.0
    residual = np.einsum("nb,nb->n", wb, res)
    sigma = np.einsum("nb,nb->n", wb, scale[jn])
    keep = (np.abs(residual) <= np.maximum(p.gate_sigma * sigma, p.gate_min_m)) & (dn[:, 0] <= 0.5 * p.radius_m)
    return SurfaceFit(moved[keep], nrm[keep], keep, residual, sigma, nodes)
