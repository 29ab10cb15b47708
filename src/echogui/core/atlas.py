"""Multi-atlas transfer of the PMI: every shipped phantom as a chest template.

The 'ours' registration maps one of two template bodies (male/female average) onto the
scan; its error is mostly the *shape* difference between that body and the patient (a
large cup slides the template toward the feet, a male chest toward the head). Here every
phantom of ``resources/phantoms`` is an atlas with its own ground-truth PMI:

1. Atlas clouds are built at run time from the meshes the way ``templates/`` are built
   (rays along -z over the chest on a ``pitch_m`` grid aligned with the PMI's ray,
   front-facing first hits) and memoised in-process.
2. 'ours' runs first with the two shipped templates (patient-frame init, robust ICP,
   scale search, affine). Its similarity fit is the single start for every atlas: the atlas
   is put onto the template's chest (crop centroids and extents matched in {P}, which all
   bodies share) and refined by the same robust scaled ICP, a small scale search and the
   regularised affine fit.
3. Each atlas's PMI goes through its own fit; the mapped points of the ``k`` best-fitting
   atlases (two-sided truncated cost, as 'ours' ranks its hypotheses) are fused by a
   weighted geometric median, and the contract's last step (nearest scan point, PCA
   normal) is left to ``probe_pose`` as for the other methods.

``exclude`` removes atlases by name: benchmarks pass the subject's own phantom
(leave-one-out); in real use nothing is excluded.

The steps above are the 'atlas' method (one start, from the template fit). 'multiatlas'
(and the first stage of 'ours', the default, which ends with core/shape_model.py fitted from
this result) is ``register_multistart`` at the end of this file: no template stage; every atlas
(and both templates, as members) starts from 3 patient-frame placements 8 cm apart along
the head axis on 2 cm voxel copies of atlas and scan, one coarse robust ICP each (45
starts, ~3 ms each); the best start of each atlas is kept, the ``refine`` best atlases get
a robust ICP + regularised affine on their 1 cm copies, and the ``k`` best by two-sided
cost are fused as above (fitness: every atlas point). The per-atlas jobs run on
``threads`` threads in a fixed order, so the result does not depend on the thread count.
Measured on the held-out phantoms (benchmarks/accuracy.py), not adopted: a scale search
per atlas, CPD non-rigid transfer of p_T, a rigid patch ICP around p_T, a locally weighted
affine, projecting p_T along -anterior, ranking by the local cost near p_T (each within
±0.5 mm of the mean or worse; CPD and the patch ICP much worse, 10.4 mm mean); fusing 3 or
7 atlases, 5 starts 5 cm apart, 1.2 or 1.6 cm start clouds, refining at 5 mm: within
±0.4 mm, only slower. Atlas clouds (and their voxel copies) depend only on the phantom set:
``estimate()`` builds them on a background thread (``prefetch``) while the scan is
preprocessed, and they are kept in a cache file (``cache_dir()``) between processes.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from echogui.core.phantoms import list_phantoms, load_phantom


@dataclass(frozen=True)
class Atlas:
    """Template-like (``points``, ``p_T``, ``n_T``), in the phantom frame {P} of its body."""

    name: str
    points: np.ndarray
    normals: np.ndarray
    p_T: np.ndarray
    n_T: np.ndarray
    sex: str = ""
    meta: dict = field(default_factory=dict, repr=False)
    # the body's hm08 mesh vertices in {P} and which of them are chest front (the crop below,
    # facing up): what core/shape_model.py builds its model from; None for the templates
    vertices: np.ndarray | None = field(default=None, repr=False)
    chest: np.ndarray | None = field(default=None, repr=False)


_CACHE: dict = {}
_LOCK = threading.Lock()


def build_atlas(name: str, pitch_m: float = 0.005, directory: Path | None = None, min_normal_z: float = 0.2,
                below_xiphoid_m: float = 0.08, above_clavicle_m: float = 0.03, lateral_fraction: float = 0.83) -> Atlas:
    """One body's chest-front cloud as a LiDAR looking down sees it (templates/README.md)."""
    import open3d as o3d

    ph = load_phantom(name, directory)
    lm = ph.landmarks_m
    # The shipped templates reach ~0.83 of the shoulder-joint half-width: their arm-weight
    # filter drops the shoulder caps. The meshes carry no skinning weights, so the same
    # fraction of the width stands in for it.
    x_mid = 0.5 * (lm["shoulder_joint_right"][0] + lm["shoulder_joint_left"][0])
    half = 0.5 * (lm["shoulder_joint_left"][0] - lm["shoulder_joint_right"][0]) * lateral_fraction
    x_lo, x_hi = x_mid - half, x_mid + half
    y_lo = lm["xiphisternal_junction"][1] - below_xiphoid_m
    y_hi = max(lm["sternoclavicular_joint_left"][1], lm["sternoclavicular_joint_right"][1]) + above_clavicle_m
    px, py = ph.pmi_m[0], ph.pmi_m[1]
    # Grid aligned so that one ray is the PMI's own ray (as for the shipped templates).
    xs = px + pitch_m * np.arange(np.ceil((x_lo - px) / pitch_m), np.floor((x_hi - px) / pitch_m) + 1)
    ys = py + pitch_m * np.arange(np.ceil((y_lo - py) / pitch_m), np.floor((y_hi - py) / pitch_m) + 1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    top = float(ph.vertices[:, 2].max()) + 0.05
    n = X.size
    rays = np.zeros((n, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2] = X.ravel(), Y.ravel(), top
    rays[:, 5] = -1.0
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(ph.vertices.astype(np.float32)),
                        o3d.core.Tensor(ph.faces.astype(np.uint32)))
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy().astype(float)
    nrm = hit["primitive_normals"].numpy().astype(float)
    ok = np.isfinite(t)
    t[~ok] = 0.0
    nrm[ok] /= np.linalg.norm(nrm[ok], axis=1, keepdims=True)
    nrm[ok] *= np.sign(nrm[ok, 2:3] + 1e-12)  # face winding aside, out of the body = +z here
    # Front-facing only, and well above the bed: arms lying on the mattress never enter.
    pts = rays[:, :3].astype(float) + t[:, None] * np.array([0.0, 0.0, -1.0])
    chest_floor = 0.5 * float(ph.pmi_m[2])
    keep = ok & (nrm[:, 2] > min_normal_z) & (pts[:, 2] > chest_floor)
    sex = str(ph.meta.get("sex", ""))
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(ph.vertices),
                                     o3d.utility.Vector3iVector(ph.faces.astype(np.int32)))
    vn = np.asarray(mesh.compute_vertex_normals().vertex_normals)  # hm08 winds its faces outward
    V = ph.vertices
    chest = ((V[:, 0] > x_lo) & (V[:, 0] < x_hi) & (V[:, 1] > y_lo) & (V[:, 1] < y_hi)
             & (vn[:, 2] > min_normal_z) & (V[:, 2] > chest_floor))
    return Atlas(name=name, points=pts[keep], normals=nrm[keep], p_T=ph.pmi_m.copy(), n_T=ph.pmi_normal.copy(),
                 sex=sex, meta={"pitch_m": pitch_m, "n_points": int(keep.sum())},
                 vertices=np.asarray(V, float), chest=chest)


