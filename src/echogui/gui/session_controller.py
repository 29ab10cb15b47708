"""The examination model the pages share: session folder, data so far, devices, STOP.

A QObject on the main thread (signals only, no widgets). Pages read from it and ask it
to record results; it saves each result to the session as it happens. Everything that
talks to a device or computes runs elsewhere (workers); this object only holds results.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import QObject, Signal

from echogui.core.errors import InputError
from echogui.core.session import Session
from echogui.gui.settings import AppSettings

log = logging.getLogger(__name__)


@dataclass
class DeviceSet:
    """What Connect produced; owned by the controller, closed by `disconnect`."""

    lidar: Any = None
    robot: Any = None
    envelope: Any = None
    world: Any = None  # WorldHandle of the simulated world (None on hardware)
    lidar_info: Any = None
    lidar_health: Any = None
    profile: Any = None
    info: dict = field(default_factory=dict)

    def close(self) -> None:
        """Blocking teardown; run from a worker or at exit."""
        for what, fn in (("robot", getattr(self.robot, "disconnect", None)),
                         ("lidar", getattr(self.lidar, "close", None)),
                         ("world", getattr(self.world, "stop", None))):
            if fn is None:
                continue
            try:
                fn()
            except Exception:
                log.exception("closing %s failed", what)


class SessionController(QObject):
    changed = Signal()  # anything the step states depend on
    session_changed = Signal()
    calibration_changed = Signal()
    cloud_changed = Signal()
    pose_changed = Signal()
    marker_changed = Signal()
    devices_changed = Signal()
    status = Signal(object)  # device status snapshots (from the DeviceMonitor)
    message = Signal(str)  # status-bar text
    error = Signal(str, str)  # title, one-line message: the window shows a dialog + banner
    stop_requested = Signal()

    def __init__(self, settings: AppSettings, parent: QObject | None = None):
        super().__init__(parent)
        self.settings = settings
        self.session = None  # core.session.Session
        self.offline = False  # opened from disk: no devices, view / re-pick / reprocess
        self.devices: DeviceSet | None = None
        self.monitor = None
        self.calibration = None  # core.calibration.CalibrationResult
        self.calibration_source = ""  # "this session" / path of a reused calibration
        self.calibration_capture: dict | None = None
        self.sweeps: dict | None = None
        self.sweeps_complete = False
        self.raw_cloud = None  # core.reconstruction.RawCloud
        self.clean_points: np.ndarray | None = None
        self.pose: dict | None = None
        self.estimate_result = None
        self.marker: np.ndarray | None = None
        self.marker_skipped = False
        self.moved_to_precontact = False
        self.failures: dict[str, str] = {}  # step -> why it failed (cleared on retry)
        self.last_tcp: np.ndarray | None = None
        # Set by STOP; acquisition and motion tasks poll it. A fresh one per task.
        self.stop_event = threading.Event()
        self._log_handler: logging.Handler | None = None
        self._active_faults: set[str] = set()

    # --- state ----------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self.devices is not None and self.devices.robot is not None

    @property
    def raw_points(self) -> np.ndarray | None:
        return None if self.raw_cloud is None else np.asarray(self.raw_cloud.points)

    def set_failed(self, step: str, why: str | None) -> None:
        if why is None:
            self.failures.pop(step, None)
        else:
            self.failures[step] = why
        self.changed.emit()

    # --- sessions -------------------------------------------------------------------
    def ensure_session(self):
        """The live session, created on first need under the sessions folder."""
        if self.session is not None and not self.offline:
            return self.session
        self._reset_data()
        self.session = Session.create(self.settings.sessions_dir,
                                                   meta={"profile": self.settings.profile})
        self.offline = False
        self._attach_log(self.session.log_file)
        self.settings.add_recent(self.session.path)
        log.info("session created at %s", self.session.path)
        self.session_changed.emit()
        self.changed.emit()
        return self.session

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
        self.settings.add_recent(s.path)
        log.info("session opened offline: %s (%d problems)", s.path, len(problems))
        for sig in (self.session_changed, self.calibration_changed, self.cloud_changed, self.pose_changed,
                    self.marker_changed, self.changed):
            sig.emit()
        return problems

    def _reset_data(self) -> None:
        self.calibration = None
        self.calibration_source = ""
        self.calibration_capture = self.sweeps = None
        self.sweeps_complete = False
        self.raw_cloud = None
        self.clean_points = None
        self.pose = None
        self.estimate_result = None
        self.marker = None
        self.marker_skipped = False
        self.moved_to_precontact = False
        self.failures.clear()

    def _attach_log(self, path: Path) -> None:
        root = logging.getLogger()
        if self._log_handler is not None:
            root.removeHandler(self._log_handler)
            self._log_handler.close()
            self._log_handler = None
        try:
            h = logging.FileHandler(path, encoding="utf-8")
        except OSError:
            log.warning("cannot write the session log %s (read-only?)", path)
            return
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        h.setLevel(logging.INFO)
        root.addHandler(h)
        if root.level > logging.INFO or root.level == logging.NOTSET:
            root.setLevel(logging.INFO)
        self._log_handler = h

    def _save(self, what: str, fn) -> None:
        """Save into the session; a failure to save is reported but never loses the in-memory result."""
        try:
            if self.session is not None:
                fn(self.session)
        except Exception as exc:
            log.exception("saving %s failed", what)
            self.error.emit("Could not save", f"{what}: {exc}")

    # --- results --------------------------------------------------------------------
    def set_calibration(self, result, source: str = "this session", save: bool = True) -> None:
        self.calibration = result
        self.calibration_source = source
        self.failures.pop("calibrate", None)
        if save and result is not None:
            self._save("calibration", lambda s: s.save_calibration(result))
            if self.session is not None and not self.offline:
                self.settings.last_calibration = str(self.session.file("calibration"))
        self.calibration_changed.emit()
        self.changed.emit()

    def set_calibration_capture(self, capture: dict | None) -> None:
        self.calibration_capture = capture
        self.changed.emit()

    def set_sweeps(self, sweeps: dict | None, complete: bool) -> None:
        self.sweeps = sweeps
        self.sweeps_complete = bool(complete)
        self.changed.emit()

    def set_raw_cloud(self, cloud, save: bool = True) -> None:
        self.raw_cloud = cloud
        self.pose = None
        self.estimate_result = None
        self.moved_to_precontact = False
        if save and cloud is not None:
            self._save("raw cloud", lambda s: s.save_raw_cloud(cloud))
        self.cloud_changed.emit()
        self.pose_changed.emit()
        self.changed.emit()

    def set_marker(self, point_m: np.ndarray | None, skipped: bool = False) -> None:
        self.marker = None if point_m is None else np.asarray(point_m, dtype=float)
        self.marker_skipped = bool(skipped)
        self._save("marker", lambda s: s.save_marker(self.marker))
        self.marker_changed.emit()
        self.changed.emit()

    def set_estimate(self, result, params: dict | None = None) -> None:
        self.estimate_result = result
        self.pose = None if result is None else dict(result.pose)
        self.moved_to_precontact = False
        self.failures.pop("estimate", None)
        if self.pose is not None:
            self._save("pose", lambda s: s.save_pose(self.pose, params=params))
            pts = self.clean_points = _clean_points(result)
            self._save("clean cloud", lambda s: s.save_clean_cloud(pts))
        self.pose_changed.emit()
        self.changed.emit()

    def set_moved(self, moved: bool) -> None:
        self.moved_to_precontact = bool(moved)
        if moved and self.session is not None:
            self._save("event", lambda s: s.log_event("moved to the pre-contact pose"))
        self.changed.emit()

    # --- devices --------------------------------------------------------------------
    def set_devices(self, devices: DeviceSet | None) -> None:
        from echogui.gui.workers import DeviceMonitor

        if self.monitor is not None:
            self.monitor.stop()
            self.monitor = None
        self.devices = devices
        if devices is not None:
            # The monitor only reads state, which never waits behind a command (SerializedRobot).
            self.monitor = DeviceMonitor(devices.lidar, devices.robot, parent=self)
            self.monitor.status.connect(self._on_status)
        self.devices_changed.emit()
        self.changed.emit()

    def _on_status(self, snapshot: dict) -> None:
        if self.devices is None:
            return  # a snapshot still queued from a monitor that was just stopped
        r = snapshot.get("robot") or {}
        if r.get("T_B_C") is not None:
            self.last_tcp = r["T_B_C"]
        self._report_faults(snapshot)
        self.status.emit(snapshot)

    def _report_faults(self, snapshot: dict) -> None:
        """A fault is reported once when it appears (not at every poll), and again if it recurs."""
        r = snapshot.get("robot") or {}
        lidar = snapshot.get("lidar") or {}
        faults = {}
        if r.get("emergency_stop"):
            faults["estop"] = ("Emergency stop", "The robot is emergency-stopped. Release the e-stop, then "
                               "reconnect.")
        elif r.get("protective_stop"):
            faults["pstop"] = ("Protective stop", "The robot made a protective stop. Check the patient and "
                               "the path, then unlock it on the pendant (or reconnect).")
        if r and not r.get("connected", True):
            faults["robot"] = ("Robot connection lost", r.get("error", "no data from the robot"))
        if lidar and not lidar.get("connected", True):
            faults["lidar"] = ("LiDAR not responding", f"{lidar.get('error', 'no data')} — is it unplugged? "
                               "Plug it in and reconnect.")
        for key, (title, text) in faults.items():
            if key not in self._active_faults:
                self.error.emit(title, text)
        self._active_faults = set(faults)

    def new_stop_event(self) -> threading.Event:
        self.stop_event = threading.Event()
        return self.stop_event

    def emergency_stop(self) -> None:
        """STOP: flag every running task, and tell the robot to stop without waiting here."""
        self.stop_event.set()
        robot = self.devices.robot if self.devices is not None else None
        if robot is not None:
            # robot.stop() goes over the network; a plain thread keeps the GUI responsive
            # even if the controller is slow to answer.
            threading.Thread(target=_safe_stop, args=(robot,), name="robot-stop", daemon=True).start()
        log.warning("STOP pressed")
        self.message.emit("STOP sent: robot motion halted" if robot is not None else "STOP (no robot connected)")
        self.stop_requested.emit()

    def shutdown(self) -> None:
        """App exit: stop polling, close devices and the simulated world (blocking is fine now)."""
        if self.monitor is not None:
            self.monitor.stop()
            self.monitor = None
        if self.devices is not None:
            self.devices.close()
            self.devices = None
        if self._log_handler is not None:
            logging.getLogger().removeHandler(self._log_handler)
            self._log_handler.close()
            self._log_handler = None


def _safe_stop(robot) -> None:
    try:
        robot.stop()
    except Exception:
        log.exception("robot.stop() failed")


def _clean_points(result) -> np.ndarray:
    return np.asarray(result.preprocess.points, dtype=float)
