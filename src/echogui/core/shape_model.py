"""A statistical shape model of the chest, fitted to the scan: the PMI of *this* body.

Every body here is a MakeHuman hm08 mesh, so vertex i is the same anatomical point on every
body. The model is a principal-component model of the chest-front vertices with each
member's PMI appended to its shape vector: x = μ + Σ_k b_k u_k, the PMI's rows of u_k moving
the target with the surface. Its members (resources/shape_model/, made by
tools/make_shape_model.py) are 80 seeded MakeHuman bodies of their own family, never a
patient of any benchmark, each also under three smooth random deformations with its PMI found
again by the contract's rule, so that a local bulge the MakeHuman targets cannot make is not
read as a change of build. The region is the chest front that neither the arms' nor the
neck's skinning moves: a posture never changes it.

Fit (``fit``): rigid T ({P} -> {B}) and b minimise
    Σ w(r) r²/σ_r²  +  λ Σ_k b_k²/σ_k²,   r = n_q·(T x_j(b) - q)
over correspondences both ways (each model vertex to its nearest scan point, each scan point
near the model to its nearest model vertex; point-to-plane on the scan's normals, pairs
farther than a shrinking distance dropped) by Gauss-Newton. The weights are Cauchy, and
*one-sided beyond the occlusion margin*: a LiDAR sees the first surface, so a scan point more
than ``occlusion_m`` in front of the model (a hand on the abdomen, a forearm) is an occluder
and carries no weight, while the model may never lie in front of the skin it sees. The
pose's scale is not a parameter: body size is one of the model's directions. The PMI is then
μ_p + Σ b_k u_k,p mapped by T. Pure numpy + scipy's k-d tree: deterministic.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from echogui.core.errors import InputError


@dataclass(frozen=True)
class ShapeModelParams:
    modes: int = 30                     # principal directions kept (measured on the tune family)
    prior_weight: float = 40.0          # λ: the Mahalanobis prior on the coefficients (tune family:
                                        # 1 let the chest slide 10 cm along the trunk by deforming,
                                        # 40 halved the mean error, 120 was too stiff)
    noise_m: float = 0.003              # σ_r: the residual scale the prior is weighed against
    kernel_m: float = 0.005             # Cauchy width on the point-to-plane residuals
    occlusion_m: float = 0.006          # a scan point this far in front of the model: an occluder
    iterations: int = 30
    distance_start_m: float = 0.040     # pair cut-off, shrinking linearly over the iterations
    distance_end_m: float = 0.008
    min_pairs: int = 200


@dataclass(frozen=True)
class ShapeModel:
    members: tuple                      # names of the member bodies
    vertex_index: np.ndarray            # (m,) hm08 vertex indices of the chest front
    mean: np.ndarray                    # (m, 3) {P}
    modes: np.ndarray                   # (K, m, 3) unit principal directions (with the PMI rows)
    pmi_mean: np.ndarray                # (3,)
    pmi_modes: np.ndarray               # (K, 3)
    sd: np.ndarray                      # (K,) σ_k
    coefficients: dict = field(repr=False)  # member name -> (K,) its own b
    gender_weights: np.ndarray | None = field(default=None, repr=False)  # (K + 1,): gender ≈ w0 + w·b
    centre_P: np.ndarray | None = None  # (n, 3) each member's chest centroid in its own {P}: the
                                        # model is centred (translations are the pose's, not a mode)

    def truncated(self, k: int) -> "ShapeModel":
        """The same model with its first k directions only (a coarse search)."""
        k = min(k, len(self.sd))
        return ShapeModel(self.members, self.vertex_index, self.mean, self.modes[:k], self.pmi_mean,
                          self.pmi_modes[:k], self.sd[:k], {}, None, self.centre_P)

    def shape(self, b) -> np.ndarray:
        return self.mean + np.einsum("k,kmj->mj", np.asarray(b, float), self.modes)

    def pmi(self, b) -> np.ndarray:
        return self.pmi_mean + np.asarray(b, float) @ self.pmi_modes

    def gender(self, b) -> float:
        """MakeHuman gender (0 female .. 1 male) the coefficients imply (least squares over the members)."""
        if self.gender_weights is None:
            return float("nan")
        return float(self.gender_weights[0] + np.asarray(b, float) @ self.gender_weights[1:])


@dataclass
class ShapeFit:
    point_B: np.ndarray                 # the model's PMI in {B}
    T_B_P: np.ndarray                   # rigid {P} -> {B}
    coefficients: np.ndarray            # b
    vertices_B: np.ndarray              # the fitted chest vertices in {B} (for display)
    n_pairs: int
    rms_m: float                        # model vertices off the scan surface (point-to-plane, pairs
                                        # within distance_end_m, occluders left out)
    coverage: float                     # fraction of model vertices with a scan point within distance_end_m
    cost: float                         # the robust objective at the end (data term per pair + prior)
    pmi_cov_B: np.ndarray               # (3,3) the PMI's Gauss-Newton covariance (data and prior)
    elapsed_s: float


class FitError(RuntimeError):
    """The shape model could not be fitted."""


@dataclass(frozen=True)
class Members:
    names: tuple
    sex: tuple
    gender: np.ndarray                  # (n,)
    vertex_index: np.ndarray            # (m,)
    vectors: np.ndarray                 # (n, 3m + 3): region vertices then the PMI, {P}, metres
    region: dict = field(default_factory=dict)  # how the region was cut (members.json 'region')


_CACHE: dict = {}
_LOCK = threading.Lock()


def load_members(directory: Path | None = None) -> Members:
    """The shipped members (resources/shape_model/members.npz), memoised; InputError if missing."""
    from echogui import paths

    d = Path(directory) if directory is not None else paths.SHAPE_MODEL_DIR
    key = ("members", str(d))
    with _LOCK:
        hit = _CACHE.get(key)
    if hit is not None:
        return hit
    path = d / "members.npz"
    try:
        meta = json.loads((d / "members.json").read_text())
        with np.load(path, allow_pickle=False) as z:
            idx = z["vertex_index"].astype(np.int64)
            vec = z["quanta"].astype(np.float64) * float(meta["quantum_m"])
            out = Members(tuple(str(n) for n in z["names"]), tuple(str(s) for s in z["sex"]),
                          z["gender"].astype(float), idx, vec, dict(meta.get("region") or {}))
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(f"cannot read the chest shape model ({exc}); regenerate it with "
                         "tools/make_shape_model.py", path) from None
    if out.vectors.shape != (len(out.names), 3 * len(idx) + 3) or not np.all(np.isfinite(out.vectors)):
        raise InputError("the chest shape model's members are malformed", path)
    with _LOCK:
        _CACHE[key] = out
    return out


def region_landmarks(vertices_B, T_B_P, region: dict) -> dict[str, np.ndarray]:
    """Where a fitted chest's region says the xiphisternal junction and the sternoclavicular
    joints lie ({B}, on the fitted chest's centre line): the region runs from
    ``region['below_xiphoid_m']`` below the one to ``region['above_clavicle_m']`` above the
    other along the chest's head axis ({P} y mapped by T_B_P), so its ends give their levels."""
    V, T = np.asarray(vertices_B, float), np.asarray(T_B_P, float)
    head, c = T[:3, 1] / np.linalg.norm(T[:3, 1]), T[:3, 3]
    s = V @ head
    at = lambda level: c + head * (level - c @ head)  # noqa: E731
    sc = at(float(s.max()) - float(region["above_clavicle_m"]))
    return {"xiphisternal_junction": at(float(s.min()) + float(region["below_xiphoid_m"])),
            "sternoclavicular_joint_left": sc, "sternoclavicular_joint_right": sc}


def chest_model(params: ShapeModelParams = ShapeModelParams(), exclude=(), sexes=(),
                directory: Path | None = None) -> ShapeModel:
    """The model over the shipped members (minus ``exclude``, by body id: a body's deformed
    copies go with it; only ``sexes`` when given), ``params.modes`` directions; memoised."""
    ex = tuple(sorted({exclude} if isinstance(exclude, str) else set(exclude or ())))
    key = ("model", str(directory), params.modes, ex, tuple(sexes))
    with _LOCK:
        hit = _CACHE.get(key)
    if hit is not None:
        return hit
    mem = load_members(directory)
    keep = [i for i, n in enumerate(mem.names)
            if n.split("~")[0] not in ex and (not sexes or mem.sex[i] in sexes)]
    model = build(mem.vectors[keep], [mem.names[i] for i in keep], mem.vertex_index, params.modes, mem.gender[keep])
    with _LOCK:
        _CACHE[key] = model
    return model


def build(vectors, names, vertex_index, modes: int = 0, gender=None) -> ShapeModel:
    """PCA of member vectors (n, 3m + 3), each first moved so that its chest centroid is at
    the origin (the pose carries every translation: a mode that only slid the chest along the
    body would trade with the pose and leave the fit ill-conditioned); ``modes`` <= 0 keeps
    all n - 1."""
    X = np.asarray(vectors, float).copy()
    n = len(X)
    if n < 3:
        raise ValueError("a shape model needs at least 3 members")
    m = len(vertex_index)
    centre = X[:, :3 * m].reshape(n, m, 3).mean(axis=1)
    X -= np.tile(centre, m + 1)
    mu = X.mean(axis=0)
    _, S, Vt = np.linalg.svd(X - mu, full_matrices=False)
    K = n - 1 if modes <= 0 else min(modes, n - 1)
    U = Vt[:K]
    coef = (X - mu) @ U.T
    gw = None
    if gender is not None:
        A = np.hstack([np.ones((n, 1)), coef])
        gw = np.linalg.lstsq(A, np.asarray(gender, float), rcond=None)[0]
    return ShapeModel(members=tuple(names), vertex_index=np.asarray(vertex_index), mean=mu[:3 * m].reshape(m, 3),
                      modes=U[:, :3 * m].reshape(K, m, 3), pmi_mean=mu[3 * m:], pmi_modes=U[:, 3 * m:],
                      sd=S[:K] / np.sqrt(n - 1), coefficients={nm: coef[i] for i, nm in enumerate(names)},
                      gender_weights=gw, centre_P=centre)


def _rotation(omega) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(omega).as_matrix()


def _rotvec(R) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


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


def _weights(r, params: ShapeModelParams):
    w = (1.0 / params.noise_m ** 2) / (1.0 + (r / params.kernel_m) ** 2)
    if params.occlusion_m > 0:
        w = np.where(r < -params.occlusion_m, 0.0, w)  # the scan point is in front: an occluder
    return w


def fit(model: ShapeModel, points, normals, T0, b0=None, params: ShapeModelParams = ShapeModelParams(),
        tree: cKDTree | None = None, rigid_only: bool = False, iterations: int | None = None,
        distance_start_m: float | None = None, pose_prior: tuple | None = None) -> ShapeFit:
    """Fit the model to the scan (points, outward unit normals in {B}) from the pose ``T0``
    ({P} -> {B}; a similarity is accepted, its scale is taken out about the chest centre)
    and coefficients ``b0`` (None: the mean body). ``rigid_only`` keeps b fixed (the coarse
    search of a start). ``pose_prior`` = (T_ref, σ_t m, σ_r rad) holds the chest's pose near
    T_ref (the shape may then explain the scan's detail without the chest sliding along it).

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
    n_it = params.iterations if iterations is None else iterations
    d_start = params.distance_start_m if distance_start_m is None else distance_start_m
    n_pairs = 0
    # Only scan points near the chest can pair: searching the rest of the trunk for its
    # nearest model vertex would be most of the fit's time. The subset is taken within
    # `margin` beyond the pair cut-off of the chest as it was then, and taken again whenever
    # a vertex has since moved farther than `margin` (so it never loses a pair).
    margin = 0.02
    Y_near = None
    A = None
    for it in range(n_it):
        cap = d_start + (params.distance_end_m - d_start) * it / max(n_it - 1, 1)
        Y = model.shape(b) @ Rm.T + t
        if Y_near is None or np.max(np.linalg.norm(Y - Y_near, axis=1)) > margin:
            Y_near = Y
            near = np.isfinite(cKDTree(Y).query(pts, distance_upper_bound=d_start + margin)[0])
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
        w = _weights(r, params)
        N, h = _accumulate(v, n, r, w, m)
        if rigid_only:
            G = np.concatenate([-_skew(Y - c), np.broadcast_to(np.eye(3), (m, 3, 3))], axis=2)
        else:
            G = np.concatenate([-_skew(Y - c), np.broadcast_to(np.eye(3), (m, 3, 3)),
                                np.einsum("kmj,ij->mik", model.modes, Rm)], axis=2)   # (m, 3, 6 + K)
        Gf = G.reshape(3 * m, -1)
        A = Gf.T @ (N @ G).reshape(3 * m, -1)
        g = Gf.T @ h.reshape(-1)
        if not rigid_only:
            A[6:, 6:] += np.diag(prior)
            g[6:] += prior * b
        if pose_prior is not None:
            T_ref, s_t, s_r = pose_prior
            A[3:6, 3:6] += np.eye(3) / s_t ** 2
            g[3:6] += (t - T_ref[:3, 3]) / s_t ** 2
            A[:3, :3] += np.eye(3) / s_r ** 2
            g[:3] += _rotvec(Rm @ T_ref[:3, :3].T) / s_r ** 2
        try:
            dx = -np.linalg.solve(A, g)
        except np.linalg.LinAlgError:
            raise FitError("the fit's normal equations are singular (a flat or empty scan?)") from None
        dR = _rotation(dx[:3])
        Rm = dR @ Rm
        t = dR @ (t - c) + c + dx[3:6]
        if not rigid_only:
            b = b + dx[6:]
    if not np.all(np.isfinite(b)) or not np.all(np.isfinite(t)):
        raise FitError("the fit diverged")
    Y = model.shape(b) @ Rm.T + t
    d, j = tree.query(Y, distance_upper_bound=params.distance_end_m)
    ok = np.isfinite(d)
    off = np.einsum("ij,ij->i", nrm[j[ok]], Y[ok] - pts[j[ok]])  # off the scan's surface, not its sampling
    seen = off >= -params.occlusion_m
    rms = float(np.sqrt(np.mean(off[seen] ** 2))) if seen.any() else float("inf")
    # the robust objective at the end: Cauchy data term over the final pairs, plus the prior
    rr = r / params.kernel_m
    data = np.where(r < -params.occlusion_m, 0.0, np.log1p(rr ** 2))
    cost = float(np.mean(data)) + float(np.sum(prior * b ** 2)) / max(n_pairs, 1)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rm, t
    return ShapeFit(point_B=model.pmi(b) @ Rm.T + t, T_B_P=T, coefficients=b, vertices_B=Y, n_pairs=n_pairs,
                    rms_m=rms, coverage=float(ok.mean()), cost=cost,
                    pmi_cov_B=_pmi_covariance(model, A, b, Rm, t, rigid_only), elapsed_s=time.perf_counter() - t_start)


def _pmi_covariance(model, A, b, Rm, t, rigid_only) -> np.ndarray:
    """Covariance of the mapped PMI from the last Gauss-Newton system (A = JᵀWJ + prior, W in
    1/σ_r² units): J_p = [-[p - c]_x | I | R U_p] at the solution."""
    if A is None:
        return np.full((3, 3), np.nan)
    Y = model.shape(b) @ Rm.T + t
    c = Y.mean(axis=0)
    p = model.pmi(b) @ Rm.T + t
    Jp = np.concatenate([-_skew((p - c)[None])[0], np.eye(3)] + ([] if rigid_only else [Rm @ model.pmi_modes.T]),
                        axis=1)
    try:
        cov = Jp @ np.linalg.solve(A, Jp.T)
    except np.linalg.LinAlgError:
        return np.full((3, 3), np.nan)
    return 0.5 * (cov + cov.T)
