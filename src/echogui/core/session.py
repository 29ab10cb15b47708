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
      log.txt                   the application log for this session

Every write is atomic (temporary file, then rename) and the manifest is rewritten after
the file it describes, so a crash leaves either the old or the new state, never half.
Captured data is saved before anything is computed from it (architecture rule).
`Session.open` validates every file it lists and says what is wrong with which file.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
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
    "sweeps": "sweeps.npz",
    "raw_cloud": "raw.ply",
    "clean_cloud": "clean.ply",
    "pose": "pose.json",
    "marker": "marker.json",
}
LOG_FILE = "log.txt"
POSE_KEYS = ("probe_point_m", "probe_normal", "probe_pose", "template", "scale", "fitness",
             "inlier_rmse_m", "converged", "elapsed_s")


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
        s = cls(path, manifest)
        for kind in list(files):
            try:
                s._validate(kind)
            except InputError as exc:
                if strict:
                    raise
                s.problems.append(str(exc))
                files.pop(kind)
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

    def save_sweep_capture(self, arrays: SweepCapture | dict, complete: bool = True) -> Path:
        """Called repeatedly while sweeping (incremental saves) and once at the end; an
        aborted sweep stays on disk marked `complete: false`."""
        return self._save_npz("sweeps", arrays, complete=bool(complete))

    def save_calibration(self, result) -> Path:
        from echogui.core.calibration import save_calibration

        p = self.file("calibration")
        save_calibration(p, result)
        return self._record("calibration", overall_rms_m=float(result.overall_rms_m))

    def save_raw_cloud(self, cloud) -> Path:
        from echogui.core.reconstruction import write_raw_cloud

        write_raw_cloud(self.file("raw_cloud"), cloud)
        return self._record("raw_cloud", points=len(cloud))

    def save_clean_cloud(self, points: np.ndarray, normals: np.ndarray | None = None) -> Path:
        io.write_cloud_ply(self.file("clean_cloud"), points, normals)
        return self._record("clean_cloud", points=int(len(points)))

    def save_pose(self, pose: dict, params: dict | None = None) -> Path:
        io.write_json_atomic(self.file("pose"), pose)
        return self._record("pose", converged=bool(pose.get("converged", False)), params=params or {})

    def save_marker(self, marker_m) -> Path:
        data = {"marker_m": None if marker_m is None else [float(v) for v in marker_m],
                "picked_utc": utc_now()}
        io.write_json_atomic(self.file("marker"), data)
        return self._record("marker")

    def log_event(self, message: str, **fields) -> None:
        self.manifest["events"].append({"utc": utc_now(), "message": message, **io.to_jsonable(fields)})
        self._write_manifest()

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

    def _save_npz(self, kind: str, arrays: dict, **info) -> Path:
        io.save_npz_atomic(self.file(kind), **arrays)
        n = {k: int(np.asarray(v).shape[0]) for k, v in arrays.items() if np.asarray(v).ndim}
        return self._record(kind, samples=max(n.values(), default=0), **info)

    def _record(self, kind: str, **info) -> Path:
        p = self.file(kind)
        self.manifest["files"][kind] = {"file": FILES[kind], "saved_utc": utc_now(),
                                        "sha256": _sha256(p), **io.to_jsonable(info)}
        self._write_manifest()
        return p

    def _write_manifest(self) -> None:
        io.write_json_atomic(self.path / "session.json", self.manifest)

    def _validate(self, kind: str) -> None:
        if kind not in FILES:
            raise InputError(f"manifest lists an unknown file kind {kind!r}", self.path / "session.json")
        p = self.file(kind)
        if not p.is_file():
            raise InputError(f"listed in the manifest as {kind} but missing", p)
        want = self.manifest["files"][kind].get("sha256")
        if want and _sha256(p) != want:
            raise InputError(f"{kind} file changed or is corrupt (checksum differs from the manifest)", p)
        if kind == "calibration_capture":
            io.load_calibration_capture(p)
        elif kind == "sweeps":
            io.load_sweep_capture(p)
        elif kind == "calibration":
            self.load_calibration()
        elif kind in ("raw_cloud", "clean_cloud"):
            io.read_cloud_ply(p, what=kind.replace("_", " "))
        elif kind == "pose":
            pose = io.read_json(p, what="pose")
            missing = [k for k in POSE_KEYS if k not in pose]
            if missing:
                raise InputError(f"pose is missing {', '.join(missing)}", p)
        elif kind == "marker":
            io.read_json(p, what="marker")


def _safe(name: str) -> str:
    keep = "".join(c if c.isalnum() or c in "-_" else "-" for c in name.strip())
    return keep.strip("-")[:40] or "session"
