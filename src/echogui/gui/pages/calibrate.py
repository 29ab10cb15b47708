"""Calibrate: guided board placement, the fast pose sequence, the report (paper Fig. 4), accept;
or the quick check of the last calibration, reused when it passes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PySide6.QtCore import Slot
from PySide6.QtWidgets import QCheckBox, QComboBox, QHBoxLayout, QLabel, QProgressBar, QPushButton

from echogui.core.calibration import CalibrationResult, DiversityReport, load_calibration
from echogui.core.planning import DEFAULT_LAYOUT
from echogui.gui.workers import Step
from echogui.drawing.robot import PLAN_VIEW, plan_view
from echogui.workflow.calibrate import (CalibrationRun, CheckRun, board_points_B, calibrate, check_stored,
                                       preview_calibration, set_aside_points_B)
from echogui.workflow.report import calibration_age_text, calibration_report_lines, stored_rms_text
from echogui.gui.pages.base import Page, wrapped_label
from echogui.gui.plots import CalibrationPlots

class CalibratePage(Page):
    step = "calibrate"
    title = "Calibrate"
    help_text = ("1. The calibration board lies on its side table. "
                 "2. Check the last calibration: the robot visits 4 poses over the board (about 5 s); "
                 "when the lines still lie where it says, it is reused. "
                 "3. Otherwise run a calibration: the robot visits the poses that tell the most per second "
                 "(each checked by the safety envelope) and stops when the uncertainty meets its target. "
                 "Read the report and accept it.")

    def __init__(self, controller, viewport=None, parent=None):
        super().__init__(controller, viewport, parent)
        self.board_placed = QCheckBox("The calibration board is on its side table, nothing on it or around it")
        self.layout_.addWidget(self.board_placed)
        row = QHBoxLayout()
        self.check_button = QPushButton("Check && reuse last calibration")
        self.run_button = QPushButton("Run calibration")
        self.cancel_button = QPushButton("Cancel")
        self.accept_button = QPushButton("Accept && save")
        self.reuse_button = QPushButton("Use last unchecked")
        self.reuse_button.setToolTip("Reuse the last calibration without checking it (e.g. offline)")
        for b in (self.check_button, self.run_button, self.cancel_button, self.accept_button, self.reuse_button):
            row.addWidget(b)
        row.addStretch(1)
        self.layout_.addLayout(row)
        self.last_label = wrapped_label()
        self.layout_.addWidget(self.last_label)
        # the tours before they run: the arm's swept envelope in the 3D view, coloured by the gate
        tour_row = QHBoxLayout()
        tour_row.addWidget(QLabel("3D view shows:"))
        self.tour_choice = QComboBox()
        self.tour_choice.addItems(["the calibration tour", "the quick check's tour"])
        self.tour_choice.setToolTip("Which planned tour the 3D view draws (green: approved by the safety gate)")
        tour_row.addWidget(self.tour_choice)
        tour_row.addStretch(1)
        self.layout_.addLayout(tour_row)
        self.tour_label = wrapped_label("Tours not planned yet (connect first).")
        self.layout_.addWidget(self.tour_label)
        self.tours: dict = {}  # "calibration" / "check" -> workflow.preview.MotionPreview
        self.check_label = wrapped_label()  # the quick check's verdict
        self.layout_.addWidget(self.check_label)
        self.progress = QProgressBar()
        self.progress.setRange(0, 100)
        self.progress.setFormat("%p%")
        self.progress.hide()  # shown while calibrating
        self.progress_label = wrapped_label()
        self.layout_.addWidget(self.progress)
        self.layout_.addWidget(self.progress_label)
        self.plots = CalibrationPlots(self)
        self.layout_.addWidget(self.plots, 1)
        self.report = wrapped_label()
        self.report.setWordWrap(True)
        self.report.setTextFormat(self.report.textFormat().RichText)
        self.layout_.addWidget(self.report)
        self.pending = None  # a computed but not yet accepted result
        self.pending_board_points = None
        self.pending_set_aside = None
        self._runner = self.runner("calibrate",
                                   progress=self._on_progress, finished=self._on_finished, failed=self._on_failed,
                                   cancelled=self._on_cancelled)
        self._check_runner = self.runner("check", progress=self._on_progress, finished=self._on_checked,
                                         failed=self._on_check_failed, cancelled=self._on_cancelled)
        self._tour_runner = self.runner("tours", finished=self._on_tours, failed=self._on_tours_failed)
        self.tour_choice.currentIndexChanged.connect(lambda _i: self.show_tour())
        self.tour_choice.activated.connect(lambda _i: setattr(self, "_chosen", True))
        self._deferred = None  # a start asked for while the tours were being planned: after them
        for r in (self._runner, self._check_runner):
            r.done.connect(self.plan_tours)  # the robot moved: the tours from where it is now
        controller.devices_changed.connect(self.plan_tours)
        self.last_check = None  # the quick check's verdict (core.calibration_check.CalibrationCheck)
        self.check_button.clicked.connect(self.start_check)
        self.run_button.clicked.connect(self.start)
        self.cancel_button.clicked.connect(self.cancel)
        self.accept_button.clicked.connect(self.accept)
        self.reuse_button.clicked.connect(self.reuse_last)
        self.board_placed.toggled.connect(self._refresh)
        for sig in (controller.devices_changed, controller.calibration_changed, controller.session_changed):
            sig.connect(self._refresh)
        controller.calibration_changed.connect(self._show_current)
        self._refresh()

    @Slot()
    def _refresh(self, *_):
        c = self.controller
        busy = self.busy
        self.run_button.setEnabled(c.connected and self.board_placed.isChecked() and not busy)
        self.cancel_button.setEnabled(busy)
        self.accept_button.setEnabled(self.pending is not None and not busy)
        last = c.settings.last_calibration
        ok_last = bool(last) and Path(last).is_file()
        self.reuse_button.setEnabled(ok_last and not busy)
        self.check_button.setEnabled(ok_last and c.connected and self.board_placed.isChecked() and not busy)
        if ok_last:
            self.last_label.setText(f"Last valid calibration: {last} ({calibration_age_text(last)}, "
                                    f"{stored_rms_text(last)})")
        else:
            self.last_label.setText("No previous calibration to reuse.")
        if c.calibration is not None and self.pending is None:
            self.progress_label.setText(f"Calibration in use: {c.calibration_source}")

    def on_enter(self) -> None:
        self._refresh()
        self._show_current()
        if self.viewport is not None:
            # the board and the robot above it, not the whole work cell
            d = self.controller.devices
            c = (d.layout if d is not None else DEFAULT_LAYOUT).board_T_B[:3, 3]
            self.viewport.focus_on(np.vstack([c, c + [0.0, 0.0, 0.35]]), radius_m=0.55)
        self.plan_tours()

    # --- the tours before they run ---------------------------------------------------------
    def _stored_for_check(self) -> CalibrationResult | None:
        last = self.controller.settings.last_calibration
        if not last or not Path(last).is_file():
            return None
        try:
            return load_calibration(last)
        except Exception:  # said when the operator asks for the check
            return None

    @property
    def busy(self) -> bool:
        # planning the tours does not hold the buttons: a start waits for the drawing instead
        return any(r.running for r in self._runners if r is not self._tour_runner)

    def _after_tours(self, start) -> bool:
        """True (and `start` called once the tours are drawn) while they are being planned."""
        if self._tour_runner.running:
            self._deferred = start
            self.progress_label.setText("Drawing the planned tour first…")
            return True
        return False

    def _run_deferred(self) -> None:
        start, self._deferred = self._deferred, None
        if start is not None:
            start()

    @Slot()
    def plan_tours(self, *_) -> None:
        """Plan the calibration's tour and (with a stored calibration) the quick check's from
        where the robot is, in a worker, and draw the chosen one before anything moves."""
        c = self.controller
        if not c.connected or self.busy:
            return
        devices, params, surface = c.devices, c.settings.acquisition_params(), c.surface_points()
        stored = self._stored_for_check()
        self.tour_label.setText("Planning the tours…")

        def plan(_ctx):
            tours = {"calibration": preview_calibration(devices, params=params, surface_points=surface)}
            if stored is not None:
                tours["check"] = preview_calibration(devices, stored=stored, params=params, surface_points=surface)
            return tours

        self._tour_runner.start(plan)

    @Slot(object)
    def _on_tours(self, tours: dict) -> None:
        self.tours = tours
        lines = [tours["calibration"].summary("Calibration tour")]
        if "check" in tours:
            lines.append(tours["check"].summary("Quick check's tour"))
            if self.controller.calibration is None and self.tour_choice.currentIndex() == 0 and not self._chosen:
                self.tour_choice.setCurrentIndex(1)  # the check is what the operator does first
        self.tour_label.setText("<br>".join(lines))
        self.show_tour()
        self._refresh()
        self._run_deferred()

    _chosen = False  # the operator picked which tour to see: keep it

    def show_tour(self) -> None:
        key = "check" if self.tour_choice.currentIndex() == 1 else "calibration"
        preview = self.tours.get(key)
        if self.viewport is None or preview is None:
            return
        # lines only: the tour's many overlapping surfaces halved the frame rate of the arm
        self.viewport.show_motion_plan(preview.paths, surfaces=False)
        self.viewport.set_visible("plan", True)
        if preview.paths:
            show, radius = plan_view(preview.paths)
            self.viewport.focus_on(show, radius_m=radius, direction=PLAN_VIEW)

    @Slot(str)
    def _on_tours_failed(self, message: str) -> None:
        self.tours = {}
        self.tour_label.setText(f"The tours could not be planned: {message}")
        self._run_deferred()  # the capture plans its tour again and refuses it, with nothing moved

    @Slot()
    def _show_current(self) -> None:
        result = self.pending or self.controller.calibration
        if result is None:
            self.plots.clear()
            self.report.setText("")
            return
        self.show_report(result)
        if self.viewport is not None:
            if self.pending_board_points is not None:
                self.viewport.set_points("calibration_lines", self.pending_board_points, point_size=2)
                self._show_set_aside(self.pending_set_aside)
            elif self.controller.calibration_capture is not None:
                cap = self.controller.calibration_capture
                pts = board_points_B(cap, result.T_C_L, used=result.residual_sample)
                self.viewport.set_points("calibration_lines", pts, point_size=2)
                self._show_set_aside(set_aside_points_B(cap, result))

    def _show_set_aside(self, points) -> None:
        """The returns the fit set aside as not the board, in grey beside the board's lines."""
        if points is None or len(points) == 0:
            self.viewport.clear_layer("calibration_set_aside")
        else:
            self.viewport.set_points("calibration_set_aside", points, point_size=2)

    def show_report(self, result: CalibrationResult, diversity: DiversityReport | None = None) -> None:
        self.plots.show_result(result.per_pose_rms_m, result.residuals_m, result.overall_rms_m, result.outlier_poses)
        self.report.setText("<br>".join(calibration_report_lines(result, diversity)))

    @Slot()
    def start(self) -> None:
        c = self.controller
        if not c.connected or self.busy or self.retreat_box is not None or self._after_tours(self.start):
            return
        self.start_clear_of_the_body("the calibration", self._start)

    def _session_for(self, what: str):
        """The session a capture goes into, the page reset for it; None (said) if there is none."""
        c = self.controller
        if not c.connected or self.busy:
            return None
        try:
            session = c.ensure_session()
        except Exception as exc:
            c.error.emit(f"Cannot start {what}", str(exc))
            return None
        c.set_failed("calibrate", None)
        self.pending = None
        self.progress.setValue(0)
        self.progress.show()
        return session

    def _motion_args(self, retreat: bool) -> dict:
        c = self.controller
        return dict(params=c.settings.acquisition_params(), T_B_C_now=None if retreat else c.last_tcp,
                    retreat=retreat, surface_points=c.surface_points(), stop=c.new_stop_event())

    def _start(self, retreat: bool) -> None:
        session = self._session_for("calibration")
        if session is None:
            return
        self.plots.clear()
        self.report.setText("")
        self.tour_choice.setCurrentIndex(0)  # the tour about to run, in view
        # the tour drawn is the tour run (not planned again, when the robot has not moved since)
        self._runner.start(Step(calibrate, self.controller.devices, session, preview=self.tours.get("calibration"),
                                **self._motion_args(retreat)))
        self._refresh()

    @Slot()
    def cancel(self) -> None:
        self.controller.stop_event.set()
        self._runner.cancel()
        self._check_runner.cancel()

    @Slot(str, float)
    def _on_progress(self, stage: str, fraction: float) -> None:
        self.progress.setValue(int(round(100 * fraction)))
        self.progress_label.setText(stage)

    @Slot(object)
    def _on_finished(self, run: CalibrationRun) -> None:
        self.pending = run.result
        self.pending_board_points = run.board_points_B
        self.pending_set_aside = run.set_aside_points_B
        self.controller.set_calibration_capture(run.capture)
        self.progress_label.setText(f"Calibration computed from {run.poses_recorded} poses"
                                    + (f" (σ target met; {run.poses_planned} planned)"
                                       if run.poses_recorded < run.poses_planned else "")
                                    + ": check the report, then accept.")
        self.show_report(run.result, run.diversity)
        if self.viewport is not None and run.board_points_B is not None:
            self.viewport.set_points("calibration_lines", run.board_points_B, point_size=2)
            self._show_set_aside(run.set_aside_points_B)
        self._refresh()

    @Slot(str)
    def _on_failed(self, message: str) -> None:
        self.progress.hide()
        self.report_failure("Calibration failed", message, self.progress_label, "Calibration failed")
        self._refresh()

    @Slot()
    def _on_cancelled(self) -> None:
        self.progress.hide()
        self.progress_label.setText("Calibration cancelled; nothing was computed.")
        self._refresh()

    @Slot()
    def accept(self) -> None:
        if self.pending is None:
            return
        result, self.pending = self.pending, None
        self.controller.set_calibration(result, "this session")
        self.controller.message.emit("Calibration accepted and saved")
        self._refresh()

    @Slot()
    def start_check(self) -> None:
        c = self.controller
        if not c.connected or self.busy or self.retreat_box is not None or self._after_tours(self.start_check):
            return
        try:
            self._stored = load_calibration(c.settings.last_calibration)
        except Exception as exc:
            c.error.emit("Cannot check the last calibration", str(exc))
            return
        self.start_clear_of_the_body("the calibration check", self._start_check)

    def _start_check(self, retreat: bool) -> None:
        session = self._session_for("the calibration check")
        if session is None:
            return
        self.check_label.setText("")
        self.tour_choice.setCurrentIndex(1)
        self._check_runner.start(Step(check_stored, self.controller.devices, session, self._stored,
                                      preview=self.tours.get("check"), **self._motion_args(retreat)))
        self._refresh()

    @Slot(object)
    def _on_checked(self, run: CheckRun) -> None:
        self.progress.hide()
        self.last_check = run.check
        stored, path = self._stored, self.controller.settings.last_calibration
        age = calibration_age_text(path)
        if run.check.passed:
            self.controller.set_calibration(stored, f"reused {path} ({age}), checked", save=False)
            if self.controller.session is not None and not self.controller.offline:
                self.controller.save("calibration", lambda s: s.save_calibration(stored))
            self.check_label.setText(
                f"<b>Quick check passed</b>: reusing the last calibration ({age}, residual "
                f"{1000 * stored.overall_rms_m:.2f} mm RMS); its board lines sit at most "
                f"{1000 * run.check.offset_m:.2f} mm off the stored plane (limit "
                f"{1000 * run.check.params['max_offset_m']:.2f} mm).")
            self.controller.message.emit("Calibration checked and reused")
        else:
            c = self.controller
            if c.calibration is not None and np.allclose(c.calibration.T_C_L, stored.T_C_L):
                c.set_calibration(None, "the last calibration failed its check", save=False)
            self.check_label.setText(f"<b>Quick check failed</b>: {run.check.reason}. Run a full calibration.")
            self.progress_label.setText("")  # not the check's last progress stage
            c.error.emit("The last calibration no longer fits", run.check.reason)
        if self.viewport is not None:
            self.viewport.set_points("calibration_lines", run.board_points_B, point_size=2)
        self._refresh()

    @Slot(str)
    def _on_check_failed(self, message: str) -> None:
        self.progress.hide()
        self.report_failure("Calibration check failed", message, self.progress_label, "Calibration check failed")
        self._refresh()

    @Slot()
    def reuse_last(self) -> None:
        path = self.controller.settings.last_calibration
        try:
            result = load_calibration(path)
        except Exception as exc:
            self.controller.error.emit("Cannot reuse the last calibration", str(exc))
            return
        self.pending = None
        self.progress.hide()
        self.controller.set_calibration(result, f"reused {path}", save=False)
        # Save a copy into this session (if one is live) so the session is complete on its own.
        if self.controller.session is not None and not self.controller.offline:
            self.controller.save("calibration", lambda s: s.save_calibration(result))
        self.controller.message.emit("Reusing the last calibration")
        self._refresh()