def load_atlases(exclude=(), pitch_m: float = 0.005, directory: Path | None = None) -> dict[str, Atlas]:
    """Every shipped phantom as an atlas (memoised in-process and on disk), minus ``exclude``."""
    key = (str(directory), pitch_m)
    with _LOCK:
        if key not in _CACHE:
            names = list_phantoms(directory)
            _CACHE[key] = _read_disk_cache(names, pitch_m, directory)
            if _CACHE[key] is None:
                _CACHE[key] = {n: build_atlas(n, pitch_m, directory) for n in names}
                _write_disk_cache(_CACHE[key], pitch_m, directory)
        allat = _CACHE[key]
    ex = {exclude} if isinstance(exclude, str) else set(exclude or ())
    return {n: a for n, a in allat.items() if n not in ex}


# The atlas clouds depend only on the phantom files and the build parameters, and ray
# casting 13 meshes costs ~0.2 s of CPU a process: they are kept in a cache file named by a
# hash of both (a changed phantom, or a new one, is a new name). Any problem reading or
# writing it just means building them again.
_CACHE_VERSION = "atlas-v1"


def cache_dir() -> Path:
    """$ECHOGUI_CACHE_DIR, else $XDG_CACHE_HOME/echogui, else ~/.cache/echogui."""
    import os

    if os.environ.get("ECHOGUI_CACHE_DIR"):
        return Path(os.environ["ECHOGUI_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "echogui"


def _cache_path(names, pitch_m, directory) -> Path:
    import hashlib
    import inspect

    from echogui import paths

    d = paths.PHANTOMS_DIR if directory is None else Path(directory)
    h = hashlib.sha256(f"{_CACHE_VERSION} {pitch_m!r} {inspect.signature(build_atlas)}".encode())
    # this module's own bytes too: an edit to how atlases are built must never be served a
    # cache file written by the old code (forgetting to bump _CACHE_VERSION is too easy)
    h.update(Path(__file__).read_bytes())
    for n in names:
        for suffix in (".json", ".ply"):
            h.update(n.encode() + suffix.encode())
            h.update((d / f"{n}{suffix}").read_bytes())
    return cache_dir() / f"atlases-{h.hexdigest()[:24]}.npz"


def _read_disk_cache(names, pitch_m, directory):
    import json

    try:
        path = _cache_path(names, pitch_m, directory)
        if not path.is_file():
            return None
        with np.load(path, allow_pickle=False) as z:
            if json.loads(str(z["names"])) != list(names):
                return None
            out = {}
            for i, n in enumerate(names):
                meta = json.loads(str(z[f"meta{i}"]))
                out[n] = Atlas(name=n, points=z[f"points{i}"], normals=z[f"normals{i}"], p_T=z[f"p_T{i}"],
                               n_T=z[f"n_T{i}"], sex=meta.pop("sex"), meta=meta, vertices=z[f"vertices{i}"],
                               chest=z[f"chest{i}"])
            return out
    except Exception:  # noqa: BLE001 - a bad cache is rebuilt
        return None


def _write_disk_cache(atlases, pitch_m, directory):
    import json
    import os
    import tempfile

    try:
        names = list(atlases)
        path = _cache_path(names, pitch_m, directory)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {"names": np.array(json.dumps(names))}
        for i, n in enumerate(names):
            a = atlases[n]
            arrays.update({f"points{i}": a.points, f"normals{i}": a.normals, f"p_T{i}": a.p_T, f"n_T{i}": a.n_T,
                           f"meta{i}": np.array(json.dumps(dict(a.meta, sex=a.sex))),
                           f"vertices{i}": a.vertices, f"chest{i}": a.chest})
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except Exception:  # noqa: BLE001 - no cache, no harm
        try:
            os.unlink(tmp)
        except Exception:  # noqa: BLE001
            pass
        return
    # A new file means the others were written by other code or phantoms (an update): they
    # would never be read again, and a bedside PC would collect one per update.
    for old in path.parent.glob("atlases-*.npz"):
        if old != path:
            try:
                old.unlink()
            except OSError:
                pass


# ---------------------------------------------------------------------------------------


def _crop_frame(pts):
    """Centre and extent (x, y) of a chest crop: used to put one body's crop onto another's."""
    lo, hi = np.percentile(pts[:, :2], [5, 95], axis=0)
    top = np.percentile(pts[:, 2], 95)
    return np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), top]), hi - lo


