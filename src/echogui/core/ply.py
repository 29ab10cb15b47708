"""The one PLY reader: every cloud and mesh the command line and the app open come through here.

Why not Open3D's reader: it zero-fills a truncated file without a word (half a raw cloud
gave 11,435 points at the origin, and `estimate` said converged), allocates whatever the
header claims (10¹² vertices), prints RPly's complaints on stderr beside our one line, and
hands Open3D face indices past the vertex table (a face index of 10⁷ segfaulted
`evaluate-surface`). Here the header is parsed and checked against the file size before
any array is made, the data are decoded by plyfile (numpy, every format of the PLY spec,
a truncated element is an error), and what comes out is checked before anything runs on
it: x, y, z present and finite (non-finite rows dropped and counted), coordinates of a
plausible size in metres, face indices inside the vertex table.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from echogui.core.errors import InputError
from echogui.core.files import regular_file

# Coordinates are metres in the work cell ({B}) or a body's frame ({P}): the C1 reaches
# 12 m, the arm 0.85 m. Anything farther is not a measurement of this cell (or not metres),
# and Open3D's Poisson has segfaulted on a cloud shifted by 10⁹ m.
MAX_COORD_M = 100.0
MAX_ELEMENTS = 50_000_000  # 1.2 GB of float64 xyz: far beyond any scan (a sweep: ~25,000)
MAX_HEADER_BYTES = 65536
_SIZES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
          "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


@dataclass(frozen=True)
class Element:
    name: str
    count: int
    properties: tuple  # ((name, type) | (name, ("list", count_type, item_type)), ...)

    def min_bytes(self) -> int:
        """Bytes one record needs at least in a binary file (lists may be empty)."""
        return sum(_SIZES[t[1]] if isinstance(t, tuple) else _SIZES[t] for _, t in self.properties)


@dataclass(frozen=True)
class Header:
    format: str
    elements: tuple
    data_offset: int

    def element(self, name: str) -> Element | None:
        return next((e for e in self.elements if e.name == name), None)


def _bad(what: str, message: str, path) -> InputError:
    return InputError(f"{what}: {message}", path)


def read_header(data: bytes, path, what: str = "PLY file", size: int | None = None) -> Header:
    """Parse and check the header of a PLY file from its first bytes `data` and its `size`
    (default len(data)), InputError on anything odd: counts must fit in the file."""
    size = len(data) if size is None else size
    if not data.startswith(b"ply"):
        raise _bad(what, "not a PLY file", path)
    end = data.find(b"end_header", 0, MAX_HEADER_BYTES)
    if end < 0:
        raise _bad(what, "no 'end_header' in the first 64 KB: not a PLY file", path)
    nl = data.find(b"\n", end)
    if nl < 0:
        raise _bad(what, "the header does not end with a line break", path)
    try:
        text = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise _bad(what, "the header is not ASCII text", path) from None
    fmt, elements, current = None, [], None
    for line in text.replace("\r", "").split("\n")[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format" and len(parts) == 3 and parts[1] in _FORMATS:
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3:
            try:
                count = int(parts[2])
            except ValueError:
                raise _bad(what, f"element {parts[1]!r} has a count that is not an integer", path) from None
            if not 0 <= count <= MAX_ELEMENTS:
                raise _bad(what, f"element {parts[1]!r} claims {count} records (allowed 0..{MAX_ELEMENTS})", path)
            current = [parts[1], count, []]
            elements.append(current)
        elif parts[0] == "property" and current is not None and len(parts) == 3 and parts[1] in _SIZES:
            current[2].append((parts[2], parts[1]))
        elif (parts[0] == "property" and current is not None and len(parts) == 5 and parts[1] == "list"
              and parts[2] in _SIZES and parts[3] in _SIZES):
            current[2].append((parts[4], ("list", parts[2], parts[3])))
        else:
            raise _bad(what, f"unexpected header line {line[:60]!r}", path)
    if fmt is None:
        raise _bad(what, "the header names no known format", path)
    header = Header(fmt, tuple(Element(n, c, tuple(p)) for n, c, p in elements), nl + 1)
    names = [e.name for e in header.elements]
    if len(set(names)) != len(names):
        raise _bad(what, "the header names an element twice", path)
    body = size - header.data_offset
    if fmt == "ascii":
        # Every value takes at least two characters (a digit and a separator).
        need = sum(e.count * 2 * max(len(e.properties), 1) for e in header.elements)
    else:
        need = sum(e.count * e.min_bytes() for e in header.elements)
    if need > body:
        counts = ", ".join(f"{e.count} {e.name}" for e in header.elements)
        raise _bad(what, f"truncated: the header promises {counts} (at least {need} bytes) but "
                         f"{body} bytes follow it", path)
    if fmt != "ascii" and all(not isinstance(t, tuple) for e in header.elements for _, t in e.properties) \
            and need != body:
        raise _bad(what, f"{body - need} bytes more than the header describes (a wrong count?)", path)
    return header


def read_elements(path: str | Path, what: str = "PLY file") -> tuple[Header, dict]:
    """(header, {element name: structured array}) of a PLY file; InputError if it is not a
    complete, well-formed PLY file."""
    from plyfile import PlyData  # noqa: PLC0415 - only the readers need it

    path = regular_file(path, what)
    try:
        with open(path, "rb") as fh:
            head = fh.read(MAX_HEADER_BYTES + 1)
            size = os.fstat(fh.fileno()).st_size
    except OSError as exc:
        raise InputError(f"cannot read {what} ({exc.strerror or exc})", path) from None
    header = read_header(head, path, what, size)
    # Triangle faces: a fixed record size lets plyfile decode them with numpy (and check
    # that every face has three corners); from a path it maps fixed-size records (1 ms for
    # a phantom, against 170 ms parsed from a buffer).
    known = {e.name: {p: 3 for p, t in e.properties if isinstance(t, tuple)}
             for e in header.elements if e.name == "face"}
    try:
        ply = PlyData.read(str(path), known_list_len=known)
        # Copies: nothing keeps the file mapped (a session file may be replaced next).
        out = {e.name: np.array(e.data) for e in ply.elements}
    except Exception as exc:  # noqa: BLE001 - plyfile raises several kinds on malformed data
        raise _bad(what, f"not a readable PLY file ({type(exc).__name__}: {str(exc)[:120]})", path) from None
    return header, out


def _positions(elements: dict, path, what: str) -> np.ndarray:
    v = elements.get("vertex")
    if v is None or not all(k in (v.dtype.names or ()) for k in "xyz"):
        raise _bad(what, "has no vertex element with x, y, z", path)
    if any(v.dtype[k].kind not in "fiu" or v.dtype[k].shape for k in "xyz"):
        raise _bad(what, "x, y, z must be scalar numbers", path)
    return np.column_stack([v[k].astype(np.float64) for k in "xyz"])


def _check_magnitude(pts: np.ndarray, path, what: str, max_abs_m: float) -> None:
    if len(pts) == 0:
        return
    far = np.abs(pts).max(axis=1)
    i = int(np.argmax(far))
    if far[i] > max_abs_m:
        hint = ": in millimetres rather than metres?" if far[i] <= 1000 * max_abs_m else ""
        raise _bad(what, f"point {i} lies {far[i]:.3g} m from the origin (more than {max_abs_m:g} m: not "
                         f"metres in this work cell{hint})", path)


def read_cloud(path: str | Path, what: str = "point cloud", min_points: int = 1,
               max_abs_m: float = MAX_COORD_M) -> tuple[np.ndarray, dict]:
    """(points (N,3) float64, {property: (N,) array}) of the vertex element. Rows with a
    non-finite coordinate are dropped (their count in attrs['_dropped_nonfinite']); nx, ny,
    nz come back as attrs['normals'] (N,3)."""
    _, elements = read_elements(path, what)
    pts = _positions(elements, path, what)
    v = elements["vertex"]
    attrs = {}
    for name in v.dtype.names:
        if name in "xyz" or name in ("nx", "ny", "nz"):
            continue
        col = v[name]
        if col.dtype.kind == "O" or col.dtype.shape:
            raise _bad(what, f"vertex property {name!r} is a list, expected one number per point", path)
        attrs[name] = np.asarray(col)
    if all(k in v.dtype.names for k in ("nx", "ny", "nz")):
        attrs["normals"] = np.column_stack([v[k].astype(np.float64) for k in ("nx", "ny", "nz")])
    if len(pts) == 0:
        raise _bad(what, "has no points (empty PLY)", path)
    finite = np.all(np.isfinite(pts), axis=1)
    if not finite.all():
        if not finite.any():
            raise _bad(what, "every point is NaN or infinite", path)
        pts = pts[finite]
        attrs = {k: a[finite] for k, a in attrs.items()}
        attrs["_dropped_nonfinite"] = np.array([int((~finite).sum())])
    _check_magnitude(pts, path, what, max_abs_m)
    if len(pts) < min_points:
        raise _bad(what, f"has only {len(pts)} points (need at least {min_points})", path)
    return pts, attrs


def read_mesh(path: str | Path, what: str = "mesh", max_abs_m: float = MAX_COORD_M,
              require_faces: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V,3) float64, triangles (F,3) int32) of a triangle mesh: every vertex
    finite, every index inside the vertex table."""
    _, elements = read_elements(path, what)
    v = _positions(elements, path, what)
    if not np.all(np.isfinite(v)):
        raise _bad(what, "has vertices that are NaN or infinite", path)
    _check_magnitude(v, path, what, max_abs_m)
    face = elements.get("face")
    if face is None or not face.dtype.names:
        if require_faces:
            raise _bad(what, "has no faces", path)
        return v, np.zeros((0, 3), np.int32)
    col = face[face.dtype.names[0]]
    if col.dtype.kind == "O":  # plyfile hands fixed-length lists back as one array per face
        col = np.stack(col) if len(col) else np.zeros((0, 3), np.int32)
    if col.ndim != 2 or col.shape[1] != 3 or col.dtype.kind not in "iu":
        raise _bad(what, "faces must be triangles of integer vertex indices", path)
    f = col.astype(np.int64)
    if len(f) == 0 and require_faces:
        raise _bad(what, "has no faces", path)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        bad = int(f.max()) if f.max() >= len(v) else int(f.min())
        raise _bad(what, f"a face refers to vertex {bad}, but there are {len(v)} vertices", path)
    return v, f.astype(np.int32)
