"""Byte-reproducible output files: binary PLY meshes and clouds, JSON, bed, board, templates."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .anatomy import cast, raycasting_scene, vertex_normals
from .body import Body

QUANTUM_M = 1e-5   # vertex coordinates are rounded to 10 µm before the float32 cast


def quantize(v: np.ndarray) -> np.ndarray:
    """Coordinates as they will be stored (float32 of 10 µm steps), back in float64."""
    return (np.round(v / QUANTUM_M) * QUANTUM_M).astype(np.float32).astype(np.float64)


def _header(comment: str, n_vertices: int, vertex_props: list[str], n_faces: int | None) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", f"comment {comment}",
             f"element vertex {n_vertices}", *[f"property float {p}" for p in vertex_props]]
    if n_faces is not None:
        lines += [f"element face {n_faces}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def write_mesh_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, comment: str) -> None:
    face_rec = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face_rec["n"] = 3
    face_rec["i"] = faces
    data = _header(comment, len(vertices), ["x", "y", "z"], len(faces)) \
        + np.ascontiguousarray(vertices, dtype="<f4").tobytes() + face_rec.tobytes()
    path.write_bytes(data)


def write_cloud_ply(path: Path, points: np.ndarray, normals: np.ndarray, comment: str) -> None:
    rec = np.hstack([points, normals]).astype("<f4")
    path.write_bytes(_header(comment, len(points), ["x", "y", "z", "nx", "ny", "nz"], None) + rec.tobytes())


def _clean(obj):
    """JSON-ready: arrays to lists, floats rounded to 1 µm / 1e-6 so files stay stable."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (float, np.floating)):
        r = round(float(obj), 6)
        return 0.0 if r == 0 else r
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def write_json(path: Path, obj: dict) -> None:
    path.write_text(json.dumps(_clean(obj), indent=2) + "\n", encoding="utf-8")


# --- comparing a regeneration with the shipped files ------------------------------------
# The files are rebuilt from float arithmetic that differs in the last bits between CPUs
# (Open3D's ray casting dispatches on the instruction set: on a machine without AVX-512,
# 473 of 4,067 template normals came out one float32 ulp, 6e-8, apart). Bytes and the
# sha256 recorded beside them therefore differ between machines; the data must not.
POSITION_TOL_M = 1.5 * QUANTUM_M   # one quantisation step either way
NORMAL_TOL = 1e-6
JSON_TOL = 1e-5                    # JSON floats are rounded to 1e-6; PMIs come from ray casts


