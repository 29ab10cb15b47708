"""Reading and writing the contract's files, with validation that explains what is wrong.

Every loader raises `InputError(message, path)` for bad input: missing, truncated, not an
npz/PLY/JSON, a missing key, a wrong dtype or shape, NaNs where numbers are required, or
empty. Writers are atomic (write to a temporary file in the same folder, then rename), so
a crash never leaves a half-written file under the final name.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
from io import BytesIO
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from echogui.core import ply
from echogui.core.errors import InputError
from echogui.core.files import regular_file  # noqa: F401 - also this module's API

# ---------------------------------------------------------------------------------------
# atomic writes


@contextmanager
def atomic_path(path: str | Path, suffix: str = ""):
    """Yield a temporary path beside `path`; on success rename it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
    os.close(fd)
    # mkstemp creates 0600; a saved file should get the usual permissions (umask applies).
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_json_atomic(path: str | Path, data: dict) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(to_jsonable(data), indent=2, sort_keys=False) + "\n")


def to_jsonable(obj):
    """numpy arrays and scalars -> lists and floats, recursively."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def save_npz_atomic(path: str | Path, **arrays) -> None:
    """An uncompressed .npz (np.load-compatible, allow_pickle=False) whose zip entries carry
    a fixed date, so the same arrays give the same bytes (np.savez stamps the wall clock)."""
    from numpy.lib import format as npy_format

    with atomic_path(path, suffix=".npz") as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key, value in arrays.items():
                buf = BytesIO()
                npy_format.write_array(buf, np.ascontiguousarray(value), allow_pickle=False)
                info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getvalue())


MAX_JSON_BYTES = 64 << 20  # a calibration with every residual is ~1 MB
MAX_NPZ_BYTES = 4 << 30    # uncompressed; a capture is a few MB


def read_json(path: str | Path, what: str = "JSON file") -> dict:
    """A JSON object from a file. InputError for anything else: missing, not a regular
    file, larger than MAX_JSON_BYTES, not UTF-8, not JSON, an integer of more digits than
    Python converts (4,300), nesting deeper than the parser's recursion limit."""
    path = regular_file(path, what)
    try:
        if path.stat().st_size > MAX_JSON_BYTES:
            raise InputError(f"{what} is larger than {MAX_JSON_BYTES >> 20} MB", path)
        data = path.read_bytes()
    except InputError:
        raise
    except OSError as exc:
        raise InputError(f"cannot read {what} ({exc.strerror or exc})", path) from None
    return parse_json(data, what, path)


def parse_json(data: bytes | str, what: str = "JSON", path=None) -> dict:
    """A JSON object from text (a file's bytes, or JSON given on the command line): the
    checks of `read_json` after the file's."""
    try:
        if len(data) > MAX_JSON_BYTES:
            raise InputError(f"{what} is larger than {MAX_JSON_BYTES >> 20} MB", path)
        obj = json.loads(data.decode("utf-8") if isinstance(data, bytes) else data)
    except InputError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:  # ValueError covers JSONDecodeError
        detail = "nested too deeply" if isinstance(exc, RecursionError) else f"{exc.__class__.__name__}: {exc}"
        raise InputError(f"not a valid {what} ({str(detail)[:160]})", path) from None
    if not isinstance(obj, dict):
        raise InputError(f"{what} must hold a JSON object", path)
    return obj


def typed(d: dict, key: str, kind, path, what: str | None = None, default=None):
    """d[key] if it has the JSON type `kind` ('number', 'int', 'bool', 'str', 'list',
    'dict', 'numbers' = a list of finite numbers, 'ints' = a list of integers), `default`
    when absent; InputError naming the key otherwise. Numbers must be finite."""
    if key not in d:
        return default
    v = d[key]
    name = what or f"'{key}'"
    ok = {
        "number": lambda x: _is_number(x) and math.isfinite(x),
        "int": lambda x: isinstance(x, int) and not isinstance(x, bool) and abs(x) < 2 ** 63,
        "bool": lambda x: isinstance(x, bool),
        "str": lambda x: isinstance(x, str),
        "list": lambda x: isinstance(x, list),
        "dict": lambda x: isinstance(x, dict),
        "numbers": lambda x: isinstance(x, list) and all(_is_number(e) and math.isfinite(e) for e in x),
        "ints": lambda x: isinstance(x, list) and all(isinstance(e, int) and not isinstance(e, bool)
                                                      and abs(e) < 2 ** 63 for e in x),
    }[kind](v)
    if not ok:
        words = {"number": "a finite number", "int": "an integer", "bool": "true or false", "str": "a string",
                 "list": "a list", "dict": "an object", "numbers": "a list of finite numbers",
                 "ints": "a list of integers"}
        raise InputError(f"{name} must be {words[kind]}", path)
    return v


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and (not isinstance(x, int) or abs(x) < 2 ** 63)