def _atlas_init(T_tpl, tpl_pts, atlas_pts):
    """Similarity atlas {P} -> {B}: the atlas crop scaled/shifted onto the template crop
    (both in the shared {P} convention), then the template's own fit."""
    c_t, e_t = _crop_frame(tpl_pts)
    c_a, e_a = _crop_frame(atlas_pts)
    s = float(np.sqrt(np.prod(e_t / e_a)))
    A = np.eye(4)
    A[:3, :3] *= s
    A[:3, 3] = c_t - s * c_a
    return T_tpl @ A


def _prepare(atlas, params):
    """Per-atlas clouds for the fit, memoised: normals and the coarse copy do not depend on the scan."""
    from echogui.core import registration as R

    key = (id(atlas), params.voxel_m, params.coarse_voxel_m, params.normal_radius_m, params.footprint_cell_m)
    with _LOCK:
        hit = _CACHE.get(("prep",) + key)
    if hit is None:
        src = R._with_normals(atlas.points, params, np.array([0.0, 0.0, 1.0]))
        coarse = src.voxel_down_sample(params.coarse_voxel_m)
        hit = (atlas, src, coarse, R._Footprint(atlas.points, params.footprint_cell_m))
        with _LOCK:
            _CACHE[("prep",) + key] = hit  # holds `atlas` so its id() is not reused
    return hit[1:]


