"""Device status area: LiDAR health and rate, robot mode and safety mode, TCP pose (live)."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Slot
from PySide6.QtWidgets import QFrame, QGridLayout, QLabel, QSizePolicy, QWidget
from scipy.spatial.transform import Rotation

from echogui.workflow.status import DeviceStatus

OK, WARN, BAD, OFF = "#2f9e44", "#f08c00", "#e03131", "#868e96"
GOOD_SAFETY = {"NORMAL", "REDUCED", "1", "2", "SAFETY_MODE_NORMAL", "SAFETY_MODE_REDUCED"}


def _short(text, n: int = 48) -> str:
    text = str(text)
    return text if len(text) <= n else text[: n - 1] + "…"


def _dot(colour: str) -> str:
    return f"<span style='color:{colour}; font-size:16px'>●</span>"


class StatusArea(QFrame):
    def __init__(self, parent: QWidget | None = None):
        super().__init__(parent)
        self.setFrameShape(QFrame.StyledPanel)
        grid = QGridLayout(self)
        grid.setContentsMargins(8, 4, 8, 4)
        self.lidar = QLabel()
        self.robot = QLabel()
        self.tcp = QLabel()
        for w in (self.lidar, self.robot, self.tcp):
            # a long fault text must never widen the window: it is cut here, whole in the tooltip
            w.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Preferred)
        for i, (name, w) in enumerate((("LiDAR", self.lidar), ("Robot", self.robot), ("TCP", self.tcp))):
            grid.addWidget(QLabel(f"<b>{name}</b>"), 0, 2 * i)
            grid.addWidget(w, 0, 2 * i + 1)
            grid.setColumnStretch(2 * i + 1, 1)
        from echogui.gui.pages.base import ThrottledText

        # the pose changes with every poll while the robot moves; 2 Hz is readable and cheap
        self.tcp_text = ThrottledText(self.tcp, hz=2.0)
        self.last_snapshot: DeviceStatus | None = None
        self.lidar_health: str | None = None  # read once at connect (the status snapshot has counters only)
        self.show_disconnected()

    def show_disconnected(self) -> None:
        if hasattr(self, "tcp_text"):
            self.tcp_text.stop()
        self.lidar.setText(f"{_dot(OFF)} not connected")
        self.robot.setText(f"{_dot(OFF)} not connected")
        self.tcp.setText("—")

    @Slot(object)
    def update_status(self, snap: DeviceStatus) -> None:
        self.last_snapshot = snap
        lidar = snap.lidar
        if lidar is None:
            self.lidar.setText(f"{_dot(OFF)} not connected")
        elif not lidar.connected:
            self.lidar.setText(f"{_dot(BAD)} {_short(lidar.error or 'lost')}")
            self.lidar.setToolTip(lidar.error)
        else:
            health = self.lidar_health or "?"
            colour = OK if health.lower() == "good" else WARN
            rate_s = (f"scanning {lidar.samples_per_s / 1000:.1f} kS/s, {lidar.rpm / 60:.1f} Hz" if lidar.scanning
                      else "idle")
            self.lidar.setText(f"{_dot(colour)} health {health}, {rate_s}")
        robot = snap.robot
        if robot is None:
            self.robot.setText(f"{_dot(OFF)} not connected")
            self.tcp.setText("—")
        elif not robot.connected:
            self.robot.setText(f"{_dot(BAD)} {_short(robot.error or 'lost')}")
            self.robot.setToolTip(robot.error)
        else:
            colour = OK if robot.safety_mode.upper() in GOOD_SAFETY else BAD
            self.robot.setText(f"{_dot(colour)} mode {robot.robot_mode}, safety {robot.safety_mode}")
            if robot.T_B_C is not None:
                p = 1000.0 * robot.T_B_C[:3, 3]
                rv = np.rad2deg(Rotation.from_matrix(robot.T_B_C[:3, :3]).as_rotvec())
                self.tcp_text.set(f"({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm  rotvec ({rv[0]:.1f}, {rv[1]:.1f}, "
                                  f"{rv[2]:.1f})°")