def _read_ply(path: Path) -> tuple[list[str], np.ndarray, np.ndarray | None]:
    """(header lines, vertex table (N, k) float32, faces (M, 3) or None) of a file written above."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n_v = next(int(h.split()[2]) for h in header if h.startswith("element vertex"))
    k = sum(1 for h in header if h.startswith("property float"))
    n_f = next((int(h.split()[2]) for h in header if h.startswith("element face")), None)
    vert = np.frombuffer(data, dtype="<f4", count=n_v * k, offset=end).reshape(n_v, k)
    faces = None
    if n_f is not None:
        rec = np.frombuffer(data, dtype=[("n", "u1"), ("i", "<i4", (3,))], count=n_f, offset=end + vert.nbytes)
        faces = rec["i"]
    return header, vert, faces


def _json_difference(a, b, where: str) -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return f"{where}: keys {sorted(set(a) ^ set(b))} differ"
        for k in a:
            if k.endswith("_sha256") and k != "wheel_sha256":
                continue   # hashes of the PLY beside it: compared as data, not as bytes
            d = _json_difference(a[k], b[k], f"{where}.{k}")
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where}: {len(a)} items vs {len(b)}"
        return next((d for i, (x, y) in enumerate(zip(a, b)) if (d := _json_difference(x, y, f"{where}[{i}]"))),
                    None)
    if isinstance(a, float) or isinstance(b, float):
        if isinstance(a, (int, float)) and isinstance(b, (int, float)) and abs(a - b) <= JSON_TOL:
            return None
        return f"{where}: {a!r} vs {b!r}"
    return None if a == b else f"{where}: {a!r} vs {b!r}"


def difference(regenerated: Path, shipped: Path) -> str | None:
    """None when `regenerated` holds the same data as `shipped` within the tolerances above
    (the same header, face indices and integers exactly; floats to a tolerance), else what
    differs. JSON files: every key but the PLY hashes."""
    if not shipped.is_file():
        return "not shipped"
    if regenerated.suffix == ".json":
        return _json_difference(json.loads(regenerated.read_text()), json.loads(shipped.read_text()), "")
    ha, va, fa = _read_ply(regenerated)
    hb, vb, fb = _read_ply(shipped)
    if ha != hb:
        return "PLY headers differ"
    if (fa is None) != (fb is None) or (fa is not None and not np.array_equal(fa, fb)):
        return "faces differ"
    dp = float(np.abs(va[:, :3].astype(np.float64) - vb[:, :3]).max(initial=0.0))
    dn = float(np.abs(va[:, 3:].astype(np.float64) - vb[:, 3:]).max(initial=0.0))
    if dp > POSITION_TOL_M or dn > NORMAL_TOL:
        return f"positions differ by up to {dp:.2g} m, normals by {dn:.2g}"
    return None


# --- bed and board -----------------------------------------------------------------------
def rounded_box(size: tuple[float, float, float], radius: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """A box centred on the origin whose edges and corners are rounded with `radius`."""
    half = np.asarray(size, dtype=np.float64) / 2.0
    inner = half - radius

    def axis_coords(inn: float) -> np.ndarray:
        n_arc = max(2, int(np.ceil(np.pi / 2 * radius / step)) + 1) if radius > 0 else 2
        mid = np.linspace(-inn, inn, max(2, int(np.ceil(2 * inn / step)) + 1))
        if radius == 0:
            return mid
        arc = np.sort(-inn - radius * np.sin(np.linspace(0.0, np.pi / 2, n_arc)))
        return np.concatenate([arc[:-1], mid, -arc[::-1][1:]])

    coords = [axis_coords(i) for i in inner]
    verts, faces = [], []
    offset = 0
    for a in range(3):
        u, w = (a + 1) % 3, (a + 2) % 3
        for sign in (1.0, -1.0):
            cu, cw = np.meshgrid(coords[u], coords[w], indexing="ij")
            s = np.zeros(cu.shape + (3,))
            s[..., u], s[..., w], s[..., a] = cu, cw, sign * half[a]
            c = np.clip(s, -inner, inner)
            d = s - c
            length = np.linalg.norm(d, axis=-1, keepdims=True)
            p = c + radius * d / np.where(length > 0, length, 1.0) if radius > 0 else s
            nu, nw = cu.shape
            idx = np.arange(nu * nw).reshape(nu, nw) + offset
            q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], axis=-1).reshape(-1, 4)
            if sign < 0:   # u x w = +a: flip the winding on the negative face
                q = q[:, ::-1]
            faces += [q[:, [0, 1, 2]], q[:, [0, 2, 3]]]
            verts.append(p.reshape(-1, 3))
            offset += nu * nw
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    # Weld the shared face borders so the box is one closed surface.
    key = np.round(v / 1e-7).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    v = v[first[order]]
    f = rank[inverse.reshape(-1)][f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    return v, f


BED_SIZE_M = (0.90, 2.00, 0.18)   # mattress width (x), length (y), thickness (z)
BED_RADIUS_M = 0.04
BOARD_SIZE_M = (0.60, 0.90, 0.01)


def bed_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The mattress in {P}: top surface z = 0, centred on x = y = 0."""
    v, f = rounded_box(BED_SIZE_M, BED_RADIUS_M, 0.05)
    v[:, 2] -= BED_SIZE_M[2] / 2.0
    return quantize(v), f


def board_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The 600 x 900 mm calibration board in its own frame: face z = 0, centred, 10 mm thick below."""
    v, f = rounded_box(BOARD_SIZE_M, 0.0, 1.0)
    v[:, 2] -= BOARD_SIZE_M[2] / 2.0
    return quantize(v), f


# --- chest-front templates -----------------------------------------------------------------
TEMPLATE_PITCH_M = 0.004
TEMPLATE_BELOW_XIPHOID_M = 0.08   # lower ribs
TEMPLATE_ABOVE_CLAVICLE_M = 0.03
TEMPLATE_MIN_NORMAL_Z = 0.2       # front-facing: what a LiDAR looking down sees well


def chest_template(body: Body, landmarks: dict, pmi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Anterior chest of `body` as seen from above: a ray grid aligned so one ray is the PMI's."""
    v, f = body.vertices, body.faces
    normals = vertex_normals(v, f)
    scene = raycasting_scene(v, f)
    half_width = 0.5 * (landmarks["shoulder_joint_left"][0] - landmarks["shoulder_joint_right"][0])
    y_lo = landmarks["xiphisternal_junction"][1] - TEMPLATE_BELOW_XIPHOID_M
    y_hi = max(landmarks["sternoclavicular_joint_left"][1], landmarks["sternoclavicular_joint_right"][1]) \
        + TEMPLATE_ABOVE_CLAVICLE_M
    k = TEMPLATE_PITCH_M
    xs = pmi[0] + k * np.arange(np.ceil((-half_width - pmi[0]) / k), np.floor((half_width - pmi[0]) / k) + 1)
    ys = pmi[1] + k * np.arange(np.ceil((y_lo - pmi[1]) / k), np.floor((y_hi - pmi[1]) / k) + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    origins = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, v[:, 2].max() + 1.0)])
    pts, nrm, fid, hit = cast(scene, v, f, normals, origins, np.array([0.0, 0.0, -1.0]))
    keep = hit & (nrm[:, 2] > TEMPLATE_MIN_NORMAL_Z) & (body.arm_weight[f[fid]].max(axis=1) < 0.2)
    return pts[keep], nrm[keep]
