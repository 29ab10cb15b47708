"""A session: one examination as a folder, saved as it happens and reopened offline.

Layout (file names fixed so outside tools can find them)::

    SESSION_DIR/
      session.json              manifest (format, version, what each file is, step states)
      calibration_capture.npz   contract calibration capture
      calibration.json          contract CALIBRATION.json
      sweeps.npz                contract sweep capture (may be marked incomplete)
      raw.ply                   raw cloud in {B}
      clean.ply                 preprocessed cloud
      pose.json                 contract POSE.json
      marker.json               the picked marker point (evaluation mode)
      first_look.npz            the first look's pass before the sweeps (one-sweep capture)
      first_look.json           what the first look found (or why nothing)
      log.txt                   the application log for this session

Every write is atomic (temporary file, then rename) and the manifest is rewritten after
the file it describes, so a crash leaves either the old or the new state, never half.
Captured data is saved before anything is computed from it (architecture rule).
`Session.open` validates every file it lists and says what is wrong with which file: the
manifest's own structure, that each listed file is a regular file inside the folder (not
a symlink) with the sha256 the manifest recorded (a missing checksum is a problem, never a
skipped check), and its content (a pose with a NaN point or a zero normal does not open).
`Session.batch()` makes several saves one change (reprocess: all of it or none of it);
`Session.export_files()` is what an export may copy: the listed files, nothing else.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import re
import stat
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from echogui.core import io
from echogui.core.errors import InputError
from echogui.core.sweep_capture import SweepCapture

FORMAT = "echogui-session"
VERSION = 1

FILES = {
    "calibration_capture": "calibration_capture.npz",
    "calibration": "calibration.json",
    "calibration_check_capture": "calibration_check_capture.npz",  # the quick check's poses
    "calibration_check": "calibration_check.json",  # its verdict on the stored calibration
    "sweeps": "sweeps.npz",
    "raw_cloud": "raw.ply",
    "clean_cloud": "clean.ply",
    "pose": "pose.json",
    "marker": "marker.json",
    "first_look_capture": "first_look.npz",  # the first look's pass (a one-sweep capture)
    "first_look": "first_look.json",  # what it found, or why nothing (core.first_look)
}
LOG_FILE = "log.txt"
POSE_KEYS = ("probe_point_m", "probe_normal", "probe_pose", "template", "scale", "fitness",
             "inlier_rmse_m", "converged", "elapsed_s")
MANIFEST = "session.json"
_SHA256 = re.compile(r"[0-9a-f]{64}")
MAX_POINT_M = 100.0  # a probe point or marker this far from the robot base is not in the work cell


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class Session:
    path: Path
    manifest: dict
    problems: list[str] = field(default_factory=list)  # filled by open(strict=False)
    _staged: dict | None = field(default=None, repr=False)  # tmp -> final while in batch()
    # Entries open(strict=False) left out: written back with the manifest, so a later save
    # does not make the session forget a file it only could not read today.
    _set_aside: dict = field(default_factory=dict, repr=False)

    # -- creating and opening -------------------------------------------------------------

    @classmethod
    def create(cls, parent_dir: str | Path, name: str | None = None, meta: dict | None = None) -> "Session":
        """A new empty session folder under `parent_dir`, named by UTC time (+ name)."""
        parent = Path(parent_dir)
        parent.mkdir(parents=True, exist_ok=True)
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
        base = f"{stamp}-{_safe(name)}" if name else stamp
        path = parent / base
        k = 1
        while path.exists():
            k += 1
            path = parent / f"{base}-{k}"
        return cls.create_at(path, name, meta)

    @classmethod
    def create_at(cls, path: str | Path, name: str | None = None, meta: dict | None = None) -> "Session":
        """A new session in the folder `path`, which must not exist yet or be empty
        (InputError otherwise: an existing examination is never written into)."""
        path = Path(path)
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise InputError("the session folder exists and is not empty", path)
        if not path.parent.is_dir():
            raise InputError("the folder for the session does not exist", path.parent)
        path.mkdir(exist_ok=True)
        from echogui import __version__

        manifest = {
            "format": FORMAT,
            "version": VERSION,
            "created_utc": utc_now(),
            "app_version": __version__,
            "name": name or "",
            "meta": meta or {},
            "files": {},
            "events": [],
        }
        s = cls(path, manifest)
        s._write_manifest()
        return s

    @classmethod
    def open(cls, path: str | Path, strict: bool = True) -> "Session":
        """Open and validate a session folder.

        strict: any problem raises InputError naming the file and what is wrong.
        Not strict: the session opens with `problems` listed and the bad files left out of
        `files`, so the app can still show what is good.
        """
        path = Path(path)
        if not path.is_dir():
            raise InputError("no such session folder", path)
        manifest = io.read_json(path / "session.json", what="session manifest")
        if manifest.get("format") != FORMAT:
            raise InputError(f"not an echogui session (format is {manifest.get('format')!r})",
                             path / "session.json")
        version = manifest.get("version")
        if not isinstance(version, int) or version > VERSION or version < 1:
            raise InputError(f"unsupported session version {version!r} (this echogui reads 1..{VERSION})",
                             path / "session.json")
        files = manifest.get("files")
        if not isinstance(files, dict):
            raise InputError("manifest has no 'files' table", path / "session.json")
        _check_manifest(manifest, path / MANIFEST)
        s = cls(path, manifest)
        for kind in list(files):
            try:
                s._validate(kind)
            except InputError as exc:
                if strict:
                    raise
                s.problems.append(str(exc))
                s._set_aside[kind] = files.pop(kind)
        return s

    # -- reading ---------------------------------------------------------------------------

    def has(self, kind: str) -> bool:
        return kind in self.manifest["files"]

    def file(self, kind: str) -> Path:
        return self.path / FILES[kind]

    def entry(self, kind: str) -> dict:
        return self.manifest["files"].get(kind, {})

    @property
    def log_file(self) -> Path:
        return self.path / LOG_FILE

    def load_calibration_capture(self) -> dict:
        return io.load_calibration_capture(self.file("calibration_capture"))

    def load_sweeps(self) -> SweepCapture:
        return SweepCapture.from_arrays(io.load_sweep_capture(self.file("sweeps")))

    def load_calibration(self):
        from echogui.core.calibration import load_calibration

        return load_calibration(self.file("calibration"))

    def load_raw_cloud(self):
        from echogui.core.reconstruction import read_raw_cloud

        return read_raw_cloud(self.file("raw_cloud"))

    def load_pose(self) -> dict:
        return io.read_json(self.file("pose"), what="pose")

    def load_marker(self) -> np.ndarray | None:
        if not self.has("marker"):
            return None
        m = io.read_json(self.file("marker"), what="marker")
        return None if m.get("marker_m") is None else np.asarray(m["marker_m"], dtype=float)

    # -- saving (each is atomic and then recorded in the manifest) --------------------------

    def save_calibration_capture(self, arrays: dict) -> Path:
        return self._save_npz("calibration_capture", arrays)

    def save_calibration_check_capture(self, arrays: dict) -> Path:
        return self._save_npz("calibration_check_capture", arrays)

    def save_calibration_check(self, check: dict) -> Path:
        io.write_json_atomic(self.file("calibration_check"), check)
        return self._record("calibration_check", passed=bool(check.get("passed")))

    def save_sweep_capture(self, arrays: SweepCapture | dict, complete: bool = True) -> Path:
        """Called repeatedly while sweeping (incremental saves) and once at the end; an
        aborted sweep stays on disk marked `complete: false`."""
        return self._save_npz("sweeps", arrays, complete=bool(complete))

    def save_first_look(self, arrays: SweepCapture | dict, found: dict) -> Path:
        """The first look's pass and what was made of it (`workflow.first_look`)."""
        self._save_npz("first_look_capture", arrays)
        io.write_json_atomic(self._target("first_look"), found)
        return self._record("first_look", found=bool(found.get("found")))

    def load_first_look(self) -> dict:
        return io.read_json(self.file("first_look"), what="first look")

    def save_calibration(self, result) -> Path:
        from echogui.core.calibration import save_calibration

        save_calibration(self._target("calibration"), result)
        return self._record("calibration", overall_rms_m=float(result.overall_rms_m))

    def save_raw_cloud(self, cloud) -> Path:
        from echogui.core.reconstruction import write_raw_cloud

        write_raw_cloud(self._target("raw_cloud"), cloud)
        return self._record("raw_cloud", points=len(cloud))

    def save_clean_cloud(self, points: np.ndarray, normals: np.ndarray | None = None) -> Path:
        io.write_cloud_ply(self._target("clean_cloud"), points, normals)
        return self._record("clean_cloud", points=int(len(points)))

    def save_pose(self, pose: dict, params: dict | None = None) -> Path:
        io.write_json_atomic(self._target("pose"), pose)
        return self._record("pose", converged=bool(pose.get("converged", False)), params=params or {})

    def save_marker(self, marker_m) -> Path:
        data = {"marker_m": None if marker_m is None else [float(v) for v in marker_m],
                "picked_utc": utc_now()}
        io.write_json_atomic(self._target("marker"), data)
        return self._record("marker")

    def log_event(self, message: str, **fields) -> None:
        self.manifest["events"].append({"utc": utc_now(), "message": message, **io.to_jsonable(fields)})
        if self._staged is None:
            self._write_manifest()

    @contextmanager
    def batch(self):
        """Saves inside this block become one change: each file is written beside its final
        name, and only when the block ends without an error are they all renamed into place
        and the manifest written once. An error anywhere leaves the session as it was."""
        if self._staged is not None:
            yield self
            return
        before = {"files": {k: dict(v) for k, v in self.manifest["files"].items()},
                  "events": list(self.manifest["events"])}
        self._staged = {}
        try:
            yield self
            for tmp, final in self._staged.items():
                os.replace(tmp, final)
            staged, self._staged = self._staged, None
            self._write_manifest()
        except BaseException:
            for tmp in self._staged or {}:
                try:
                    os.unlink(tmp)
                except FileNotFoundError:
                    pass
            self._staged = None
            self.manifest.update(before)
            raise

    def export_files(self) -> list[Path]:
        """The files an export may copy: the manifest, the log, and every listed file that
        is a regular file of this folder (no symlink, nothing outside), by validation."""
        out = []
        for p in [self.path / MANIFEST, self.log_file] + [self.file(k) for k in FILES if self.has(k)]:
            try:
                st = os.lstat(p)
            except FileNotFoundError:
                continue
            if stat.S_ISREG(st.st_mode) and p.resolve().parent == self.path.resolve():
                out.append(p)
        return out

    def copy_to(self, dest: str | Path) -> Path:
        """Copy the session's files (export_files) into a new folder `dest`."""
        import shutil

        dest = Path(dest)
        dest.mkdir(parents=True, exist_ok=False)
        for p in self.export_files():
            shutil.copyfile(p, dest / p.name)
        return dest

    # -- summary ----------------------------------------------------------------------------

    def summary(self) -> str:
        m = self.manifest
        lines = [f"session {self.path.name}  (created {m.get('created_utc', '?')}, echogui {m.get('app_version', '?')})"]
        if m.get("name"):
            lines.append(f"  name: {m['name']}")
        if not m["files"]:
            lines.append("  (no data yet)")
        for kind in FILES:
            e = m["files"].get(kind)
            if e is None:
                continue
            extra = ", ".join(f"{k} {v}" for k, v in e.items()
                              if k not in ("file", "sha256", "saved_utc", "params"))
            lines.append(f"  {kind:20s} {e['file']:24s} saved {e.get('saved_utc', '?')}"
                         + (f"  ({extra})" if extra else ""))
        if self.has("calibration"):
            c = self.load_calibration()
            lines.append(f"  calibration: RMS {c.overall_rms_m * 1e3:.2f} mm, {c.n_poses_used} poses")
        if self.has("pose"):
            p = self.load_pose()
            pt = np.asarray(p.get("probe_point_m", [np.nan] * 3)) * 1e3
            lines.append(f"  pose: p_S = ({pt[0]:.1f}, {pt[1]:.1f}, {pt[2]:.1f}) mm, template "
                         f"{p.get('template')}, scale {p.get('scale')}, fitness {p.get('fitness')}, "
                         f"converged {p.get('converged')}")
        for prob in self.problems:
            lines.append(f"  PROBLEM: {prob}")
        return "\n".join(lines)

    # -- internals --------------------------------------------------------------------------

    def _target(self, kind: str) -> Path:
        """Where a save of `kind` writes: the file itself, or inside batch() a hidden name
        beside it that the batch renames at its end."""
        if self._staged is None:
            return self.file(kind)
        tmp = self.path / f".{FILES[kind]}.batch{Path(FILES[kind]).suffix}"
        self._staged[tmp] = self.file(kind)
        return tmp

    def _save_npz(self, kind: str, arrays: dict, **info) -> Path:
        io.save_npz_atomic(self._target(kind), **arrays)
        n = {k: int(np.asarray(v).shape[0]) for k, v in arrays.items() if np.asarray(v).ndim}
        return self._record(kind, samples=max(n.values(), default=0), **info)

    def _record(self, kind: str, **info) -> Path:
        p = self.file(kind)
        staged = {v: k for k, v in (self._staged or {}).items()}
        self.manifest["files"][kind] = {"file": FILES[kind], "saved_utc": utc_now(),
                                        "sha256": _sha256(staged.get(p, p)), **io.to_jsonable(info)}
        if self._staged is None:
            self._write_manifest()
        return p

    def _write_manifest(self) -> None:
        files = {**{k: v for k, v in self._set_aside.items() if k not in self.manifest["files"]},
                 **self.manifest["files"]}
        io.write_json_atomic(self.path / MANIFEST, {**self.manifest, "files": files})

    def _validate(self, kind: str) -> None:
        if kind not in FILES:
            raise InputError(f"manifest lists an unknown file kind {kind!r}", self.path / "session.json")
        p = self.file(kind)
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            raise InputError(f"listed in the manifest as {kind} but missing", p) from None
        if stat.S_ISLNK(st.st_mode):
            raise InputError(f"{kind} is a symbolic link (a session holds its own files)", p)
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"{kind} is not a regular file", p)
        entry = self.manifest["files"][kind]
        want = entry.get("sha256")
        if not isinstance(want, str) or not _SHA256.fullmatch(want):
            raise InputError(f"the manifest has no valid sha256 for {kind}: its integrity cannot be checked", p)
        if _sha256(p) != want:
            raise InputError(f"{kind} file changed or is corrupt (checksum differs from the manifest)", p)
        if kind in ("calibration_capture", "calibration_check_capture"):
            io.load_calibration_capture(p)
        elif kind in ("sweeps", "first_look_capture"):
            io.load_sweep_capture(p)
        elif kind == "first_look":
            io.read_json(p, what="first look")
        elif kind == "calibration":
            self.load_calibration()
        elif kind in ("raw_cloud", "clean_cloud"):
            io.read_cloud_ply(p, what=kind.replace("_", " "))
        elif kind == "pose":
            check_pose(io.read_json(p, what="pose"), p)
        elif kind == "marker":
            m = io.read_json(p, what="marker")
            if m.get("marker_m") is not None:
                _vector(m, "marker_m", p, "marker")