# ---------------------------------------------------------------------------------------
# npz captures


@dataclass(frozen=True)
class Field:
    key: str
    kind: str  # numpy dtype kind(s) accepted: 'f' float, 'iu' integer, 'b' bool
    ndim: int
    finite: bool = False  # NaN/inf not allowed
    tail: tuple = ()  # required trailing shape, e.g. (4, 4)
    optional: bool = False


CALIBRATION_CAPTURE = (
    Field("tcp_poses", "f", 3, finite=True, tail=(4, 4)),
    Field("pose_index", "iu", 1),
    Field("angle_deg", "f", 1),
    Field("range_m", "f", 1),
    Field("quality", "iu", 1),
)

SWEEP_CAPTURE = (
    Field("robot_t", "f", 1, finite=True),
    Field("robot_tcp_poses", "f", 3, finite=True, tail=(4, 4)),
    Field("lidar_t", "f", 1, finite=True),
    Field("angle_deg", "f", 1),
    Field("range_m", "f", 1),
    Field("quality", "iu", 1),
    Field("sweep_index", "iu", 1),
)


def load_npz(path: str | Path, fields: tuple[Field, ...], what: str) -> dict[str, np.ndarray]:
    """Load an npz with allow_pickle=False and check every field; return plain arrays."""
    path = regular_file(path, what)
    try:
        with zipfile.ZipFile(path) as zf:  # before np.load inflates anything
            total = sum(i.file_size for i in zf.infolist())
        if total > MAX_NPZ_BYTES:
            raise InputError(f"{what} would unpack to {total / 2 ** 30:.1f} GB (more than "
                             f"{MAX_NPZ_BYTES >> 30} GB): not a capture", path)
        with np.load(path, allow_pickle=False) as z:
            present = set(z.files)
            out = {}
            for f in fields:
                if f.key not in present:
                    if f.optional:
                        continue
                    raise InputError(f"{what} is missing the key '{f.key}'", path)
                out[f.key] = z[f.key]
            # Extra keys (e.g. ground truth, metadata) are carried along untouched.
            for k in present - set(out):
                out[k] = z[k]
    except InputError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, ValueError, MemoryError,
            NotImplementedError, KeyError) as exc:
        raise InputError(f"cannot read {what}: not a complete .npz file ({type(exc).__name__}: "
                         f"{str(exc)[:120]})", path) from None
    for f in fields:
        if f.key not in out:
            continue
        a = out[f.key]
        if a.dtype.kind not in f.kind:
            raise InputError(f"'{f.key}' has dtype {a.dtype}, expected {_kind_name(f.kind)}", path)
        if a.ndim != f.ndim or (f.tail and a.shape[-len(f.tail):] != f.tail):
            want = "(" + ", ".join(["N"] * (f.ndim - len(f.tail)) + [str(x) for x in f.tail]) + ")"
            raise InputError(f"'{f.key}' has shape {a.shape}, expected {want}", path)
        if f.finite and a.size and not np.all(np.isfinite(a)):
            raise InputError(f"'{f.key}' contains NaN or infinite values", path)
    return out


def _kind_name(kind: str) -> str:
    return {"f": "a float array", "iu": "an integer array", "b": "a bool array"}.get(kind, kind)


def _same_length(data: dict, keys: tuple[str, ...], path, what: str) -> int:
    n = {k: data[k].shape[0] for k in keys}
    if len(set(n.values())) != 1:
        raise InputError(f"{what} per-sample arrays differ in length: {n}", path)
    return next(iter(n.values()))


def load_calibration_capture(path: str | Path) -> dict[str, np.ndarray]:
    what = "calibration capture"
    d = load_npz(path, CALIBRATION_CAPTURE, what)
    n = _same_length(d, ("pose_index", "angle_deg", "range_m", "quality"), path, what)
    K = d["tcp_poses"].shape[0]
    if K == 0 or n == 0:
        raise InputError(f"{what} is empty ({K} poses, {n} samples)", path)
    pi = d["pose_index"]
    if pi.min() < 0 or pi.max() >= K:
        raise InputError(f"'pose_index' refers to poses outside 0..{K - 1}", path)
    if not np.any(np.isfinite(d["range_m"]) & (d["range_m"] > 0)):
        raise InputError(f"{what} has no valid LiDAR return (all ranges are 0 or NaN)", path)
    if not np.all(np.isfinite(d["angle_deg"])):
        raise InputError("'angle_deg' contains NaN or infinite values", path)
    _check_rigid(d["tcp_poses"], "tcp_poses", path)
    return d


