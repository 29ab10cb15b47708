"""The annotated chest atlases: every shipped phantom (and a template) as a chest crop with
its ground-truth PMI, built from the meshes and kept in memory and in a disk cache.

An atlas cloud is what a LiDAR looking down sees of a body's chest front: rays along -z over
the chest on a ``pitch_m`` grid aligned with the PMI's ray, front-facing first hits, the way
``templates/`` are built. Each atlas also carries the body's hm08 vertices and which of them
are chest front (core/shape_model.py builds its model from them). The registration methods
that use atlases live in core/registration/ (multiatlas.py, atlas_method.py, ours.py).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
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


def members(atlases: dict, exclude=(), sexes=()) -> dict:
    """The atlases a fit may use: without ``exclude`` (leave-one-out in benchmarks) and,
    when ``sexes`` is set, only those sexes. The shape model uses the same members."""
    ex = set(exclude)
    return {n: a for n, a in atlases.items() if n not in ex and (not sexes or a.sex in sexes)}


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


def sex_of(atlas):
    """POSE.json's `template` is 'male' or 'female': the best atlas's sex ('intermediate' -> by name)."""
    if atlas.sex in ("male", "female"):
        return atlas.sex
    return "female" if atlas.name.split(":")[-1].startswith("female") else "male"