def _check_manifest(manifest: dict, path: Path) -> None:
    """The manifest's own fields have the types the app reads them as (InputError)."""
    for key in ("name", "created_utc", "app_version"):
        io.typed(manifest, key, "str", path)
    io.typed(manifest, "meta", "dict", path)
    events = io.typed(manifest, "events", "list", path, default=None)
    if events is None:
        manifest["events"] = []
    elif not all(isinstance(e, dict) for e in events):
        raise InputError("'events' must be a list of objects", path)
    for kind, entry in manifest["files"].items():
        if not isinstance(entry, dict):
            raise InputError(f"the manifest entry for {kind!r} must be an object, not {type(entry).__name__}",
                             path)
        if kind in FILES and entry.get("file", FILES[kind]) != FILES[kind]:
            raise InputError(f"the manifest names {entry.get('file')!r} for {kind}; a session keeps it in "
                             f"{FILES[kind]}", path)


def _vector(d: dict, key: str, path, what: str, shape=(3,)) -> np.ndarray:
    try:
        v = np.asarray(d[key], dtype=float)
    except (KeyError, TypeError, ValueError, OverflowError):
        raise InputError(f"{what} has no numeric '{key}'", path) from None
    if v.shape != shape or not np.all(np.isfinite(v)):
        raise InputError(f"{what}: '{key}' must be {' x '.join(map(str, shape))} finite numbers", path)
    return v


