"""The shipped simulated patients (MakeHuman phantoms), bed, calibration board and chest templates.

Read-only loaders over `resources/` and `templates/` (made by tools/make_phantoms.py; the
formats are described in resources/README.md and templates/README.md). Everything is in
metres. A phantom, the bed and a template are in the phantom frame {P}: origin on the bed's
top surface centre, +x the patient's left, +y towards the head, +z anterior (up from the
bed); `Phantom.T_B_P` is the default placement of {P} in the robot base frame {B}.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from echogui import paths
from echogui.core.errors import InputError

TemplateKind = Literal["male", "female"]


@dataclass(frozen=True)
class Phantom:
    name: str
    vertices: np.ndarray          # (V, 3) float64, metres, {P}; vertex i = hm08 vertex i
    faces: np.ndarray             # (F, 3) int32
    meta: dict = field(repr=False)
    pmi_m: np.ndarray             # (3,) ground-truth PMI on the skin, {P}
    pmi_normal: np.ndarray        # (3,) unit, out of the body
    is_template_source: bool      # a template was built from this body: never test it on it
    template_source_for: str | None
    T_B_P: np.ndarray             # (4, 4) default placement of {P} in {B}
    landmarks_m: dict[str, np.ndarray] = field(repr=False)

    @property
    def pmi_B_m(self) -> np.ndarray:
        return (self.T_B_P @ np.append(self.pmi_m, 1.0))[:3]


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray          # (V, 3) float64, metres
    faces: np.ndarray             # (F, 3) int32


@dataclass(frozen=True)
class Template:
    kind: str
    points: np.ndarray            # (N, 3) float64, metres, {P} of the source phantom
    normals: np.ndarray           # (N, 3) unit, out of the body
    p_T: np.ndarray               # (3,) the annotated target point (one of `points`)
    n_T: np.ndarray               # (3,) unit normal at p_T
    source_phantoms: list[str]
    meta: dict = field(repr=False)


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:  # ValueError: JSON errors, huge ints
        raise InputError(f"not readable JSON ({type(exc).__name__})", path) from None
    if not isinstance(data, dict):
        raise InputError("expected a JSON object", path)
    return data


def _vector(meta: dict, key: str, path: Path, shape=(3,)) -> np.ndarray:
    try:
        value = np.asarray(meta[key], dtype=np.float64)
    except KeyError:
        raise InputError(f"missing key {key!r}", path) from None
    except (TypeError, ValueError):
        raise InputError(f"{key!r} is not numeric", path) from None
    if value.shape != shape or not np.all(np.isfinite(value)):
        raise InputError(f"{key!r} must be finite with shape {shape}, got {value.shape}", path)
    return value


def _read_mesh(path: Path) -> Mesh:
    from echogui.core.ply import read_mesh  # the one PLY reader (checks sizes, indices, values)

    v, f = read_mesh(path, "triangle-mesh PLY")
    return Mesh(v, f)


def list_phantoms(directory: Path | None = None) -> list[str]:
    """Names of the shipped phantoms (those with both <name>.json and <name>.ply), sorted."""
    d = paths.PHANTOMS_DIR if directory is None else Path(directory)
    return sorted(p.stem for p in d.glob("*.json") if p.with_suffix(".ply").is_file())


def load_phantom(name: str, directory: Path | None = None) -> Phantom:
    d = paths.PHANTOMS_DIR if directory is None else Path(directory)
    json_path = d / f"{name}.json"
    if not json_path.is_file():
        known = ", ".join(list_phantoms(d)) or "none"
        raise InputError(f"no phantom named {name!r} (known: {known})", json_path)
    meta = _read_json(json_path)
    mesh_file = meta.get("mesh_file", f"{name}.ply")
    if not isinstance(mesh_file, str) or Path(mesh_file).name != mesh_file or mesh_file in ("", ".", ".."):
        raise InputError("'mesh_file' must be a file name beside the phantom", json_path)
    mesh = _read_mesh(d / mesh_file)
    normal = _vector(meta, "pmi_normal", json_path)
    if not np.isclose(np.linalg.norm(normal), 1.0, atol=1e-4):
        raise InputError("'pmi_normal' is not a unit vector", json_path)
    placement = meta.get("placement")
    if not isinstance(placement, dict):
        raise InputError("missing 'placement'", json_path)
    landmarks = meta.get("landmarks_m", {})
    if not isinstance(landmarks, dict):
        raise InputError("'landmarks_m' must be an object", json_path)
    return Phantom(
        name=name,
        vertices=mesh.vertices,
        faces=mesh.faces,
        meta=meta,
        pmi_m=_vector(meta, "pmi_m", json_path),
        pmi_normal=normal,
        is_template_source=bool(meta.get("is_template_source", False)),
        template_source_for=meta.get("template_source_for"),
        T_B_P=_vector(placement, "T_B_P", json_path, (4, 4)),
        landmarks_m={k: _vector(landmarks, k, json_path) for k in landmarks},
    )


def phantom_landmarks(name: str, directory: Path | None = None) -> dict[str, np.ndarray]:
    """A shipped phantom's anatomical landmarks in its {P} (`Phantom.landmarks_m`) from its
    JSON alone, without reading the mesh."""
    d = paths.PHANTOMS_DIR if directory is None else Path(directory)
    json_path = d / f"{name}.json"
    if not json_path.is_file():
        raise InputError(f"no phantom named {name!r}", json_path)
    landmarks = _read_json(json_path).get("landmarks_m", {})
    if not isinstance(landmarks, dict):
        raise InputError("'landmarks_m' must be an object", json_path)
    return {k: _vector(landmarks, k, json_path) for k in landmarks}


def load_bed(path: Path | None = None) -> Mesh:
    """The mattress in {P}: 0.90 x 2.00 x 0.18 m, top surface z = 0."""
    return _read_mesh(paths.RESOURCES_DIR / "bed.ply" if path is None else Path(path))


def load_board(path: Path | None = None) -> Mesh:
    """The 600 x 900 x 10 mm calibration board in its own frame: front face z = 0, centred."""
    return _read_mesh(paths.RESOURCES_DIR / "board.ply" if path is None else Path(path))


def load_template(kind: TemplateKind, directory: Path | None = None) -> Template:
    if kind not in ("male", "female"):
        raise InputError(f"template kind must be 'male' or 'female', not {kind!r}")
    from echogui.core.ply import read_cloud

    d = paths.TEMPLATES_DIR if directory is None else Path(directory)
    json_path = d / f"{kind}.json"
    meta = _read_json(json_path)
    name = meta.get("points_file", f"{kind}.ply")
    if not isinstance(name, str) or Path(name).name != name or name in ("", ".", ".."):
        raise InputError("'points_file' must be a file name beside the template", json_path)
    ply = d / name
    if not ply.is_file():
        raise InputError("file not found", ply)
    points, attrs = read_cloud(ply, "template point cloud")
    if "_dropped_nonfinite" in attrs:
        raise InputError("template point cloud has NaN or infinite points", ply)
    normals = attrs.get("normals", np.zeros((0, 3)))
    sources = meta.get("source_phantoms")
    if not isinstance(sources, list) or not all(isinstance(s, str) for s in sources):
        raise InputError("'source_phantoms' must be a list of phantom names", json_path)
    return Template(kind=kind, points=points, normals=normals,
                    p_T=_vector(meta, "p_T", json_path), n_T=_vector(meta, "n_T", json_path),
                    source_phantoms=sources, meta=meta)
