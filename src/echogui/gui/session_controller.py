"""The examination the pages share, with Qt signals: `workflow.examination.Examination` (the
session folder and the results so far, saved as they are recorded) plus the devices, their
live status and STOP.

A QObject on the main thread (signals only, no widgets). Pages read from it and ask it to
record results. Everything that talks to a device or computes runs elsewhere (workers).
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import numpy as np
from PySide6.QtCore import QObject, Signal, Slot

from echogui.core.session import Session
from echogui.devices.interfaces import Robot
from echogui.gui.workers import DeviceMonitor
from echogui.workflow.connect import DeviceSet
from echogui.workflow.examination import Examination
from echogui.workflow.settings import AppSettings
from echogui.workflow.status import DeviceStatus

log = logging.getLogger(__name__)


class SessionController(QObject, Examination):
    changed = Signal()  # anything the step states depend on
    session_changed = Signal()
    calibration_changed = Signal()
    cloud_changed = Signal()
    pose_changed = Signal()
    marker_changed = Signal()
    devices_changed = Signal()
    status = Signal(object)  # DeviceStatus snapshots (from the DeviceMonitor)
    message = Signal(str)  # status-bar text
    error = Signal(str, str)  # title, one-line message: the window shows a dialog + banner
    stop_requested = Signal()

    def __init__(self, settings: AppSettings, parent: QObject | None = None):
        QObject.__init__(self, parent)
        Examination.__init__(self)
        self.settings = settings
        self.devices: DeviceSet | None = None
        self.monitor: DeviceMonitor | None = None
        self.last_tcp: np.ndarray | None = None
        # Set by STOP; acquisition and motion tasks poll it. A fresh one per task.
        self.stop_event = threading.Event()
        self._active_faults: set[str] = set()

    # --- the model's hooks as signals ------------------------------------------------
    def _changed(self, *aspects: str) -> None:
        signals = {"session": self.session_changed, "calibration": self.calibration_changed,
                   "cloud": self.cloud_changed, "pose": self.pose_changed, "marker": self.marker_changed}
        for aspect in signals:
            if aspect in aspects:
                signals[aspect].emit()
        self.changed.emit()

    def _save_failed(self, what: str, exc: Exception) -> None:
        self.error.emit("Could not save", f"{what}: {exc}")

    @property
    def connected(self) -> bool:
        return self.devices is not None

    # --- sessions -------------------------------------------------------------------
    def ensure_session(self) -> Session:
        """The live session, created on first need under the sessions folder."""
        if self.session is not None and not self.offline:
            return self.session
        s = Session.create(self.settings.sessions_dir, meta={"profile": self.settings.profile})
        self.settings.add_recent(s.path)
        return self.start_session(s)

    def open_session(self, path: str | Path) -> list[str]:
        problems = Examination.open_session(self, path)
        self.settings.add_recent(self.session.path)
        return problems

    def set_calibration(self, result, source: str = "this session", save: bool = True) -> None:
        if save and result is not None and self.session is not None and not self.offline:
            self.settings.last_calibration = str(self.session.file("calibration"))
        Examination.set_calibration(self, result, source, save)

    # --- devices --------------------------------------------------------------------
    def set_devices(self, devices: DeviceSet | None) -> None:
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

    @Slot(object)
    def _on_status(self, snapshot: DeviceStatus) -> None:
        if self.devices is not None:  # else a snapshot still queued from a monitor just stopped
            self.show_status(snapshot)

    def show_status(self, snapshot: DeviceStatus) -> None:
        """Pass a snapshot on; a fault is reported once when it appears (not at every poll),
        and again if it recurs."""
        if snapshot.robot is not None and snapshot.robot.T_B_C is not None:
            self.last_tcp = snapshot.robot.T_B_C
        faults = snapshot.faults()
        for key, (title, text) in faults.items():
            if key not in self._active_faults:
                self.error.emit(title, text)
        self._active_faults = set(faults)
        self.status.emit(snapshot)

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
        self.detach_log()


def _safe_stop(robot: Robot) -> None:
    try:
        robot.stop()
    except Exception:
        log.exception("robot.stop() failed")