def check_pose(pose: dict, path) -> None:
    """A POSE.json a session may show or move to: the contract keys, a finite probe point in
    the work cell, a unit normal, a rigid probe pose, typed fields."""
    missing = [k for k in POSE_KEYS if k not in pose]
    if missing:
        raise InputError(f"pose is missing {', '.join(missing)}", path)
    point = _vector(pose, "probe_point_m", path, "pose")
    if np.abs(point).max() > MAX_POINT_M:
        raise InputError(f"pose: the probe point is {np.abs(point).max():.3g} m from the robot base", path)
    normal = _vector(pose, "probe_normal", path, "pose")
    if abs(np.linalg.norm(normal) - 1.0) > 1e-3:
        raise InputError(f"pose: 'probe_normal' is not a unit vector (length {np.linalg.norm(normal):.3g})", path)
    T = _vector(pose, "probe_pose", path, "pose", (4, 4))
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0
            or np.abs(T[3] - (0, 0, 0, 1)).max() > 1e-9):
        raise InputError("pose: 'probe_pose' is not a rigid transform", path)
    if not isinstance(pose["converged"], bool):
        raise InputError("pose: 'converged' must be true or false", path)
    # null, as the numbers below, when no template was fitted (a manual pose with no estimate)
    if pose["template"] is not None and not isinstance(pose["template"], str):
        raise InputError("pose: 'template' must be a string or null", path)
    for key in ("scale", "fitness", "inlier_rmse_m", "elapsed_s"):
        v = pose[key]
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise InputError(f"pose: '{key}' must be a number", path)


def _safe(name: str) -> str:
    keep = "".join(c if c.isalnum() or c in "-_" else "-" for c in name.strip())
    return keep.strip("-")[:40] or "session"
