"""Sweeps: plan the two linear sweeps, show them with the safety verdict, capture, reconstruct."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Slot
from PySide6.QtWidgets import QFileDialog, QHBoxLayout, QProgressBar, QPushButton

from echogui.drawing.robot import PLAN_VIEW, plan_view
from echogui.gui.workers import Step
from echogui.workflow.first_look import FirstLook, look_params, plan_first_look, run_first_look
from echogui.workflow.preview import MotionPreview, preview_sweeps
from echogui.workflow.sweeps import FoundChest, PlannedSweeps, SweepRun, chest_from_session, plan_sweeps, run_sweeps
from echogui.gui.pages.base import Page, ThrottledText, wrapped_label

ENVELOPE_TEXT = ("Sweeps over the bed's chest envelope. Before a first examination, First look… finds this "
                 "patient's chest with one fast high pass along the bed (a 2.6 s pass, plus the move to it).")

class SweepsPage(Page):
    step = "sweeps"
    title = "Sweeps"
    help_text = ("Plan the two linear sweeps over the left chest at the clearance d_safe. Both paths are "
                 "checked by the safety envelope and shown in the 3D view (green: approved, red: refused) "
                 "before anything moves. Abort at any time: what was captured is kept. Before a first "
                 "examination, First look… finds where this patient's chest lies (one fast pass high above the "
                 "bed) and the sweeps cover it; Chest envelope skips it.")

    def __init__(self, controller, viewport=None, parent=None):
        super().__init__(controller, viewport, parent)
        row = QHBoxLayout()
        self.plan_button = QPushButton("Plan sweeps")
        self.start_button = QPushButton("Start sweeps")
        self.abort_button = QPushButton("Abort")
        self.look_button = QPushButton("First look…")
        self.look_button.setToolTip("One fast high pass along the bed finds where this patient's chest lies, and "
                                    "the sweeps cover it (the default sweeps when it finds nothing plausible)")
        self.previous_button = QPushButton("Previous examination…")
        self.previous_button.setToolTip("Sweep only the chest a previous examination of this patient found "
                                        "(shorter sweeps); without one, the bed's chest envelope for any adult")
        self.forget_button = QPushButton("Chest envelope")
        self.forget_button.setToolTip("Skip the first look or the previous examination: the default sweeps over "
                                      "the bed's chest envelope")
        for b in (self.plan_button, self.start_button, self.abort_button, self.look_button, self.previous_button,
                  self.forget_button):
            row.addWidget(b)
        row.addStretch(1)
        self.layout_.addLayout(row)
        self.chest_label = wrapped_label(ENVELOPE_TEXT)
        self.layout_.addWidget(self.chest_label)
        self.previous: FoundChest | None = None  # the chest a previous examination found
        self.looked: FoundChest | None = None  # the chest the first look found (the previous one wins)
        self.look: FirstLook | None = None  # the last first look, found or not
        self.look_plan: tuple[PlannedSweeps, MotionPreview] | None = None
        self.look_box = None  # the confirmation of the first look's motion, while open
        self.verdict = wrapped_label("No plan yet.")
        self.verdict.setWordWrap(True)
        self.layout_.addWidget(self.verdict)
        self.progress = QProgressBar()
        self.progress.setRange(0, 100)
        self.progress.hide()  # shown while sweeping
        self.progress_label = wrapped_label()
        self.points_label = wrapped_label()
        self.layout_.addWidget(self.progress)
        self.layout_.addWidget(self.progress_label)
        self.layout_.addWidget(self.points_label)
        self._points_text = ThrottledText(self.points_label, hz=2.0)
        self.layout_.addStretch(1)
        self.plan = None
        self.preview: MotionPreview | None = None  # what the arm will do, shown before Start
        self._plan_runner = self.runner("plan", finished=self._on_planned, failed=self._on_plan_failed)
        self._sweep_runner = self.runner("sweep",
                                         progress=self._on_progress, data=self._on_points,
                                         finished=self._on_finished, failed=self._on_failed,
                                         cancelled=self._on_cancelled)
        self._look_plan_runner = self.runner("look-plan", finished=self._on_look_planned,
                                             failed=self._on_plan_failed)
        self._look_runner = self.runner("look", progress=self._on_progress, finished=self._on_looked,
                                        failed=self._on_look_failed, cancelled=self._on_cancelled)
        for r in (self._plan_runner, self._sweep_runner, self._look_plan_runner, self._look_runner):
            r.done.connect(self._refresh)
        self.look_button.clicked.connect(self.plan_look)
        self.plan_button.clicked.connect(self.start_plan)
        self.start_button.clicked.connect(self.start_sweeps)
        self.abort_button.clicked.connect(self.abort)
        self.previous_button.clicked.connect(self.choose_previous)
        self.forget_button.clicked.connect(lambda: self.use_previous(None))
        for sig in (controller.devices_changed, controller.calibration_changed, controller.cloud_changed):
            sig.connect(self._refresh)
        controller.session_changed.connect(self._on_session_changed)
        self._refresh()

    @Slot()
    def _on_session_changed(self) -> None:
        # another examination: the previous plan and its messages do not apply to it
        if self.busy:
            return
        self.plan = None
        self.looked = self.look = None  # another patient, perhaps
        if self.previous is None:
            self.chest_label.setText(ENVELOPE_TEXT)
        self.verdict.setText("No plan yet.")
        self.progress.hide()
        self.progress_label.setText("")
        self.points_label.setText("")
        self._refresh()

    @Slot()
    def _refresh(self, *_):
        c = self.controller
        can = c.connected and c.calibration is not None
        busy = self.busy
        self.plan_button.setEnabled(can and not busy)
        approved = self.plan is not None and self.plan.all_approved
        self.start_button.setEnabled(can and approved and not busy)
        self.abort_button.setEnabled(self._sweep_runner.running or self._look_runner.running)
        self.look_button.setEnabled(can and not busy and self.look_box is None)
        self.previous_button.setEnabled(not busy)
        self.forget_button.setEnabled((self.previous is not None or self.looked is not None) and not busy)
        if c.raw_cloud is not None and not busy:
            n = len(c.raw_cloud.points)
            self.points_label.setText(f"Raw cloud: {n:,} points" + ("" if c.sweeps_complete or c.offline
                                                                   else " (sweeps aborted: partial)"))

    def on_enter(self) -> None:
        self._refresh()

    @Slot()
    def choose_previous(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "A previous examination of this patient",
                                                self.controller.settings.sessions_dir)
        if path:
            self.use_previous(path)

    def use_previous(self, path) -> bool:
        """Plan the next sweeps over the chest the examination in `path` found (None: over the
        bed's chest envelope). False, with the reason shown, when that session has none."""
        c = self.controller
        if path is None:
            self.previous = self.looked = None
            self.chest_label.setText("Sweeps over the bed's chest envelope (the default sweeps).")
        else:
            layout = c.devices.layout if c.devices is not None else None
            try:
                from echogui.core.planning import DEFAULT_LAYOUT

                found = chest_from_session(path, layout or DEFAULT_LAYOUT)
            except Exception as exc:  # InputError, ValueError: that session cannot say
                c.error.emit("That examination gives no chest to sweep", str(exc))
                self._refresh()
                return False
            self.previous = found
            self.chest_label.setText(f"Sweeps over the {found.summary()}.")
        self.plan = None  # planned over the other chest
        self.verdict.setText("No plan yet.")
        self._refresh()
        return True

    @Slot()
    def start_plan(self) -> None:
        c = self.controller
        if self.busy or not c.connected or c.calibration is None:
            return
        self.plan = None  # the robot or the calibration may have changed since the last plan
        self.verdict.setText("Planning…")
        o, T_C_L = c.settings.exam_options(), np.asarray(c.calibration.T_C_L)
        devices, chest = c.devices, self.previous or self.looked

        def plan(_ctx):
            planned = plan_sweeps(devices, T_C_L, clearance_m=o.clearance_m, speed_m_s=o.sweep_speed_m_s,
                                  params=o.acquisition, chest=chest)
            # what the arm will do, transfers included, for the 3D view (IK along every motion)
            return planned, preview_sweeps(devices, planned, o.acquisition)

        self._plan_runner.start(plan)
        self._refresh()

    @Slot(object)
    def _on_planned(self, result: tuple[PlannedSweeps, MotionPreview]) -> None:
        plan, preview = result
        self.plan, self.preview = plan, preview
        self.verdict.setText("<br>".join(plan.summary_lines(preview)))
        if self.viewport is not None:
            ends = plan.ends()
            self.viewport.show_paths(ends)
            # the arm's swept envelope over each transfer and sweep, coloured by the gate's verdict
            self.viewport.show_motion_plan(preview.paths)
            # the chest under the paths (where the live points will appear) and the arm over them,
            # from the patient's right, so the arm is seen beyond the chest, not in front of it
            pts = np.vstack([np.vstack([a, b]) for a, b, _ in ends])
            show, radius = plan_view(preview.paths, pts, pts - [0.0, 0.0, 0.15])
            self.viewport.focus_on(show, radius_m=radius, direction=PLAN_VIEW)
        self._refresh()

    # --- the first look ---------------------------------------------------------------------
    @Slot()
    def plan_look(self) -> None:
        """Plan the first look's pass and draw it (the arm's swept envelope, coloured by the
        gate's verdict); approved, ask before it moves."""
        c = self.controller
        if self.busy or not c.connected or c.calibration is None:
            return
        self.verdict.setText("Planning the first look…")
        params, T_C_L, devices = c.settings.acquisition_params(), np.asarray(c.calibration.T_C_L), c.devices

        def plan(_ctx):
            planned = plan_first_look(devices, T_C_L, params)
            return planned, preview_sweeps(devices, planned, look_params(params))

        self._look_plan_runner.start(plan)
        self._refresh()

    @Slot(object)
    def _on_look_planned(self, result: tuple[PlannedSweeps, MotionPreview]) -> None:
        plan, preview = self.look_plan = result
        p = plan.paths[0]
        ok = plan.all_approved and preview.approved
        self.verdict.setText(f"First look: one pass of {1000 * p.length_m:.0f} mm at {1000 * p.speed_m_s:.0f} mm/s, "
                             + (f"about {preview.duration_s:.0f} s with the transfer to it — approved (green)" if ok
                                else "REFUSED: " + "; ".join(preview.reasons or [r for _o, rs in plan.verdicts
                                                                                 for r in rs])))
        if self.viewport is not None:
            self.viewport.show_paths(plan.ends())
            self.viewport.show_motion_plan(preview.paths)
            self.viewport.set_visible("plan", True)
            ends = np.vstack([np.vstack([a, b]) for a, b, _ in plan.ends()])
            show, radius = plan_view(preview.paths, ends, ends - [0.0, 0.0, 0.3])
            self.viewport.focus_on(show, radius_m=radius, direction=PLAN_VIEW)
        if not ok:
            self.controller.error.emit("First look refused", self.verdict.text())
            self._refresh()
            return

        def answered(confirmed: bool) -> None:
            self.look_box = None
            if confirmed:
                self.start_clear_of_the_body("the first look", self._start_look)
            self._refresh()

        from PySide6.QtWidgets import QMessageBox

        self.look_box, self.look_confirm_button = self.ask(
            QMessageBox.Warning, "Make the first look?",
            f"The robot will make one pass {1000 * p.length_m:.0f} mm long along the bed, high above the patient, at "
            f"{1000 * p.speed_m_s:.0f} mm/s (about {preview.duration_s:.0f} s with the transfer to it), by the path "
            "shown in green.\n\nIs the path clear? STOP (Esc / Space) halts the robot.", "Start the first look",
            answered)
        self._refresh()

    def _start_look(self, retreat: bool) -> None:
        c = self.controller
        if self.busy or self.look_plan is None:
            return
        try:
            session = c.ensure_session()
        except Exception as exc:
            c.error.emit("Cannot start the first look", str(exc))
            return
        self.progress.setValue(0)
        self.progress.show()
        self._look_runner.start(Step(run_first_look, c.devices, session, self.look_plan[0],
                                     np.asarray(c.calibration.T_C_L), params=c.settings.acquisition_params(),
                                     retreat=retreat, surface_points=c.surface_points(), stop=c.new_stop_event()))
        self._refresh()

    @Slot(object)
    def _on_looked(self, look: FirstLook) -> None:
        """What the first look found, shown; the sweeps planned over it (or the default ones)."""
        self.progress.hide()
        self.look, self.looked = look, look.chest
        self.chest_label.setText(f"{look.message} The first look took {look.robot_s:.1f} s of robot time."
                                 + (" A previous examination is chosen: its chest is used." if self.previous
                                    else ""))
        self.progress_label.setText("")
        if self.viewport is not None and len(look.points_B):
            self.viewport.set_points("first_look", look.points_B, point_size=2)
        if not look.found:
            self.controller.message.emit("First look: nothing plausible found, the default sweeps")
        self.plan = None
        self._refresh()
        self.start_plan()

    @Slot(str)
    def _on_look_failed(self, message: str) -> None:
        self.progress.hide()
        self.report_failure("First look failed", message, self.progress_label, "First look failed")

    @Slot(str)
    def _on_plan_failed(self, message: str) -> None:
        self.plan = None
        self.verdict.setText(f"Planning failed: {message}")
        self.controller.error.emit("Sweep planning failed", message)

    @Slot()
    def start_sweeps(self) -> None:
        if self.busy or self.plan is None or self.retreat_box is not None:
            return
        self.start_clear_of_the_body("the sweeps", self._start_sweeps)

    def _start_sweeps(self, retreat: bool) -> None:
        c = self.controller
        if self.busy or self.plan is None:
            return
        try:
            session = c.ensure_session()
        except Exception as exc:
            c.error.emit("Cannot start the sweeps", str(exc))
            return
        c.set_failed("sweeps", None)
        if self.viewport is not None:
            self.viewport.clear_live_points()
        self.progress.setValue(0)
        self.progress.show()
        self._sweep_runner.start(Step(run_sweeps, c.devices, session, self.plan.paths,
                                      np.asarray(c.calibration.T_C_L), params=c.settings.acquisition_params(),
                                      retreat=retreat, surface_points=c.surface_points(), chest=self.plan.chest,
                                      preview=self.preview, stop=c.new_stop_event(), live_data="on_points"))
        self._refresh()

    @Slot()
    def abort(self) -> None:
        # The acquisition stops the robot and returns what it has (complete=False).
        self.controller.stop_event.set()
        self.progress_label.setText("Aborting… keeping what was captured")

    def on_stop(self) -> None:
        # STOP keeps the partial capture too: only the stop flag, the task finishes by itself.
        self.controller.stop_event.set()
        self._plan_runner.cancel()
        self._look_plan_runner.cancel()

    @Slot(str, float)
    def _on_progress(self, stage: str, fraction: float) -> None:
        self.progress.setValue(int(round(100 * fraction)))
        self.progress_label.setText(stage)

    @Slot(object)
    def _on_points(self, points) -> None:
        if self.viewport is not None:
            self.viewport.append_live_points(points)
            self._points_text.set(f"Live: {self.viewport.live_point_count:,} points")

    def shutdown(self) -> None:
        super().shutdown()
        self._points_text.stop()

    @Slot(object)
    def _on_finished(self, run: SweepRun) -> None:
        self._points_text.stop()
        c = self.controller
        c.set_sweeps(run.sweeps, run.complete)
        c.set_raw_cloud(run.cloud)
        self.progress_label.setText(run.outcome_text())
        if run.fault is not None:
            c.set_failed("sweeps", run.fault)
            c.error.emit("Sweeps stopped early", f"{run.fault}. The {run.n_points:,} points "
                         "captured so far are kept; fix the cause and repeat the sweeps.")
        elif not run.complete:
            c.message.emit("Sweeps stopped: the partial capture was kept")
        self._refresh()

    @Slot(str)
    def _on_failed(self, message: str) -> None:
        self.progress.hide()
        self.report_failure("Sweeps failed", message, self.progress_label, "Sweeps failed")

    @Slot()
    def _on_cancelled(self) -> None:
        self.progress_label.setText("Sweeps cancelled.")