def _coarse_fit(atlas, T0, ctx, params):
    """Stage 1, every atlas: one coarse robust ICP from the start and its two-sided cost."""
    from echogui.core import registration as R

    src, coarse, fp = _prepare(atlas, params)
    Tc = scaled_icp(coarse, ctx["scan"], T0, 1.0, params.coarse_distance_m, params)
    eh, ea = R._axis_errors_deg(Tc[:3, :3], ctx["head"], ctx["anterior"])
    if max(eh, ea) > params.max_axis_angle_deg:
        return None
    cap = params.cost_cap_m
    pts = np.asarray(coarse.points)
    c = R._truncated_cost(R._apply(Tc, pts), ctx["tree"], cap) + fp.cost(Tc, ctx["scan_pts"], cap)
    return float(c), Tc


def _fit_atlas(atlas, Tc, ctx, params, scales):
    """Stage 2, the best few: scale search, fine robust ICP, regularised affine."""
    if not scales:
        return None  # 'atlas' always searches its scales: none given, nothing fitted
    src, coarse, fp = _prepare(atlas, params)
    return _refine_fit(atlas, Tc, ctx, params, coarse, fp, scales, fine=src)


def _refine_fit(atlas, Tc, ctx, params, coarse, fp, scales, fine, iterations=None):
    """From the start fit Tc: the relative `scales` searched by ICP on `coarse` (none: Tc as
    it is), robust ICP on `fine`, then the regularised affine where it lowers the two-sided
    cost (scored with the similarity's footprint). Shared by 'atlas' and the multi-start."""
    from echogui.core import registration as R

    coarse_pts, fine_pts = np.asarray(coarse.points), np.asarray(fine.points)
    scan_pts, tree = ctx["scan_pts"], ctx["tree"]
    cap = params.cost_cap_m
    best = None if scales else (None, Tc)
    for rel in scales:
        Tf = R._scaled_icp(coarse, ctx["scan"], Tc, rel, params.icp_distance_m * 1.5, params)
        st = R._similarity_scale(Tf)
        eh, ea = R._axis_errors_deg(Tf[:3, :3], ctx["head"], ctx["anterior"])
        if not (params.scale_min <= st <= params.scale_max) or max(eh, ea) > params.max_axis_angle_deg:
            continue
        c = R._truncated_cost(R._apply(Tf, coarse_pts), tree, cap) + fp.cost(Tf, scan_pts, cap)
        if best is None or c < best[0]:
            best = (c, Tf)
    if best is None:
        return None
    T_sim = R._scaled_icp(fine, ctx["scan"], best[1], 1.0, params.icp_distance_m, params, iterations=iterations)
    c_fp = fp.cost(T_sim, scan_pts, cap)
    c_sim = R._truncated_cost(R._apply(T_sim, fine_pts), tree, cap) + c_fp
    T_fit, c_fit = T_sim, c_sim
    if params.affine:
        T_aff = R._affine_refine(fine_pts, T_sim, scan_pts, tree, params)
        c_aff = R._truncated_cost(R._apply(T_aff, fine_pts), tree, cap) + c_fp
        if c_aff <= c_sim:
            T_fit, c_fit = T_aff, c_aff
    f, rmse = R._fitness(R._apply(T_fit, atlas.points), tree, params.icp_distance_m)
    return dict(T_sim=T_sim, T_fit=T_fit, cost=float(c_fit), fitness=f, rmse=rmse,
                point=R._apply(T_fit, atlas.p_T[None])[0], scale=R._similarity_scale(T_sim))


