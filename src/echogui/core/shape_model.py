"""A statistical shape model of the chest, fitted to the scan: the PMI of *this* body.

The multi-atlas fit (core/atlas.py) can only return a blend of the shipped bodies' PMIs: a
patient unlike all of them (a muscular male: none of the atlases has both the build and the
sex) keeps the bias of the nearest one. Every shipped phantom is a MakeHuman hm08 mesh, so
vertex i is the same anatomical point on every body, and the bodies span a linear space of
shapes (MakeHuman's own targets are linear blends): a principal-component model of the
chest vertices, with each body's PMI appended to its shape vector, can reach combinations
no single atlas has (male + muscle from male_average and female_muscular - female_average)
and carries the PMI along with the surface.

Model (``build``): x = μ + Σ_k b_k u_k over the chest-front vertices that every member
body shows to a LiDAR looking down (the atlas crop, ``Atlas.chest``) plus the PMI, from the
members' shapes in their shared phantom frame {P}; u_k are the principal directions and
σ_k² the members' variance along them (all n - 1 of them by default).

Fit (``fit``): rigid T ({P} -> {B}) and b minimise
    Σ ρ(n_q·(T x_j(b) - q))²/σ_r²  +  λ Σ_k b_k²/σ_k²
over correspondences both ways (each model vertex to its nearest scan point, each scan point
to its nearest model vertex; point-to-plane on the scan's normals, Cauchy weights ρ, pairs
farther than a shrinking distance dropped), by Gauss-Newton from the multi-atlas fit's pose
and the best atlas's own coefficients. The pose's scale is not a parameter: body size is
one of the model's directions, and a free scale would let the fit trade size for shape.
The PMI is then μ_p + Σ b_k u_k,p mapped by T; ``probe_pose`` snaps it to the scan as for
every method. Pure numpy + scipy's k-d tree: deterministic.

Measured (benchmarks/accuracy.py, 11 held-out phantoms x 3 trials, each phantom left out
of its own model): see the figures in that file's docstring and issue 4's note.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class ShapeModelParams:
    modes: int = 0                      # principal directions kept; 0: all (members - 1)
    prior_weight: float = 1.0           # λ: the Mahalanobis prior on the coefficients
    noise_m: float = 0.003              # σ_r: the residual scale the prior is weighed against
    kernel_m: float = 0.005             # Cauchy width on the point-to-plane residuals
    iterations: int = 30
    distance_start_m: float = 0.020     # pair cut-off, shrinking linearly over the iterations
    distance_end_m: float = 0.008
    min_members: int = 4                # fewer bodies than this: no model (the atlas point stands)
    min_pairs: int = 300
    max_shift_m: float = 0.040          # from the multi-atlas point: farther is a failed fit
                                        # (held-out phantoms: ≤ 20 mm in 132 trials)


@dataclass(frozen=True)
class ShapeModel:
    members: tuple                      # names of the bodies it was built from, sorted
    vertex_index: np.ndarray            # (m,) hm08 vertex indices of the chest front
    mean: np.ndarray                    # (m, 3) {P}
    modes: np.ndarray                   # (K, m, 3) unit principal directions (with the PMI rows)
    pmi_mean: np.ndarray                # (3,)
    pmi_modes: np.ndarray               # (K, 3)
    sd: np.ndarray                      # (K,) σ_k
    coefficients: dict = field(repr=False)  # member name -> (K,) its own b

    def shape(self, b) -> np.ndarray:
        return self.mean + np.einsum("k,kmj->mj", np.asarray(b, float), self.modes)

    def pmi(self, b) -> np.ndarray:
        return self.pmi_mean + np.asarray(b, float) @ self.pmi_modes


@dataclass
class ShapeFit:
    point_B: np.ndarray                 # the model's PMI in {B}
    T_B_P: np.ndarray                   # rigid {P} -> {B}
    coefficients: np.ndarray            # b
    vertices_B: np.ndarray              # the fitted chest vertices in {B} (for display)
    n_pairs: int
    rms_m: float                        # model vertices off the scan surface (point-to-plane, pairs
                                        # within distance_end_m)
    elapsed_s: float


_CACHE: dict = {}
_LOCK = threading.Lock()


def build(atlases: dict, params: ShapeModelParams = ShapeModelParams()) -> ShapeModel | None:
    """The model over every atlas that carries its mesh (the phantoms; the templates do not).
    None with fewer than ``min_members`` bodies. Memoised per member set."""
    bodies = {n: a for n, a in atlases.items() if getattr(a, "vertices", None) is not None}
    if len(bodies) < max(params.min_members, 2):
        return None
    names = tuple(sorted(bodies))
    key = (names, params.modes, tuple(id(bodies[n]) for n in names))
    with _LOCK:
        hit = _CACHE.get(key)
    if hit is not None:
        return hit[1]
    # the chest front every member shows: a vertex one body hides (under a breast, behind an
    # arm) would be pulled onto whatever scan point is nearest
    chest = np.logical_and.reduce([bodies[n].chest for n in names])
    idx = np.flatnonzero(chest)
    X = np.array([np.concatenate([np.asarray(bodies[n].vertices, float)[idx].ravel(), bodies[n].p_T]) for n in names])
    mu = X.mean(axis=0)
    _, S, Vt = np.linalg.svd(X - mu, full_matrices=False)
    K = len(names) - 1 if params.modes <= 0 else min(params.modes, len(names) - 1)
    modes = Vt[:K]
    sd = S[:K] / np.sqrt(len(names) - 1)
    m = len(idx)
    model = ShapeModel(members=names, vertex_index=idx, mean=mu[:3 * m].reshape(m, 3),
                       modes=modes[:, :3 * m].reshape(K, m, 3), pmi_mean=mu[3 * m:], pmi_modes=modes[:, 3 * m:],
                       sd=sd, coefficients={n: (X[i] - mu) @ modes.T for i, n in enumerate(names)})
    with _LOCK:
        _CACHE[key] = (tuple(bodies[n] for n in names), model)  # holds the atlases: their ids stay theirs
    return model


def _rotation(omega) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(omega).as_matrix()


def _skew(a) -> np.ndarray:
    """[a]_x for each row of a (m, 3) -> (m, 3, 3)."""
    S = np.zeros(a.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    return S - np.swapaxes(S, -1, -2)


def _accumulate(v, n, r, w, m):
    """Per model vertex: N_v = Σ w n nᵀ and h_v = Σ w r n over the pairs (vertex v_i, scan
    normal n_i, residual r_i, weight w_i). Every pair of a vertex shares that vertex's
    Jacobian block, so the normal equations need only these sums (not a row per pair)."""
    N = np.empty((m, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            N[:, a, b] = N[:, b, a] = np.bincount(v, w * n[:, a] * n[:, b], minlength=m)
    h = np.stack([np.bincount(v, w * r * n[:, a], minlength=m) for a in range(3)], axis=1)
    return N, h


def fit(model: ShapeModel, points, normals, T0, b0=None, params: ShapeModelParams = ShapeModelParams(),
        tree: cKDTree | None = None) -> ShapeFit:
    """Fit the model to the scan (points, outward unit normals in {B}) from the pose ``T0``
    ({P} -> {B}; a similarity is accepted, its scale is taken out about the chest centre)
    and coefficients ``b0`` (None: the mean body).

    Each pair's residual is n·(Y_v - q) for a model vertex v and a scan point q with the
    scan's normal n; d Y_v = ω × (Y_v - c) + τ + R U_v db, so a pair's Jacobian row is
    nᵀ G_v with G_v = [-[Y_v - c]_x | I | R U_v] (3 x (6 + K)), and the Gauss-Newton system
    is Σ_v G_vᵀ N_v G_v, Σ_v G_vᵀ h_v (``_accumulate``) plus the prior."""
    t_start = time.perf_counter()
    pts = np.asarray(points, float)
    nrm = np.asarray(normals, float)
    tree = tree or cKDTree(pts)
    T0 = np.asarray(T0, float)
    s0 = float(np.cbrt(np.linalg.det(T0[:3, :3])))
    Rm = T0[:3, :3] / s0
    cc = model.mean.mean(axis=0)
    # the pose without its scale, keeping the chest centre where the similarity put it
    t = s0 * Rm @ cc + T0[:3, 3] - Rm @ cc
    K = len(model.sd)
    m = len(model.mean)
    b = np.zeros(K) if b0 is None else np.asarray(b0, float).copy()
    prior = params.prior_weight / model.sd ** 2
    w_r = 1.0 / params.noise_m ** 2
    n_pairs = 0
    # Only scan points near the chest can pair: searching the rest of the trunk for its
    # nearest model vertex would be most of the fit's time. The subset is taken within
    # `margin` beyond the pair cut-off of the chest as it was then, and taken again whenever
    # a vertex has since moved farther than `margin` (so it never loses a pair).
    margin = 0.02
    Y_near = None
    for it in range(params.iterations):
        cap = params.distance_start_m + (params.distance_end_m - params.distance_start_m) * it / max(
            params.iterations - 1, 1)
        Y = model.shape(b) @ Rm.T + t
        if Y_near is None or np.max(np.linalg.norm(Y - Y_near, axis=1)) > margin:
            Y_near = Y
            near = np.isfinite(cKDTree(Y).query(pts, distance_upper_bound=params.distance_start_m + margin)[0])
            pts_s, nrm_s = pts[near], nrm[near]
        c = Y.mean(axis=0)
        d1, q1 = tree.query(Y, distance_upper_bound=cap)             # model -> scan
        v1 = np.flatnonzero(np.isfinite(d1))
        q1 = q1[v1]
        d2, v2 = cKDTree(Y).query(pts_s, distance_upper_bound=cap)   # scan -> model
        q2 = np.flatnonzero(np.isfinite(d2))
        v = np.concatenate([v1, v2[q2]])
        q = np.concatenate([pts[q1], pts_s[q2]])
        n = np.concatenate([nrm[q1], nrm_s[q2]])
        n_pairs = len(v)
        if n_pairs < params.min_pairs:
            raise FitError(f"only {n_pairs} model/scan pairs within {cap * 1000:.0f} mm")
        r = np.einsum("ij,ij->i", n, Y[v] - q)
        w = w_r / (1.0 + (r / params.kernel_m) ** 2)
        N, h = _accumulate(v, n, r, w, m)
        G = np.concatenate([-_skew(Y - c), np.broadcast_to(np.eye(3), (m, 3, 3)),
                            np.einsum("kmj,ij->mik", model.modes, Rm)], axis=2)   # (m, 3, 6 + K)
        Gf = G.reshape(3 * m, -1)
        A = Gf.T @ (N @ G).reshape(3 * m, -1)
        g = Gf.T @ h.reshape(-1)
        A[6:, 6:] += np.diag(prior)
        g[6:] += prior * b
        try:
            dx = -np.linalg.solve(A, g)
        except np.linalg.LinAlgError:
            raise FitError("the fit's normal equations are singular (a flat or empty scan?)") from None
        dR = _rotation(dx[:3])
        Rm = dR @ Rm
        t = dR @ (t - c) + c + dx[3:6]
        b = b + dx[6:]
    if not np.all(np.isfinite(b)) or not np.all(np.isfinite(t)):
        raise FitError("the fit diverged")
    Y = model.shape(b) @ Rm.T + t
    d, j = tree.query(Y, distance_upper_bound=params.distance_end_m)
    ok = np.isfinite(d)
    off = np.einsum("ij,ij->i", nrm[j[ok]], Y[ok] - pts[j[ok]])  # off the scan's surface, not its sampling
    rms = float(np.sqrt(np.mean(off ** 2))) if ok.any() else float("inf")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rm, t
    return ShapeFit(point_B=model.pmi(b) @ Rm.T + t, T_B_P=T, coefficients=b, vertices_B=Y, n_pairs=n_pairs,
                    rms_m=rms, elapsed_s=time.perf_counter() - t_start)


class FitError(RuntimeError):
    """The shape model could not be fitted (the multi-atlas point stands)."""
