"""Device status area: LiDAR health and rate, robot mode and safety mode, TCP pose (live)."""

from __future__ import annotations

from PySide6.QtCore import Slot
from PySide6.QtWidgets import QFrame, QGridLayout, QLabel, QSizePolicy, QWidget

from echogui.workflow.status import DeviceStatus, StatusLine, lidar_line, robot_line, tcp_text

OK, WARN, BAD, OFF = "#2f9e44", "#f08c00", "#e03131", "#868e96"
COLOURS = {"ok": OK, "warn": WARN, "bad": BAD, "off": OFF}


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
        _show(self.lidar, lidar_line(snap.lidar, self.lidar_health))
        _show(self.robot, robot_line(snap.robot))
        robot = snap.robot
        if robot is None:
            self.tcp.setText("—")
        elif robot.connected and robot.T_B_C is not None:
            self.tcp_text.set(tcp_text(robot.T_B_C))


def _show(label: QLabel, line: StatusLine) -> None:
    label.setText(f"{_dot(COLOURS[line.level])} {line.text}")
    if line.tooltip is not None:
        label.setToolTip(line.tooltip)