def _fuse(fits, atlases, k, weight_sigma_m, fusion, ctx, params):
    """The ``k`` best fits by two-sided cost, their mapped PMIs fused (weights
    exp(-(c - c_min)² / 2σ²) on the rms cost; weighted geometric median or mean), and the
    best atlas's cloud as aligned with its fitness. Shared by 'atlas' and the multi-start.
    Returns (names, rms costs, weights, points, fused point, aligned, fitness, inlier rmse)."""
    from echogui.core import registration as R

    names = sorted(fits, key=lambda n: (fits[n]["cost"], n))[:k]
    c = np.sqrt([fits[n]["cost"] for n in names])
    w = np.exp(-((c - c.min()) ** 2) / (2 * weight_sigma_m ** 2))
    P = np.array([fits[n]["point"] for n in names])
    p = weighted_geometric_median(P, w) if fusion == "median" else (w / w.sum()) @ P
    aligned = R._apply(fits[names[0]]["T_fit"], atlases[names[0]].points)
    f, rmse = R._fitness(aligned, ctx["tree"], params.icp_distance_m)
    return names, c, w, P, p, aligned, f, rmse


def weighted_geometric_median(P, w, iterations=50, eps=1e-7):
    """Weiszfeld's algorithm: robust to one or two atlases that fitted somewhere else."""
    P = np.asarray(P, float)
    w = np.asarray(w, float) / np.sum(w)
    x = w @ P
    for _ in range(iterations):
        d = np.maximum(np.linalg.norm(P - x, axis=1), eps)
        x_new = (w / d) @ P / np.sum(w / d)
        if np.linalg.norm(x_new - x) < 1e-7:
            return x_new
        x = x_new
    return x


@dataclass(frozen=True)
class AtlasParams:
    k: int = 5                        # atlases fused
    pitch_m: float = 0.005
    scales: tuple = (1.0,)            # relative scale search per atlas; (0.9, 1, 1.1): same picks, +1 s
    fusion: str = "median"            # 'median' (weighted geometric) | 'mean'
    weight_sigma_m: float = 0.002     # w = exp(-(c - c_min)^2 / 2σ^2) on the rms two-sided cost
    exclude: tuple = ()
    refine: int = 6                   # atlases taken past the coarse stage (time: ~0.1 s each)


def register_atlas(points, normals, base, params, head_axis="+y", anterior_axis="+z", templates=None,
                   atlas_params: AtlasParams = AtlasParams(), ctx=None):
    """`base` is the 'ours' RegistrationResult (its similarity fit starts every atlas)."""
    from echogui.core import registration as R

    ap = atlas_params
    atlases = load_atlases(ap.exclude, ap.pitch_m)
    tpl = templates[base.template]
    coarse = {}
    for name, a in atlases.items():
        T0 = _atlas_init(base.T_B_template, np.asarray(tpl.points, float), a.points)
        r = _coarse_fit(a, T0, ctx, params)
        if r is not None:
            coarse[name] = r
    fits = {}
    for name in sorted(coarse, key=lambda n: (coarse[n][0], n))[: max(ap.refine, ap.k)]:
        r = _fit_atlas(atlases[name], coarse[name][1], ctx, params, ap.scales)
        if r is not None:
            fits[name] = r
    if not fits:
        base.info["atlas"] = {"reason": "no atlas fitted; kept the template's point"}
        return base
    names, c, w, P, p, aligned, f, rmse = _fuse(fits, atlases, ap.k, ap.weight_sigma_m, ap.fusion, ctx, params)
    best = fits[names[0]]
    converged = bool(f >= params.fitness_threshold)
    info = dict(base.info)
    info.update(template_point_B=base.template_point_B, atlas_used=names, atlas_weights=w.tolist(),
                atlas_points_B=P, atlas_costs_m={n: float(np.sqrt(fits[n]["cost"])) for n in fits},
                atlas_fitness={n: fits[n]["fitness"] for n in fits}, selection_cost_m=float(c.min()))
    reason = "" if converged else (f"best atlas {names[0]} reached fitness {f:.3f} < {params.fitness_threshold}")
    return R.RegistrationResult(T_B_template=best["T_sim"], scale=best["scale"], fitness=f, inlier_rmse_m=rmse,
                                converged=converged, reason=reason, attempts=base.attempts, template_point_B=p,
                                aligned_points=aligned, template=base.template, method="atlas", info=info)


