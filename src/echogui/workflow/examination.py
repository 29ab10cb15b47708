"""One examination: its session folder and the results so far, each saved as it is recorded.

The model the wizard's pages share (gui/session_controller.py adds Qt signals to it, napari
style: the model knows nothing of Qt) and the one `echogui exam` records into, so both write
the same session. Recording a result invalidates what was computed from the one it replaces
(a new raw cloud drops the pose). A failure to save is reported through `_save_failed` and
never loses the in-memory result.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable

import numpy as np

from echogui.core.calibration import CalibrationResult
from echogui.core.errors import InputError
from echogui.core.estimate import EstimateResult
from echogui.core.reconstruction import RawCloud
from echogui.core.session import Session
from echogui.core.sweep_capture import SweepCapture

log = logging.getLogger(__name__)

# What `_changed` reports, in the order listeners hear it.
ASPECTS = ("session", "calibration", "cloud", "pose", "marker")


class Examination:
    def __init__(self):
        self.session: Session | None = None
        self.offline = False  # opened from disk: no devices, view / re-pick / reprocess
        self.failures: dict[str, str] = {}  # step -> why it failed (cleared on retry)
        self._log_handler: logging.Handler | None = None
        self._reset_data()

    # --- hooks: the GUI's controller turns these into signals -------------------------
    def _changed(self, *aspects: str) -> None:
        """Called after every change, with which of ASPECTS changed (possibly none)."""

    def _save_failed(self, what: str, exc: Exception) -> None:
        log.error("could not save %s: %s", what, exc)

    # --- state ---------------------------------------------------------------------------
    @property
    def raw_points(self) -> np.ndarray | None:
        return None if self.raw_cloud is None else np.asarray(self.raw_cloud.points)

    def surface_points(self) -> np.ndarray | None:
        """The scanned body surface an approach is checked against (clean, else raw)."""
        return self.clean_points if self.clean_points is not None else self.raw_points

    def set_failed(self, step: str, why: str | None) -> None:
        if why is None:
            self.failures.pop(step, None)
        else:
            self.failures[step] = why
        self._changed()

    def _reset_data(self) -> None:
        self.calibration: CalibrationResult | None = None
        self.calibration_source = ""  # "this session" / where a reused calibration came from
        self.calibration_capture: dict | None = None
        self.sweeps: SweepCapture | None = None
        self.sweeps_complete = False
        self.raw_cloud: RawCloud | None = None
        self.clean_points: np.ndarray | None = None
        self.pose: dict | None = None  # POSE.json
        self.estimate_result: EstimateResult | None = None
        self.marker: np.ndarray | None = None
        self.marker_skipped = False
        self.moved_to_precontact = False
        self.failures.clear()

    # --- sessions --------------------------------------------------------------------------
    def start_session(self, session: Session) -> Session:
        """Record into this new, live session from now on (its log included)."""
        self._reset_data()
        self.session = session
        self.offline = False
        self._attach_log(session.log_file)
        log.info("session created at %s", session.path)
        self._changed("session")
        return session

    def open_session(self, path: str | Path) -> list[str]:
        """Open a session folder offline. Raises InputError if it cannot be read at all;
        returns the problems of individual files (those are left out, the rest is shown)."""
        s = Session.open(path, strict=False)
        problems = list(s.problems)
        loaded: dict[str, Any] = {}
        for kind, loader in (("calibration", s.load_calibration), ("calibration_capture", s.load_calibration_capture),
                             ("sweeps", s.load_sweeps), ("raw_cloud", s.load_raw_cloud), ("pose", s.load_pose),
                             ("marker", s.load_marker)):
            if not s.has(kind):
                continue
            try:
                loaded[kind] = loader()
            except (InputError, ModuleNotFoundError, ValueError, KeyError, OSError) as exc:
                problems.append(f"{kind}: {exc}")
        self._reset_data()
        self.session = s
        self.offline = True
        self.calibration = loaded.get("calibration")
        self.calibration_source = "this session" if self.calibration is not None else ""
        self.calibration_capture = loaded.get("calibration_capture")
        self.sweeps = loaded.get("sweeps")
        self.sweeps_complete = bool(s.entry("sweeps").get("complete", True)) if self.sweeps is not None else False
        self.raw_cloud = loaded.get("raw_cloud")
        self.pose = loaded.get("pose")
        self.marker = loaded.get("marker")
        self._attach_log(s.log_file)
        log.info("session opened offline: %s (%d problems)", s.path, len(problems))
        self._changed(*ASPECTS)
        return problems

    def _attach_log(self, path: Path) -> None:
        self.detach_log()
        try:
            h = logging.FileHandler(path, encoding="utf-8")
        except OSError:
            log.warning("cannot write the session log %s (read-only?)", path)
            return
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        h.setLevel(logging.INFO)
        root = logging.getLogger()
        root.addHandler(h)
        if root.level > logging.INFO or root.level == logging.NOTSET:
            root.setLevel(logging.INFO)
        self._log_handler = h

    def detach_log(self) -> None:
        if self._log_handler is not None:
            logging.getLogger().removeHandler(self._log_handler)
            self._log_handler.close()
            self._log_handler = None

    def save(self, what: str, fn: Callable[[Session], object]) -> None:
        """Save into the session; a failure to save is reported, the in-memory result kept."""
        try:
            if self.session is not None:
                fn(self.session)
        except Exception as exc:
            log.exception("saving %s failed", what)
            self._save_failed(what, exc)

    # --- results ---------------------------------------------------------------------------
    def set_calibration(self, result: CalibrationResult | None, source: str = "this session",
                        save: bool = True) -> None:
        self.calibration = result
        self.calibration_source = source
        self.failures.pop("calibrate", None)
        if save and result is not None:
            self.save("calibration", lambda s: s.save_calibration(result))
        self._changed("calibration")

    def set_calibration_capture(self, capture: dict | None) -> None:
        self.calibration_capture = capture
        self._changed()

    def set_sweeps(self, sweeps: SweepCapture | None, complete: bool) -> None:
        self.sweeps = sweeps
        self.sweeps_complete = bool(complete)
        self._changed()

    def set_raw_cloud(self, cloud: RawCloud | None, save: bool = True) -> None:
        self.raw_cloud = cloud
        self.pose = None
        self.estimate_result = None
        self.moved_to_precontact = False
        if save and cloud is not None:
            self.save("raw cloud", lambda s: s.save_raw_cloud(cloud))
        self._changed("cloud", "pose")

    def set_marker(self, point_m: np.ndarray | None, skipped: bool = False) -> None:
        self.marker = None if point_m is None else np.asarray(point_m, dtype=float)
        self.marker_skipped = bool(skipped)
        self.save("marker", lambda s: s.save_marker(self.marker))
        self._changed("marker")

    def set_estimate(self, result: EstimateResult | None, params: dict | None = None) -> None:
        self.estimate_result = result
        self.pose = None if result is None else dict(result.pose)
        self.moved_to_precontact = False
        self.failures.pop("estimate", None)
        if result is not None:
            self.save("pose", lambda s: s.save_pose(self.pose, params=params))
            pts = self.clean_points = np.asarray(result.preprocess.points, dtype=float)
            self.save("clean cloud", lambda s: s.save_clean_cloud(pts))
        self._changed("pose")

    def set_moved(self, moved: bool) -> None:
        self.moved_to_precontact = bool(moved)
        if moved:
            self.save("event", lambda s: s.log_event("moved to the pre-contact pose"))
        self._changed()