def load_sweep_capture(path: str | Path) -> dict[str, np.ndarray]:
    what = "sweep capture"
    d = load_npz(path, SWEEP_CAPTURE, what)
    n = _same_length(d, ("lidar_t", "angle_deg", "range_m", "quality", "sweep_index"), path, what)
    m = _same_length(d, ("robot_t", "robot_tcp_poses"), path, what)
    if n == 0 or m < 2:
        raise InputError(f"{what} is empty ({m} robot states, {n} LiDAR samples)", path)
    if np.any(np.diff(d["robot_t"]) <= 0):
        raise InputError("'robot_t' must be strictly increasing", path)
    if not np.any(np.isfinite(d["range_m"]) & (d["range_m"] > 0)):
        raise InputError(f"{what} has no valid LiDAR return (all ranges are 0 or NaN)", path)
    if not np.all(np.isfinite(d["angle_deg"])):
        raise InputError("'angle_deg' contains NaN or infinite values", path)
    _check_rigid(d["robot_tcp_poses"], "robot_tcp_poses", path)
    bad = ~np.isin(d["sweep_index"], (0, 1))
    if bad.any():
        raise InputError(f"'sweep_index' must be 0 or 1 (the two sweeps), found {int(d['sweep_index'][bad][0])}",
                         path)
    return d


# Robot poses in {B}: a UR5e reaches 0.85 m; anything beyond this is not a pose of this arm.
MAX_POSE_TRANSLATION_M = 5.0


def _check_rigid(T: np.ndarray, key: str, path) -> None:
    """Proper rigid transforms (RᵀR = I, det R = +1, bottom row 0 0 0 1) that place the
    TCP within MAX_POSE_TRANSLATION_M of the base."""
    if len(T) == 0:
        return
    R = T[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(initial=0.0)
    bottom = np.abs(T[:, 3, :] - np.array([0, 0, 0, 1.0])).max(initial=0.0)
    if err > 1e-4 or bottom > 1e-9:
        raise InputError(f"'{key}' are not rigid transforms (rotation error {err:.2g})", path)
    det = np.linalg.det(R)
    if np.any(det < 0):
        raise InputError(f"'{key}' {int(np.argmax(det < 0))} is a reflection (det R = -1), not a rotation", path)
    far = np.linalg.norm(T[:, :3, 3], axis=1)
    if far.max() > MAX_POSE_TRANSLATION_M:
        raise InputError(f"'{key}' {int(np.argmax(far))} places the TCP {far.max():.3g} m from the base "
                         f"(more than {MAX_POSE_TRANSLATION_M:g} m: not a pose of this robot, or not metres)", path)


# ---------------------------------------------------------------------------------------
# point clouds (PLY, binary little-endian, metres, in {B})


def write_cloud_ply(path: str | Path, points: np.ndarray, normals: np.ndarray | None = None,
                    attributes: dict[str, np.ndarray] | None = None) -> None:
    """Binary little-endian PLY with optional normals and extra per-point scalar attributes
    (e.g. `sweep_index`, `t`), through Open3D's tensor API."""
    import open3d as o3d

    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))
    if normals is not None:
        pcd.point.normals = o3d.core.Tensor(np.ascontiguousarray(normals, dtype=np.float64))
    for name, values in (attributes or {}).items():
        v = np.ascontiguousarray(values).reshape(-1, 1)
        if v.dtype.kind == "f":
            v = v.astype(np.float64)
        else:
            v = v.astype(np.int32)
        pcd.point[name] = o3d.core.Tensor(v)
    with atomic_path(path, suffix=".ply") as tmp:
        ok = o3d.t.io.write_point_cloud(str(tmp), pcd, write_ascii=False, compressed=False)
        if not ok:
            raise OSError(f"could not write {path}")


def read_cloud_ply(path: str | Path, what: str = "point cloud", min_points: int = 1):
    """Read a PLY cloud -> (points (N,3) float64, attributes dict). Raises InputError.
    The one reader (`core.ply`): header checked against the file size, finite points of a
    plausible size in metres; rows with a NaN/inf coordinate dropped and counted."""
    return ply.read_cloud(path, what, min_points)