def scaled_icp(src, tgt, T, rel_scale, dist, params):
    """registration._scaled_icp (its start transform is exact for any scale of T)."""
    from echogui.core import registration as R

    return R._scaled_icp(src, tgt, T, rel_scale, dist, params)


# ---------------------------------------------------------------------------------------
# 'ours': multi-start multi-atlas registration (no template stage)


@dataclass(frozen=True)
class MultiStartParams:
    k: int = 5                            # atlases fused
    refine: int = 5                       # atlases taken past the start stage
    head_offsets_m: tuple = (-0.08, 0.0, 0.08)  # starts per atlas, along the head axis
    start_voxel_m: float = 0.020          # atlas and scan clouds of the start stage
    start_distance_m: float = 0.04
    start_iterations: int = 25
    scales: tuple = ()                    # relative scale search per refined atlas (): none
    fusion: str = "median"
    weight_sigma_m: float = 0.002
    exclude: tuple = ()
    sexes: tuple = ()                     # restrict members by sex ('male' also keeps 'intermediate' ...)
    threads: int = 2                      # independent per-atlas jobs; each Open3D call single-threaded
    pitch_m: float = 0.005
    refine_coarse: bool = True            # ICP + affine on the coarse_voxel_m copy, not 5 mm: 3x faster
    fine_iterations: int | None = None    # None: RegistrationParams.coarse_iterations


def _prepare_ms(atlas, params, mp):
    """An atlas's clouds for the multi-start fit, memoised per process (they do not depend on
    the scan): 5 mm (fine ICP, affine, cost), ``coarse_voxel_m`` (scale search), and
    ``start_voxel_m`` (starts), plus its footprint. Source normals are not needed:
    point-to-plane ICP uses the scan's."""
    from echogui.core import registration as R

    key = ("ms", atlas.name, atlas.meta.get("pitch_m"), len(atlas.points), params.voxel_m, params.coarse_voxel_m,
           mp.start_voxel_m, params.footprint_cell_m)
    with _LOCK:
        hit = _CACHE.get(key)
    if hit is None or hit[0] is not atlas:
        src = R._pcd(atlas.points).voxel_down_sample(params.voxel_m)
        coarse = src.voxel_down_sample(params.coarse_voxel_m)
        start = src.voxel_down_sample(mp.start_voxel_m)
        hit = (atlas, src, coarse, start, R._Footprint(atlas.points, params.footprint_cell_m))
        with _LOCK:
            _CACHE[key] = hit
    return hit[1:]


def prepare(params, mp: "MultiStartParams | None" = None, directory: Path | None = None) -> dict:
    """Build (or fetch) every atlas and its multi-start clouds; returns the atlases by name."""
    mp = mp or MultiStartParams()
    atlases = load_atlases((), mp.pitch_m, directory)
    for a in atlases.values():
        _prepare_ms(a, params, mp)
    return atlases


_PREFETCH: dict = {}


def prefetch(params, mp: "MultiStartParams | None" = None) -> threading.Thread:
    """Start `prepare` on a background thread (once per process): `estimate()` calls this
    before preprocessing, so the atlases are ready on the second core when registration
    starts. Any error is left for the foreground call to raise."""
    mp = mp or MultiStartParams()
    key = (params.voxel_m, params.coarse_voxel_m, mp.start_voxel_m, params.footprint_cell_m, mp.pitch_m)
    with _LOCK:
        th = _PREFETCH.get(key)
        if th is None:
            def run():
                try:
                    prepare(params, mp)
                except Exception:  # noqa: BLE001 - the foreground call reports it
                    pass
            th = threading.Thread(target=run, name="atlas-prefetch", daemon=True)
            _PREFETCH[key] = th
            th.start()
    return th


