"""Review & move: the pose in numbers and in 3D; on deliberate confirmation, go to pre-contact."""

from __future__ import annotations


import numpy as np
from PySide6.QtCore import Signal, Slot
from PySide6.QtWidgets import QHBoxLayout, QMessageBox, QProgressBar, QPushButton
from scipy.spatial.transform import Rotation

from echogui.gui.pages.base import Page, wrapped_label
from echogui.gui.pages.estimate import method_text
from echogui.gui.workers import Step
from echogui.workflow.move import move_to_pose, precontact_pose


def pose_text(pose: dict, T_pre: np.ndarray | None) -> str:
    p = 1000.0 * np.asarray(pose["probe_point_m"], float)
    n = np.asarray(pose["probe_normal"], float)
    T = np.asarray(pose["probe_pose"], float)
    rv = np.rad2deg(Rotation.from_matrix(T[:3, :3]).as_rotvec())
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
    tilt = np.rad2deg(np.arccos(np.clip(n[2] / (np.linalg.norm(n) or 1), -1, 1)))
    rows = [
        ("p_S (probe point)", f"x {p[0]:.1f}  y {p[1]:.1f}  z {p[2]:.1f} mm"),
        ("n_S (outward normal)", f"({n[0]:.3f}, {n[1]:.3f}, {n[2]:.3f}) — {tilt:.1f}° from +z_B"),
        ("probe orientation", f"rotvec ({rv[0]:.1f}, {rv[1]:.1f}, {rv[2]:.1f})°; roll/pitch/yaw "
                              f"({rpy[0]:.1f}, {rpy[1]:.1f}, {rpy[2]:.1f})°"),
    ]
    if T_pre is not None:
        q = 1000.0 * T_pre[:3, 3]
        rows.append(("pre-contact TCP", f"x {q[0]:.1f}  y {q[1]:.1f}  z {q[2]:.1f} mm"))
    how = method_text(pose)
    if how:
        rows.append(("method", how.removeprefix("Method ")))
    rows.append(("template / scale / fitness",
                 f"{pose.get('template')} / {_fmt(pose.get('scale'), 2)} / {_fmt(pose.get('fitness'), 3)}"
                 + ("" if pose.get("converged", True) else " — <span style='color:#e03131'>NOT converged</span>")))
    return "<table>" + "".join(f"<tr><td><b>{k}</b>&nbsp;&nbsp;</td><td>{v}</td></tr>" for k, v in rows) + "</table>"


def _fmt(v, digits: int) -> str:
    try:
        return f"{float(v):.{digits}f}"
    except (TypeError, ValueError):
        return "?"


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
        self._runner = self.runner("move")
        self._runner.progress.connect(self._on_progress)
        self._runner.finished.connect(self._on_finished)
        self._runner.failed.connect(self._on_failed)
        self._runner.cancelled.connect(self._on_cancelled)
        self._runner.done.connect(self._refresh)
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
        box = QMessageBox(QMessageBox.Warning, "Move the robot?",
                          "The robot will move to the pre-contact pose\n"
                          f"x {q[0]:.1f}  y {q[1]:.1f}  z {q[2]:.1f} mm\n"
                          f"at {self.controller.settings.move_speed_mm_s:.0f} mm/s.\n\n"
                          "Is the patient ready and the path clear? STOP (Esc / Space) halts the robot.",
                          QMessageBox.Cancel, self)
        self.confirm_button = box.addButton("Move now", QMessageBox.AcceptRole)
        box.setDefaultButton(QMessageBox.Cancel)
        box.finished.connect(self._on_confirm_finished)
        self.confirm_box = box
        box.open()  # window-modal but not blocking: the event loop (and STOP) keep running

    @Slot(int)
    def _on_confirm_finished(self, _code: int) -> None:
        box, self.confirm_box = self.confirm_box, None
        if box is None:
            return
        confirmed = box.clickedButton() is self.confirm_button
        box.deleteLater()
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
        self.state_label.setText(f"Motion refused or failed: {message}")
        self.controller.set_failed("review", message)
        self.controller.error.emit("Motion failed", message)

    @Slot()
    def _on_cancelled(self) -> None:
        self.state_label.setText("Motion cancelled.")
