"""Connect: start the simulated world (or use the hardware), open the LiDAR, connect the robot."""

from __future__ import annotations

from functools import partial

from PySide6.QtCore import Signal, Slot
from PySide6.QtWidgets import QFormLayout, QHBoxLayout, QMessageBox, QProgressBar, QPushButton

from echogui.devices.interfaces import Robot
from echogui.gui.workers import Step
from echogui.workflow.connect import DeviceSet, connect
from echogui.workflow.status import DeviceStatus
from echogui.gui.pages.base import Page, wrapped_label


class ConnectPage(Page):
    step = "connect"
    title = "Connect"
    help_text = ("Connect the LiDAR and the robot. With the simulated profile (default) the app starts a "
                 "simulated world and connects to it exactly as it would to the hardware. "
                 "Change the profile in Settings. To look at an old examination, use File → Open session.")
    open_session_requested = Signal()

    def __init__(self, controller, viewport=None, parent=None):
        super().__init__(controller, viewport, parent)
        form = QFormLayout()
        self.profile_label = wrapped_label()
        self.lidar_label = wrapped_label("—")
        self.robot_label = wrapped_label("—")
        for w in (self.lidar_label, self.robot_label):
            w.setWordWrap(True)
        form.addRow("Profile:", self.profile_label)
        form.addRow("LiDAR:", self.lidar_label)
        form.addRow("Robot:", self.robot_label)
        self.layout_.addLayout(form)
        row = QHBoxLayout()
        self.connect_button = QPushButton("Connect")
        self.disconnect_button = QPushButton("Disconnect")
        self.offline_button = QPushButton("Open a session offline…")
        # Shown only while the robot is protective-stopped: unlock it once the cause is checked.
        self.recover_button = QPushButton("Unlock protective stop")
        self.recover_button.hide()
        self.recover_box: QMessageBox | None = None
        self.recover_confirm = None
        for b in (self.connect_button, self.disconnect_button, self.offline_button, self.recover_button):
            row.addWidget(b)
        row.addStretch(1)
        self.layout_.addLayout(row)
        self.progress = QProgressBar()
        self.progress.setRange(0, 100)
        self.progress.hide()
        self.state_label = wrapped_label()
        self.state_label.setWordWrap(True)
        self.layout_.addWidget(self.progress)
        self.layout_.addWidget(self.state_label)
        self.layout_.addStretch(1)
        self._connect_runner = self.runner("connect",
                                           progress=self._on_progress, finished=self._on_connected,
                                           failed=self._on_failed, cancelled=self._on_cancelled)
        self._disconnect_runner = self.runner("disconnect", done=self._refresh)
        self._recover_runner = self.runner("recover", finished=self._on_recovered, failed=self._on_recover_failed)
        self.recover_button.clicked.connect(self.recover)
        controller.status.connect(self._on_status)
        self.connect_button.clicked.connect(self.start_connect)
        self.disconnect_button.clicked.connect(self.start_disconnect)
        self.offline_button.clicked.connect(self.open_session_requested)
        controller.devices_changed.connect(self._refresh)
        self._refresh()

    @Slot()
    def _refresh(self) -> None:
        self.profile_label.setText(self.controller.settings.profile_text())
        busy = self.busy
        connected = self.controller.connected
        self.connect_button.setEnabled(not connected and not busy)
        self.disconnect_button.setEnabled(connected and not busy)
        d = self.controller.devices
        if d is not None:
            self.lidar_label.setText(d.lidar_text())
            self.robot_label.setText(f"{d.robot.host} — connected")
            self.state_label.setText("Connected. Continue with Calibrate.")
        elif not busy:
            self.lidar_label.setText("—")
            self.robot_label.setText("—")

    def on_enter(self) -> None:
        self._refresh()

    @Slot()
    def start_connect(self) -> None:
        if self.controller.connected or self.busy:
            return
        self.controller.set_failed("connect", None)
        self.progress.setValue(0)
        self.progress.show()
        self.state_label.setText("Connecting…")
        s = self.controller.settings
        self._connect_runner.start(Step(connect, s.device_profile(), robot_stale_after_s=s.robot_stale_after_s or None))
        self._refresh()

    @Slot()
    def start_disconnect(self) -> None:
        d = self.controller.devices
        if d is None or self.busy:
            return
        self.controller.set_devices(None)
        self.state_label.setText("Disconnecting…")
        self._disconnect_runner.start(partial(_close, d))
        self._refresh()

    @Slot(object)
    def _on_status(self, snap: DeviceStatus) -> None:
        stopped = snap.robot is not None and snap.robot.protective_stop
        self.recover_button.setVisible(stopped)
        self.recover_button.setEnabled(stopped and not self._recover_runner.running)

    @Slot()
    def recover(self) -> None:
        """Ask first (non-blocking: STOP and the status stay live while the question is shown)."""
        d = self.controller.devices
        if d is None or d.robot is None or self._recover_runner.running or self.recover_box is not None:
            return
        self.recover_box, self.recover_confirm = self.ask(
            QMessageBox.Question, "Unlock the protective stop?",
            "Has the cause of the protective stop been checked, and is the patient safe?", "Unlock",
            self._on_recover_answer)

    def _on_recover_answer(self, confirmed: bool) -> None:
        self.recover_box = None
        d = self.controller.devices
        if not confirmed or d is None or self._recover_runner.running:
            return
        self.state_label.setText("Unlocking the protective stop…")
        self._recover_runner.start(partial(_recover, d.robot))

    @Slot(object)
    def _on_recovered(self, _r) -> None:
        self.state_label.setText("Protective stop unlocked; the robot is ready again.")
        self.controller.message.emit("Protective stop unlocked")

    @Slot(str)
    def _on_recover_failed(self, message: str) -> None:
        self.state_label.setText(f"Could not unlock the protective stop: {message}")
        self.controller.error.emit("Could not unlock the protective stop", message)

    @Slot(str, float)
    def _on_progress(self, stage: str, fraction: float) -> None:
        self.progress.setValue(int(100 * fraction))
        self.state_label.setText(stage.capitalize() + "…")

    @Slot(object)
    def _on_connected(self, devices) -> None:
        self.progress.hide()
        self.controller.set_devices(devices)
        # The examination's session starts here, so its log covers the whole examination.
        try:
            self.controller.ensure_session()
        except Exception as exc:
            self.controller.error.emit("Cannot create the session", str(exc))
        self.controller.message.emit("Devices connected")
        self._refresh()

    @Slot(str)
    def _on_failed(self, message: str) -> None:
        self.progress.hide()
        self.report_failure("Could not connect", message, self.state_label, "Could not connect")
        self._refresh()

    @Slot()
    def _on_cancelled(self) -> None:
        self.progress.hide()
        self.state_label.setText("Connecting cancelled.")
        self._refresh()


def _recover(robot: Robot, ctx) -> None:
    robot.recover_protective_stop()


def _close(devices: DeviceSet, ctx) -> None:
    devices.close()