def _start_atlas(atlas, ctx, params, mp):
    """Every start of one atlas: a coarse robust ICP each, ranked by the two-sided cost."""
    from echogui.core import registration as R

    src, coarse, start, fp = _prepare_ms(atlas, params, mp)
    pts = np.asarray(start.points)
    cap = params.cost_cap_m
    best = None
    tried = []
    starts = R.patient_frame_starts(np.asarray(coarse.points), ctx["scan_pts"], ctx["head"], ctx["anterior"],
                                    mp.head_offsets_m)
    for kind, T0 in starts:
        Tc = R._scaled_icp(start, ctx["scan_start"], T0, 1.0, mp.start_distance_m, params,
                           iterations=mp.start_iterations)
        s = R._similarity_scale(Tc)
        eh, ea = R._axis_errors_deg(Tc[:3, :3], ctx["head"], ctx["anterior"])
        if max(eh, ea) > params.max_axis_angle_deg or not (params.scale_min <= s <= params.scale_max):
            tried.append((kind, None))
            continue
        c = (R._truncated_cost(R._apply(Tc, pts), ctx["tree"], cap)
             + fp.cost(Tc, ctx["scan_start_pts"], cap))
        tried.append((kind, float(c)))
        if best is None or c < best[0]:
            best = (float(c), kind, Tc)
    return best, tried


def _refine_atlas(atlas, Tc, ctx, params, mp):
    """_refine_fit on the multi-start clouds (the fine stage on the 1 cm copy by default)."""
    src, coarse, start, fp = _prepare_ms(atlas, params, mp)
    fine = coarse if mp.refine_coarse else src
    return _refine_fit(atlas, Tc, ctx, params, coarse, fp, mp.scales, fine, iterations=mp.fine_iterations)


def _map(fn, items, threads):
    """fn over items, results in the items' order (so the outcome never depends on scheduling)."""
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=threads) as ex:
        return list(ex.map(fn, items))


def members(atlases: dict, mp: MultiStartParams) -> dict:
    """The atlases a fit may use: without ``mp.exclude`` (leave-one-out in benchmarks) and,
    when ``mp.sexes`` is set, only those sexes. The shape model uses the same members."""
    ex = set(mp.exclude)
    return {n: a for n, a in atlases.items() if n not in ex and (not mp.sexes or a.sex in mp.sexes)}


