"""Review & move: the pose in numbers and in 3D; on deliberate confirmation, go to pre-contact."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Signal, Slot
from PySide6.QtWidgets import QHBoxLayout, QMessageBox, QProgressBar, QPushButton

from echogui.drawing.robot import PLAN_VIEW, plan_view
from echogui.gui.pages.base import Page, wrapped_label
from echogui.gui.pages.manual_pick import ManualPick
from echogui.gui.workers import Step
from echogui.workflow.move import move_to_pose, precontact_pose
from echogui.workflow.preview import MotionPreview, preview_move
from echogui.workflow.report import pose_html


class ReviewPage(Page):
    step = "review"
    title = "Review & move"
    help_text = ("Check the pose. Moving goes to the pre-contact pose (stand-off along the normal): up to a "
                 "safe height, across, then in along the normal, every segment checked by the safety "
                 "envelope (with the scanned body as an obstacle) before anything moves; STOP halts it at "
                 "once. Then take over by teleoperation.")
    export_requested = Signal()
    report_requested = Signal()

    def __init__(self, controller, viewport=None, parent=None):
        super().__init__(controller, viewport, parent)
        self.pose_label = wrapped_label("No pose yet.")
        self.pose_label.setWordWrap(True)
        self.layout_.addWidget(self.pose_label)
        row = QHBoxLayout()
        self.move_button = QPushButton("Move to pre-contact pose…")
        self.move_button.setStyleSheet("font-weight: bold;")
        self.export_button = QPushButton("Export session…")
        self.report_button = QPushButton("Export report (PDF)…")
        row.addWidget(self.move_button)
        row.addWidget(self.export_button)
        row.addWidget(self.report_button)
        row.addStretch(1)
        self.layout_.addLayout(row)
        self.progress = QProgressBar()
        self.progress.setRange(0, 100)
        self.progress.hide()  # shown while moving
        self.state_label = wrapped_label()
        self.state_label.setWordWrap(True)
        self.layout_.addWidget(self.progress)
        self.layout_.addWidget(self.state_label)
        self.manual = ManualPick(controller, viewport)
        self.layout_.addWidget(self.manual)
        self.layout_.addStretch(1)
        self.confirm_box: QMessageBox | None = None
        self.preview: MotionPreview | None = None  # the plan shown before the last confirmation
        self._plan_runner = self.runner("plan", finished=self._on_planned, failed=self._on_plan_failed,
                                        done=self._refresh)
        self._runner = self.runner("move",
                                   progress=self._on_progress, finished=self._on_finished, failed=self._on_failed,
                                   cancelled=self._on_cancelled, done=self._refresh)
        self.move_button.clicked.connect(self.ask_move)
        self.export_button.clicked.connect(self.export_requested)
        self.report_button.clicked.connect(self.report_requested)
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
                self.pose_label.setText(pose_html(pose, self.target()))
            except (KeyError, ValueError) as exc:
                self.pose_label.setText(f"The pose cannot be shown: {exc}")
        self.move_button.setEnabled(pose is not None and c.connected and not self.busy)
        self.export_button.setEnabled(c.session is not None)
        self.report_button.setEnabled(c.session is not None)
        if pose is not None and not c.connected:
            self.state_label.setText("Offline: no robot connected, the pose can be viewed and exported.")

    def on_leave(self) -> None:
        self.manual.stop_picking()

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
        """Plan first and show it (the arm's swept envelope, coloured by the gate's verdict), then
        a deliberate confirmation: the default button is Cancel, the target is spelled out."""
        T = self.target()
        c = self.controller
        if T is None or not c.connected or self.busy:
            return
        self.state_label.setText("Planning the path…")
        self._plan_runner.start(Step(preview_move, c.devices, T, surface_points=c.surface_points(),
                                     params=c.settings.acquisition_params()))
        self._refresh()

    @Slot(object)
    def _on_planned(self, preview: MotionPreview) -> None:
        self.preview = preview
        if self.viewport is not None:
            self.viewport.show_motion_plan(preview.paths)
            self.viewport.set_visible("plan", True)
            # the whole plan in view: the arm where it starts and where it ends, and the target
            show, radius = plan_view(preview.paths, self.controller.pose["probe_point_m"])
            self.viewport.focus_on(show, radius_m=radius, direction=PLAN_VIEW)
        if not preview.approved:
            why = "; ".join(preview.reasons) or "no path inside the safety envelope"
            self.state_label.setText("The safety gate refuses the path (red in the 3D view).")
            self.controller.error.emit("Motion refused", why)
            return
        T = self.target()
        q = 1000.0 * T[:3, 3]
        self.state_label.setText(f"Planned: {len(preview.motions)} segments, about {preview.duration_s:.0f} s, "
                                 "approved by the safety gate (green in the 3D view).")
        self.confirm_box, self.confirm_button = self.ask(
            QMessageBox.Warning, "Move the robot?",
            f"The robot will move to the pre-contact pose\nx {q[0]:.1f}  y {q[1]:.1f}  z {q[2]:.1f} mm\n"
            f"at {self.controller.settings.move_speed_mm_s:.0f} mm/s, by the path shown in green "
            f"({len(preview.motions)} segments, about {preview.duration_s:.0f} s).\n\n"
            "Is the patient ready and the path clear? STOP (Esc / Space) halts the robot.", "Move now", self._answered)

    @Slot(str)
    def _on_plan_failed(self, message: str) -> None:
        self.report_failure("Planning failed", message, self.state_label, "Planning failed")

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
        if self.viewport is not None:
            self.viewport.clear_layer("plan")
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
