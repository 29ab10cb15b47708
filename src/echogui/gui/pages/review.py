"""Review & move: the pose in numbers and in 3D; on deliberate confirmation, go to pre-contact."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Signal, Slot
from PySide6.QtWidgets import QHBoxLayout, QMessageBox, QProgressBar, QPushButton

from echogui.gui.pages.base import Page, wrapped_label
from echogui.gui.workers import Step
from echogui.workflow.move import move_to_pose, precontact_pose
from echogui.workflow.report import pose_rows


def pose_text(pose: dict, T_pre: np.ndarray | None) -> str:
    rows = pose_rows(pose, T_pre)
    if not pose.get("converged", True):
        rows[-1] = (rows[-1][0], rows[-1][1] + " — <span style='color:#e03131'>NOT converged</span>")
    return "<table>" + "".join(f"<tr><td><b>{k}</b>&nbsp;&nbsp;</td><td>{v}</td></tr>" for k, v in rows) + "</table>"


class ReviewPage(Page):
    step = "review"
    title = "Review & move"
    help_text = ("Check the pose. Moving goes to the pre-contact pose (stand-off along the normal): up to a "
                 "safe height, across, then in along the normal, every segment checked by the safety "
                 "envelope (with the scanned body as an obstacle) before anything moves; STOP halts it at "
                 "once. Then take over by teleoperation.")
    export_requested = Signal()

    def __init__(self, controller, viewport=None, parent=None):
        super().__init__(controller, viewport, parent)
        self.pose_label = wrapped_label("No pose yet.")
        self.pose_label.setWordWrap(True)
        self.layout_.addWidget(self.pose_label)
        row = QHBoxLayout()
        self.move_button = QPushButton("Move to pre-contact pose…")
        self.move_button.setStyleSheet("font-weight: bold;")
        self.export_button = QPushButton("Export session…")
        row.addWidget(self.move_button)
        row.addWidget(self.export_button)
        row.addStretch(1)
        self.layout_.addLayout(row)
        self.progress = QProgressBar()
        self.progress.setRange(0, 100)
        self.progress.hide()  # shown while moving
        self.state_label = wrapped_label()
        self.state_label.setWordWrap(True)
        self.layout_.addWidget(self.progress)
        self.layout_.addWidget(self.state_label)
        self.layout_.addStretch(1)
        self.confirm_box: QMessageBox | None = None
        self._runner = self.runner("move",
                                   progress=self._on_progress, finished=self._on_finished, failed=self._on_failed,
                                   cancelled=self._on_cancelled, done=self._refresh)
        self.move_button.clicked.connect(self.ask_move)
        self.export_button.clicked.connect(self.export_requested)
        for sig in (controller.pose_changed, controller.devices_changed):
            sig.connect(self._refresh)
        self._refresh()

    def target(self) -> np.ndarray | None:
        pose = self.controller.pose
        if pose is None:
            return None
        return precontact_pose(pose, self.controller.settings.standoff_mm / 1000.0)

    @Slot()
    def _refresh(self, *_):
        c = self.controller
        pose = c.pose
        if pose is None:
            self.pose_label.setText("No pose yet.")
        else:
            try:
                self.pose_label.setText(pose_text(pose, self.target()))
            except (KeyError, ValueError) as exc:
                self.pose_label.setText(f"The pose cannot be shown: {exc}")
        self.move_button.setEnabled(pose is not None and c.connected and not self.busy)
        self.export_button.setEnabled(c.session is not None)
        if pose is not None and not c.connected:
            self.state_label.setText("Offline: no robot connected, the pose can be viewed and exported.")

    def on_enter(self) -> None:
        self._refresh()
        pose, v = self.controller.pose, self.viewport
        if pose is not None and v is not None:
            T = self.target()
            v.show_probe_pose(pose["probe_point_m"], pose["probe_normal"], pose.get("probe_pose"),
                              None if T is None else T[:3, 3])
            v.set_visible("probe", True)
            v.focus_on(np.asarray(pose["probe_point_m"], float)[None], radius_m=0.35)

    @Slot()
    def ask_move(self) -> None:
        """A deliberate confirmation: the default button is Cancel, the target is spelled out."""
        T = self.target()
        if T is None or not self.controller.connected or self.busy:
            return
        q = 1000.0 * T[:3, 3]
        self.confirm_box, self.confirm_button = self.ask(
            QMessageBox.Warning, "Move the robot?",
            f"The robot will move to the pre-contact pose\nx {q[0]:.1f}  y {q[1]:.1f}  z {q[2]:.1f} mm\n"
            f"at {self.controller.settings.move_speed_mm_s:.0f} mm/s.\n\n"
            "Is the patient ready and the path clear? STOP (Esc / Space) halts the robot.", "Move now", self._answered)

    def _answered(self, confirmed: bool) -> None:
        self.confirm_box = None
        if confirmed:
            self.start_move()

    def start_move(self) -> None:
        c = self.controller
        T = self.target()
        if T is None or not c.connected or self.busy:
            return
        c.set_failed("review", None)
        self.progress.setValue(0)
        self.progress.show()
        self.state_label.setText("Moving to the pre-contact pose…")
        self._runner.start(Step(move_to_pose, c.devices, T, speed_m_s=c.settings.move_speed_mm_s / 1000.0,
                                surface_points=c.surface_points(), params=c.settings.acquisition_params(),
                                stop=c.new_stop_event()))
        self._refresh()

    @Slot(str, float)
    def _on_progress(self, stage: str, fraction: float) -> None:
        self.progress.setValue(int(round(100 * fraction)))

    @Slot(object)
    def _on_finished(self, arrived) -> None:
        if arrived:
            self.state_label.setText("At the pre-contact pose. Take over by teleoperation.")
            self.controller.set_moved(True)
            self.controller.message.emit("At the pre-contact pose")
        else:
            self.state_label.setText("Stopped before reaching the pre-contact pose.")

    @Slot(str)
    def _on_failed(self, message: str) -> None:
        self.report_failure("Motion failed", message, self.state_label, "Motion refused or failed")

    @Slot()
    def _on_cancelled(self) -> None:
        self.state_label.setText("Motion cancelled.")
