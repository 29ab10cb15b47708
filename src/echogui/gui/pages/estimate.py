"""Estimate: preprocessing → template registration → p_S and n_S, in a worker, stage by stage."""

from __future__ import annotations

from functools import partial

import numpy as np
from PySide6.QtCore import Slot
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QFormLayout,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QProgressBar,
    QPushButton,
)

from echogui.gui.pages.base import Page, wrapped_label
from echogui.gui.pages.manual_pick import ManualPick
from echogui.gui.workers import Step
from echogui.workflow.estimate import estimate_params, run_estimate
from echogui.workflow.estimator_service import estimate_with
from echogui.workflow.manual import is_manual
from echogui.workflow.report import method_text, number, surface_text, uncertainty_text

AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
LAYERS = (("raw", "raw cloud"), ("preprocessed", "denoised surface"), ("aligned_template", "aligned template"),
          ("shape_model", "fitted shape model"), ("probe", "p_S, normal and probe frame"))


class EstimatePage(Page):
    step = "estimate"
    title = "Estimate"
    help_text = ("Preprocess the raw cloud (voxel, bed, outlier removal, clustering, then the returns moved "
                 "onto the chest's Poisson surface), fit the chest shape model to the trunk, take p_S with "
                 "its normal and the predicted error of p_S (converged only when it is small). Runs in "
                 "the background; each stage can be shown in the 3D view.")

    def __init__(self, controller, viewport=None, parent=None):
        super().__init__(controller, viewport, parent)
        form = QFormLayout()
        self.template = QComboBox()
        self.template.addItems(["auto", "male", "female"])
        self.head_axis = QComboBox()
        self.head_axis.addItems(AXES)
        self.head_axis.setCurrentText("+y")
        self.anterior_axis = QComboBox()
        self.anterior_axis.addItems(AXES)
        self.anterior_axis.setCurrentText("+z")
        form.addRow("Template", self.template)
        form.addRow("Head axis", self.head_axis)
        form.addRow("Anterior axis", self.anterior_axis)
        self.layout_.addLayout(form)
        row = QHBoxLayout()
        self.run_button = QPushButton("Run estimate")
        self.cancel_button = QPushButton("Cancel")
        row.addWidget(self.run_button)
        row.addWidget(self.cancel_button)
        row.addStretch(1)
        self.layout_.addLayout(row)
        self.progress = QProgressBar()
        self.progress.setRange(0, 100)
        self.stage_label = wrapped_label()
        self.layout_.addWidget(self.progress)
        self.layout_.addWidget(self.stage_label)
        self.stages_box = QGroupBox("Stages")
        self.stages_grid = QGridLayout(self.stages_box)
        self.layout_.addWidget(self.stages_box)
        self.results = wrapped_label()
        self.results.setWordWrap(True)
        self.layout_.addWidget(self.results)
        box = QGroupBox("Show in 3D")
        lay = QHBoxLayout(box)
        self.toggles: dict[str, QCheckBox] = {}
        for key, label in LAYERS:
            cb = QCheckBox(label)
            cb.setChecked(True)
            cb.toggled.connect(partial(self._toggle, key))
            lay.addWidget(cb)
            self.toggles[key] = cb
        self.layout_.addWidget(box)
        self.manual = ManualPick(controller, viewport)
        self.layout_.addWidget(self.manual)
        self.layout_.addStretch(1)
        self._stage_rows: dict[str, tuple[QLabel, QProgressBar]] = {}
        self.prepare_ahead = True  # a new scan is preprocessed by the warm estimator at once
        self._runner = self.runner("estimate",
                                   progress=self._on_progress, finished=self._on_finished, failed=self._on_failed,
                                   cancelled=self._on_cancelled, done=self._refresh)
        self.run_button.clicked.connect(self.start)
        self.cancel_button.clicked.connect(self._runner.cancel)
        for sig in (controller.cloud_changed, controller.pose_changed):
            sig.connect(self._refresh)
        controller.cloud_changed.connect(self.prepare)
        controller.pose_changed.connect(self._show_results)
        self._refresh()

    def params_dict(self) -> dict:
        return self.controller.settings.exam_options(self.template.currentText(), self.head_axis.currentText(),
                                                     self.anterior_axis.currentText()).estimate_choices()

    @Slot()
    def _refresh(self, *_):
        has_cloud = self.controller.raw_cloud is not None
        self.run_button.setEnabled(has_cloud and not self.busy)
        self.run_button.setText("Reprocess" if self.controller.pose is not None else "Run estimate")
        self.cancel_button.setEnabled(self.busy)

    def on_leave(self) -> None:
        self.manual.stop_picking()

    def on_enter(self) -> None:
        self._refresh()
        self._show_results()
        if self.viewport is not None and self.controller.raw_points is not None:
            self.viewport.focus_on(self.controller.raw_points)

    @Slot()
    def prepare(self) -> None:
        """A new scan: the warm estimator preprocesses it now, while the operator is on the way
        here, so that Run costs only the rest (the same pose: preprocessing is deterministic)."""
        service = getattr(self.controller, "estimator", None)
        pts = self.controller.raw_points
        if service is None or pts is None or not self.prepare_ahead:
            return
        try:
            choices = self.params_dict()
        except Exception:  # noqa: BLE001 - choices the Run button will refuse with its message
            return
        service.prepare(pts, choices)

    @Slot()
    def start(self) -> None:
        pts = self.controller.raw_points
        if pts is None or self.busy:
            return
        choices = self.params_dict()
        try:
            params = estimate_params(**choices)
        except Exception as exc:
            self.controller.error.emit("Cannot start the estimate", str(exc))
            return
        self.controller.set_failed("estimate", None)
        self._clear_stages()
        self.progress.setValue(0)
        self.stage_label.setText("Starting…")
        service = getattr(self.controller, "estimator", None)
        if service is not None:  # the warm process: only the computation
            self._runner.start(Step(estimate_with, service, pts, choices))
        else:
            self._runner.start(Step(run_estimate, pts, params, in_child=True))
        self._refresh()

    def _clear_stages(self) -> None:
        while self.stages_grid.count():
            w = self.stages_grid.takeAt(0).widget()
            if w is not None:
                w.deleteLater()
        self._stage_rows.clear()

    @Slot(str, float)
    def _on_progress(self, stage: str, fraction: float) -> None:
        row = self._stage_rows.get(stage)
        if row is None:
            # a new stage starts: the previous ones are complete
            for _lab, bar in self._stage_rows.values():
                bar.setValue(100)
            lab, bar = QLabel(stage), QProgressBar()
            bar.setRange(0, 100)
            bar.setMaximumHeight(14)
            r = len(self._stage_rows)
            self.stages_grid.addWidget(lab, r, 0)
            self.stages_grid.addWidget(bar, r, 1)
            self._stage_rows[stage] = row = (lab, bar)
        row[1].setValue(int(round(100 * fraction)))
        self.stage_label.setText(f"{stage}…")
        self.progress.setValue(min(99, int(100 * (len(self._stage_rows) - 1 + fraction) / max(4, len(self._stage_rows)))))

    @Slot(object)
    def _on_finished(self, result) -> None:
        for _lab, bar in self._stage_rows.values():
            bar.setValue(100)
        self.progress.setValue(100)
        self.stage_label.setText("Done.")
        self.controller.set_estimate(result, params=self.params_dict())
        if not bool(result.pose.get("converged", True)):
            # the method's own reason (for 'ours' the predicted error and what it rests on)
            why = result.pose.get("reason") or (f"best fitness {number(result.pose.get('fitness'), 3)} (scale "
                                                f"{number(result.pose.get('scale'), 2)})")
            self.controller.error.emit("Estimate did not converge",
                                       f"{why}: pick the target on the scan by hand, or reprocess with other "
                                       "parameters")
        # Show the stages, not the raw cloud they came from (raw stays one click away).
        self.toggles["raw"].setChecked(False)
        if self.viewport is not None and self.controller.raw_points is not None:
            self.viewport.focus_on(self.controller.raw_points)

    @Slot(str)
    def _on_failed(self, message: str) -> None:
        self.report_failure("Estimate failed", message, self.stage_label, "Failed")

    @Slot()
    def _on_cancelled(self) -> None:
        self.stage_label.setText("Cancelled.")

    @Slot()
    def _show_results(self) -> None:
        pose = self.controller.pose
        if pose is None:
            self.results.setText("")
            return
        r = self.controller.estimate_result
        rmse_mm = number(1000 * (pose.get("inlier_rmse_m") or np.nan), 2)
        if is_manual(pose):
            lines = ["<b>Manual pose</b> (the target picked by hand)"]
        else:
            lines = [f"<b>Template {pose.get('template')}</b>, scale {number(pose.get('scale'), 2)}, "
                     f"fitness {number(pose.get('fitness'), 3)}, inlier RMSE {rmse_mm} mm, "
                     f"converged {pose.get('converged')}, total {number(pose.get('elapsed_s'), 2)} s"]
        how = method_text(pose)
        if how:
            lines.append(how)
        lines.append(f"Predicted error of p_S: {uncertainty_text(pose)}")
        if not pose.get("converged") and pose.get("reason"):
            lines.append(f"Not converged: {pose['reason']}")
        timings = r.timings if r is not None else None
        if timings:
            # the stages, not every sub-step and CPU counter (those are in the session's pose.json)
            main = {k.removesuffix("_s"): v for k, v in dict(timings).items()
                    if "." not in k and "_cpu" not in k}
            ahead = main.pop("preprocess_ahead", None)
            parts = [f"{k} {number(v, 2)} s" for k, v in main.items()]
            if ahead is not None:  # done by the warm estimator as the scan arrived, before Run
                parts = [f"preprocess {number(ahead, 2)} s (as the scan arrived)" if p_.startswith("preprocess ")
                         else p_ for p_ in parts]
            lines.append("Timings: " + ", ".join(parts))
        stages = r.preprocess.stages if r is not None else None
        if stages:
            lines.append("Preprocessing: " + " → ".join(f"{s.name} {s.count:,}" for s in stages))
            surface = surface_text(stages[-1])
            if surface:
                lines.append(surface)
        self.results.setText("<br>".join(lines))
        self._update_scene()

    def _update_scene(self) -> None:
        v, c = self.viewport, self.controller
        if v is None:
            return
        r = c.estimate_result
        if r is not None:
            v.set_points("preprocessed", r.preprocess.points, point_size=2)
            if r.registration.aligned_points is not None:
                v.set_points("aligned_template", r.registration.aligned_points, point_size=2)
            sm = (r.registration.info or {}).get("shape_model") or {}
            if sm.get("used") and sm.get("vertices_B") is not None:
                v.set_points("shape_model", sm["vertices_B"], point_size=6)  # ~300 hm08 chest vertices
            else:
                v.clear_layer("shape_model")
        elif c.clean_points is not None:
            v.set_points("preprocessed", c.clean_points, point_size=2)
        pose = c.pose
        if pose is not None:
            T = pose.get("probe_pose")
            v.show_probe_pose(pose["probe_point_m"], pose["probe_normal"], T)
        for key, cb in self.toggles.items():
            if v.has_layer(key):
                v.set_visible(key, cb.isChecked())

    def _toggle(self, layer: str, on: bool) -> None:
        if self.viewport is not None:
            self.viewport.set_visible(layer, on)