def register_multistart(ctx, params, mp: MultiStartParams = MultiStartParams(), atlases: dict | None = None):
    """'ours': every atlas from several patient-frame starts, the best fits fused.

    ``ctx`` is registration.register's scan context (scan, scan_pts, tree, head, anterior).
    Returns a RegistrationResult, or None when no atlas is available."""
    from echogui.core import registration as R

    tm = {}
    t0 = time.perf_counter()
    if atlases is None:
        atlases = prepare(params, mp)  # waits for a running prefetch (the cache lock)
    atlases = members(atlases, mp)
    if not atlases:
        return None
    if "scan_start" not in ctx:
        ss = ctx["scan"].voxel_down_sample(mp.start_voxel_m)
        if ss.has_normals():  # voxel averages of unit normals: unit again for point-to-plane
            n = np.asarray(ss.normals)
            ss.normals = type(ss.normals)(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12))
        ctx["scan_start"] = ss
        ctx["scan_start_pts"] = np.asarray(ctx["scan_start"].points)
    names = sorted(atlases)
    tm["atlases_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    started = _map(lambda n: _start_atlas(atlases[n], ctx, params, mp), names, mp.threads)
    attempts = []
    starts = {}
    for n, (best, tried) in zip(names, started):
        for kind, c in tried:
            attempts.append(R.Attempt(n, "start", 1.0, 0.0, float("nan"),
                                      f"{kind}: " + ("rejected (flipped/mirrored or implausible scale)" if c is None
                                                     else f"cost {np.sqrt(c) * 1000:.1f} mm")))
        if best is not None:
            starts[n] = best
    if not starts:
        T = np.eye(4)
        return R.RegistrationResult(T, 1.0, 0.0, float("inf"), False,
                                    "every start of every atlas was flipped, mirrored or of implausible scale",
                                    attempts, np.median(ctx["scan_pts"], axis=0), np.zeros((0, 3)),
                                    template=mp.sexes[0] if mp.sexes else "male", method="ours",
                                    info={"selection_cost_m": float("inf")})
    chosen = sorted(starts, key=lambda n: (starts[n][0], n))[: max(mp.refine, mp.k)]
    tm["starts_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    refined = _map(lambda n: _refine_atlas(atlases[n], starts[n][2], ctx, params, mp), chosen, mp.threads)
    fits = {n: r for n, r in zip(chosen, refined) if r is not None}
    for n in chosen:
        if n in fits:
            attempts.append(R.Attempt(n, "atlas-fit", fits[n]["scale"], fits[n]["fitness"], fits[n]["rmse"],
                                      f"start {starts[n][1]}, cost {np.sqrt(fits[n]['cost']) * 1000:.1f} mm"))
    if not fits:
        n = chosen[0]
        T = starts[n][2]
        return R.RegistrationResult(T, R._similarity_scale(T), 0.0, float("inf"), False,
                                    "no atlas could be refined", attempts,
                                    R._apply(T, atlases[n].p_T[None])[0], R._apply(T, atlases[n].points),
                                    template=_sex_template(atlases[n]), method="ours")
    tm["refine_s"] = time.perf_counter() - t0
    used, c, w, P, p, aligned, f, rmse = _fuse(fits, atlases, mp.k, mp.weight_sigma_m, mp.fusion, ctx, params)
    best = fits[used[0]]
    converged = bool(f >= params.fitness_threshold)
    info = dict(atlas_used=used, atlas_weights=w.tolist(), atlas_points_B=P,
                atlas_costs_m={n: float(np.sqrt(fits[n]["cost"])) for n in fits},
                atlas_fitness={n: fits[n]["fitness"] for n in fits},
                atlas_starts={n: starts[n][1] for n in starts}, selection_cost_m=float(c.min()),
                best_atlas=used[0], atlas_excluded=list(mp.exclude), timings_s=tm,
                n_starts=int(sum(len(t) for _, t in started)))
    reason = "" if converged else (f"best atlas {used[0]} reached fitness {f:.3f} < {params.fitness_threshold}")
    sex = mp.sexes[0] if mp.sexes else _sex_template(atlases[used[0]])
    return R.RegistrationResult(T_B_template=best["T_sim"], scale=best["scale"], fitness=f, inlier_rmse_m=rmse,
                                converged=converged, reason=reason, attempts=attempts, template_point_B=p,
                                aligned_points=aligned, template=sex, method="ours", info=info)


def template_atlas(name, tpl) -> Atlas:
    """A Template (or anything with ``points``, ``p_T``, ``n_T``) as an atlas member, memoised
    per template object."""
    key = ("template", id(tpl))
    with _LOCK:
        hit = _CACHE.get(key)
        if hit is None or hit[0] is not tpl:
            pts = np.asarray(tpl.points, float)
            sex = name if name in ("male", "female") else str(getattr(tpl, "kind", ""))
            a = Atlas(name=f"template:{name}", points=pts,
                      normals=np.asarray(getattr(tpl, "normals", np.zeros_like(pts)), float),
                      p_T=np.asarray(tpl.p_T, float), n_T=np.asarray(tpl.n_T, float), sex=sex,
                      meta={"n_points": len(pts), "template": True,
                            "source_phantoms": list(getattr(tpl, "source_phantoms", None) or [])})
            hit = _CACHE[key] = (tpl, a)
    return hit[1]


def _sex_template(atlas):
    """POSE.json's `template` is 'male' or 'female': the best atlas's sex ('intermediate' -> by name)."""
    if atlas.sex in ("male", "female"):
        return atlas.sex
    return "female" if atlas.name.split(":")[-1].startswith("female") else "male"
