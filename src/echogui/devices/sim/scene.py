"""The simulated work cell as triangle meshes, ray-cast with Open3D's RaycastingScene.

Contents, all in {B} (layout from `core.planning.WorkcellLayout`): the bed (a box from the
floor to the mattress top), a body (any triangle mesh: a MakeHuman phantom, or the stand-in
below), optionally the calibration board on its side table, the floor, and a room's walls and
ceiling a few metres away, so that rays that miss everything near return a realistic range
(room walls at ~3 m, well inside the C1's 12 m) instead of nothing.

Every geometry has a name; `Scene.cast` returns, per ray, the distance (inf for a miss), the
hit geometry's index into `Scene.names` (-1 for a miss) and the cosine of the incidence angle,
which the sensor model turns into quality and grazing dropouts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from echogui.core.geometry import make_T, transform_points
from echogui.core.planning import DEFAULT_LAYOUT, WorkcellLayout
from echogui.devices.profile import DEFAULT_SUBJECT

MISS = -1


@dataclass
class Hits:
    distance_m: np.ndarray   # (N,) float64, inf where nothing was hit
    geometry: np.ndarray     # (N,) int32 index into Scene.names, MISS (-1) for no hit
    cos_incidence: np.ndarray  # (N,) float64 in [0, 1], 0 for a miss


@dataclass
class Mesh:
    name: str
    vertices: np.ndarray  # (V,3) metres, {B}
    faces: np.ndarray     # (F,3) int


class Scene:
    """Named triangle meshes in {B} behind one Open3D RaycastingScene."""

    def __init__(self, meshes: list[Mesh]):
        import open3d as o3d

        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self.meshes = list(meshes)
        self.names = [m.name for m in self.meshes]
        ids = []
        for m in self.meshes:
            v = np.ascontiguousarray(m.vertices, dtype=np.float32)
            f = np.ascontiguousarray(m.faces, dtype=np.uint32)
            if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
                raise ValueError(f"mesh {m.name!r} must have (V,3) vertices and (F>0,3) faces")
            ids.append(self._scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f)))
        # Open3D hands out its own ids; map them to our indices (and its invalid id to MISS).
        lut_size = max(ids) + 1 if ids else 1
        self._lut = np.full(lut_size, MISS, dtype=np.int32)
        self._lut[np.array(ids, dtype=np.int64)] = np.arange(len(ids), dtype=np.int32)
        # A moving surface (devices/sim/breathing.BreathingMotion): hits on it are moved to
        # where it is at each ray's time, when `cast` is given times.
        self.motion = None

    def index(self, name: str) -> int:
        return self.names.index(name)

    def cast(self, origins: np.ndarray, directions: np.ndarray, times_s: np.ndarray | None = None) -> Hits:
        """Rays from (N,3) origins along (N,3) directions (normalised here); `times_s` (N,) or
        a scalar: the rays' times, for a scene with a moving surface (`motion`)."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        rays = np.concatenate([o, d], axis=1).astype(np.float32)
        out = self._scene.cast_rays(self._o3d.core.Tensor(rays))
        t = out["t_hit"].numpy().astype(np.float64)
        gid = out["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        geom = np.full(len(t), MISS, dtype=np.int32)
        geom[hit] = self._lut[gid[hit]]
        n = out["primitive_normals"].numpy().astype(np.float64)
        cos_i = np.where(hit, np.abs(np.einsum("ij,ij->i", n, d)), 0.0)
        if self.motion is not None and times_s is not None:
            prim = np.where(hit, out["primitive_ids"].numpy(), 0).astype(np.int64)
            t = self.motion.correct(times_s, t, geom, prim, out["primitive_uvs"].numpy().astype(np.float64), n, d)
        return Hits(np.where(hit, t, np.inf), geom, np.clip(cos_i, 0.0, 1.0))


# ---------------------------------------------------------------------------------------
# simple solids


def box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box between corners lo and hi, outward-facing triangles."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    c = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    v = lo + c * (hi - lo)
    # vertex index = 4x + 2y + z
    quads = [(0, 1, 3, 2), (4, 6, 7, 5),   # -x, +x
             (0, 4, 5, 1), (2, 3, 7, 6),   # -y, +y
             (0, 2, 6, 4), (1, 5, 7, 3)]   # -z, +z
    f = []
    for a, b, cc, d in quads:
        f += [(a, b, cc), (a, cc, d)]
    return v, np.array(f, dtype=np.int64)


def ellipsoid_mesh(center, radii, resolution: int = 40) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    s = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    v = np.asarray(s.vertices) * np.asarray(radii, dtype=float) + np.asarray(center, dtype=float)
    return v, np.asarray(s.triangles, dtype=np.int64)


@dataclass
class StandinPhantom:
    """What `core.phantoms.Phantom` provides, for a body built from ellipsoids (tests, and a
    fallback while no MakeHuman phantom is installed). Frame {P}: origin on the mattress top,
    +x the body's left, +y toward the head, +z anterior."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    meta: dict = field(default_factory=dict)


def standin_phantom() -> StandinPhantom:
    """A torso (ellipsoid, chest top 0.22 m above the mattress), a head and two arms, with the
    PMI placed by the contract's rule on this shape: 9 cm left of the midline at the level of
    y = 0.45 m, projected along -anterior onto the skin."""
    parts = [
        ellipsoid_mesh([0.0, 0.42, 0.105], [0.17, 0.34, 0.115]),     # torso
        ellipsoid_mesh([0.0, 0.84, 0.10], [0.075, 0.10, 0.09]),      # head
        ellipsoid_mesh([0.215, 0.42, 0.05], [0.045, 0.30, 0.045]),   # left arm
        ellipsoid_mesh([-0.215, 0.42, 0.05], [0.045, 0.30, 0.045]),  # right arm
    ]
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    v = np.concatenate(vs)
    f = np.concatenate(fs)
    # PMI: first hit of a ray straight down at (0.09, 0.45) on the torso ellipsoid.
    cx, cy, cz = 0.0, 0.42, 0.105
    a, b, c = 0.17, 0.34, 0.115
    x, y = 0.09, 0.45
    s = 1.0 - ((x - cx) / a) ** 2 - ((y - cy) / b) ** 2
    z = cz + c * np.sqrt(s)
    pmi = np.array([x, y, z])
    g = np.array([(x - cx) / a ** 2, (y - cy) / b ** 2, (z - cz) / c ** 2])
    normal = g / np.linalg.norm(g)
    meta = {"placement": "on the mattress, shoulders at the marker", "pmi_m": pmi.tolist(),
            "pmi_normal": normal.tolist(), "is_template_source": False, "sex": "neutral"}
    return StandinPhantom("standin", v, f, meta)


# ---------------------------------------------------------------------------------------
# the work cell


def available_phantoms() -> list[str]:
    """Shipped phantom names ('standin' always works, it is built here)."""
    try:
        from echogui.core.phantoms import list_phantoms
    except ImportError:
        return ["standin"]
    return list_phantoms() + ["standin"]


DEFAULT_PHANTOM = DEFAULT_SUBJECT  # a body no template was built from


def default_phantom_name() -> str:
    names = available_phantoms()
    return DEFAULT_PHANTOM if DEFAULT_PHANTOM in names else names[0]


def _load_named_phantom(name: str):
    if name == "standin":
        return standin_phantom()
    from echogui.core.phantoms import load_phantom  # optional until the phantoms land

    return load_phantom(name)


def _try_library(fn_name: str):
    try:
        from echogui.core import phantoms
    except ImportError:
        return None
    fn = getattr(phantoms, fn_name, None)
    if fn is None:
        return None
    from echogui.core.errors import InputError

    try:
        return fn()
    except (InputError, OSError):  # not shipped in this checkout: use a box instead
        return None


def _vf(obj) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(obj, tuple):
        return np.asarray(obj[0], dtype=float), np.asarray(obj[1])
    return np.asarray(obj.vertices, dtype=float), np.asarray(obj.faces)


def build_scene(phantom=None, with_bed: bool = True, with_board: bool = False,
                board_T_B: np.ndarray | None = None, patient_T_B: np.ndarray | None = None,
                layout: WorkcellLayout = DEFAULT_LAYOUT, with_room: bool = True,
                bed=None, extra_meshes=()) -> Scene:
    """The work cell in {B}.

    `phantom`: None (no body), a name for `core.phantoms.load_phantom` ('standin' is the
    built-in ellipsoid body), or any object with `vertices` (V,3) in {P} and `faces` (F,3).
    `patient_T_B` places {P} in {B} (maps {P} into {B}; default: the layout's bed frame, i.e.
    the patient lies where the bed marks say). `board_T_B` is the board's pose (default: the
    layout's). The bed and board come from `core.phantoms.load_bed/load_board` when those
    are installed, otherwise from boxes of the layout's sizes. `bed` (vertices, faces in the
    bed frame) replaces the mattress (a soft one, devices/sim/bedding.py); `extra_meshes`
    (`Mesh`es in {B}: pillow, arm boards) are added after the body.
    """
    meshes: list[Mesh] = []
    if phantom is not None:
        if isinstance(phantom, str):
            phantom = _load_named_phantom(phantom)
        v, f = _vf(phantom)
        T = layout.T_B_bed if patient_T_B is None else np.asarray(patient_T_B, dtype=float)
        meshes.append(Mesh("body", transform_points(T, v), f))
    meshes += list(extra_meshes)
    if with_bed:
        bed = _try_library("load_bed") if bed is None else bed
        if bed is not None:
            v, f = _vf(bed)
        else:
            w, length = layout.bed_size_m
            bed_floor = layout.floor_z_m - layout.T_B_bed[2, 3]
            v, f = box_mesh([-w / 2, -length / 2, bed_floor + 0.001], [w / 2, length / 2, 0.0])
        meshes.append(Mesh("bed", transform_points(layout.T_B_bed, v), f))
        # The bed's frame below the mattress, set in a little, so that no ray passes under
        # a mattress that is only a slab.
        w, length = layout.bed_size_m
        bed_floor = layout.floor_z_m - layout.T_B_bed[2, 3]
        mattress_bottom = float(np.min(v[:, 2]))
        v, f = box_mesh([-w / 2 + 0.05, -length / 2 + 0.05, bed_floor + 0.001],
                        [w / 2 - 0.05, length / 2 - 0.05, mattress_bottom - 0.001])
        if mattress_bottom - bed_floor > 0.01:
            meshes.append(Mesh("bed_frame", transform_points(layout.T_B_bed, v), f))
    if with_board:
        T = layout.board_T_B if board_T_B is None else np.asarray(board_T_B, dtype=float)
        board = _try_library("load_board")
        if board is not None:
            v, f = _vf(board)
        else:
            bx, by = layout.board_size_m
            v, f = box_mesh([-bx / 2, -by / 2, -layout.board_thickness_m], [bx / 2, by / 2, 0.0])
        meshes.append(Mesh("board", transform_points(T, v), f))
        # The side table: smaller than the board, so the board's edges overhang it cleanly.
        top = T[2, 3] - layout.board_thickness_m
        cx, cy = T[0, 3], T[1, 3]
        v, f = box_mesh([cx - 0.22, cy - 0.35, layout.floor_z_m + 0.001], [cx + 0.22, cy + 0.35, top - 0.0005])
        meshes.append(Mesh("table", v, f))
    if with_room:
        z0 = layout.floor_z_m
        # Floor and walls as thin slabs: a 6 m x 6 m room around the robot, 2.8 m high.
        x0, x1, y0, y1, z1 = -3.5, 2.5, -3.5, 2.5, z0 + 2.8
        t = 0.01
        meshes.append(Mesh("floor", *box_mesh([x0, y0, z0 - t], [x1, y1, z0])))
        walls = [([x0 - t, y0, z0], [x0, y1, z1]), ([x1, y0, z0], [x1 + t, y1, z1]),
                 ([x0, y0 - t, z0], [x1, y0, z1]), ([x0, y1, z0], [x1, y1 + t, z1]),
                 ([x0, y0, z1], [x1, y1, z1 + t])]
        vs, fs, off = [], [], 0
        for lo, hi in walls:
            v, f = box_mesh(lo, hi)
            vs.append(v)
            fs.append(f + off)
            off += len(v)
        meshes.append(Mesh("walls", np.concatenate(vs), np.concatenate(fs)))
    return Scene(meshes)


def patient_placement(layout: WorkcellLayout = DEFAULT_LAYOUT, shift_m=(0.0, 0.0), yaw_deg: float = 0.0) -> np.ndarray:
    """T_B_P for a patient shifted (dx, dy) on the mattress and turned by yaw about the
    mattress normal (about the chest centre, so a yaw does not also slide the chest)."""
    from scipy.spatial.transform import Rotation

    y_mid = 0.5 * sum(layout.chest_y_range_m)
    Rz = Rotation.from_rotvec([0.0, 0.0, np.radians(yaw_deg)]).as_matrix()
    pivot = np.array([0.0, y_mid, 0.0])
    T_local = make_T(Rz, pivot - Rz @ pivot + np.array([shift_m[0], shift_m[1], 0.0]))
    return layout.T_B_bed @ T_local
