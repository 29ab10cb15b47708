"""Calibration report plots like the paper's Fig. 4 on a Qt canvas (drawn by
`drawing.calibration_plots`)."""

from __future__ import annotations

from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg
from matplotlib.figure import Figure
from PySide6.QtWidgets import QSizePolicy, QWidget

from echogui.drawing import calibration_plots


class CalibrationPlots(FigureCanvasQTAgg):
    def __init__(self, parent: QWidget | None = None):
        self.figure = Figure(figsize=(7.0, 2.6), dpi=90, layout="constrained")
        super().__init__(self.figure)
        self.setParent(parent)
        self.setSizePolicy(QSizePolicy.Expanding, QSizePolicy.Expanding)
        self.setMinimumHeight(200)
        self.ax_rms, self.ax_hist = self.figure.subplots(1, 2, width_ratios=[1.3, 1.0])
        self.clear()

    def clear(self) -> None:
        calibration_plots.draw_empty(self.ax_rms, self.ax_hist)
        self.draw_idle()

    def show_result(self, per_pose_rms_m, residuals_m=None, overall_rms_m: float | None = None,
                    outlier_poses=()) -> None:
        calibration_plots.draw_report(self.ax_rms, self.ax_hist, per_pose_rms_m, residuals_m, overall_rms_m,
                                      outlier_poses)
        self.draw_idle()
