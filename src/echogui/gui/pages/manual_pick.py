"""The manual fallback on a page: click the target on the scan (the Marker step's picking on the
raw cloud), and the pose is made from it as from p_S (`workflow.manual.manual_pose`)."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Slot
from PySide6.QtWidgets import QGroupBox, QHBoxLayout, QPushButton, QVBoxLayout

from echogui.core.errors import InputError
from echogui.gui.pages.base import wrapped_label
from echogui.workflow.manual import is_manual, manual_pose, pick_hint, replaced_estimate


class ManualPick(QGroupBox):
    """'Target by hand': a checkable pick button, a way back to the estimate, and what was picked.
    Picks are taken only while the button is down and the page holding it is current."""

    def __init__(self, controller, viewport=None, parent=None):
        super().__init__("Target by hand", parent)
        self.controller, self.viewport = controller, viewport
        lay = QVBoxLayout(self)
        self.info = wrapped_label()
        lay.addWidget(self.info)
        row = QHBoxLayout()
        self.pick_button = QPushButton("Pick the target on the scan")
        self.pick_button.setCheckable(True)
        self.pick_button.setToolTip("Then click the target on the raw cloud in the 3D view (a click without "
                                    "dragging; drag to turn the view)")
        self.estimate_button = QPushButton("Use the estimate again")
        row.addWidget(self.pick_button)
        row.addWidget(self.estimate_button)
        row.addStretch(1)
        lay.addLayout(row)
        self.pick_button.toggled.connect(self.set_picking)
        self.estimate_button.clicked.connect(self.use_estimate)
        if viewport is not None:
            viewport.point_picked.connect(self.on_picked)
        for sig in (controller.pose_changed, controller.cloud_changed):
            sig.connect(self.refresh)
        self.refresh()

    @property
    def picking(self) -> bool:
        return self.pick_button.isChecked()

    @Slot(bool)
    def set_picking(self, on: bool) -> None:
        if on and self.controller.raw_points is None:
            self.pick_button.setChecked(False)
            return
        if self.pick_button.isChecked() != on:
            self.pick_button.setChecked(on)  # re-enters with the same value
            return
        if self.viewport is not None:
            if on:
                self.viewport.set_visible("raw", True)
            self.viewport.set_pick_enabled("raw" if on else None)
        self.refresh()

    def stop_picking(self) -> None:
        self.set_picking(False)

    @Slot(object)
    def on_picked(self, point) -> None:
        if not self.picking:
            return
        c = self.controller
        pts = c.surface_points()
        est = replaced_estimate(c.estimate_result.pose if c.estimate_result is not None else None, c.pose)
        head, anterior = c.estimate_axes
        try:
            pose = manual_pose(pts, np.asarray(point, float), head_axis=head, anterior_axis=anterior,
                               standoff_m=c.settings.standoff_mm / 1000.0, replaced=est)
        except InputError as exc:
            c.error.emit("Cannot make a pose from this point", str(exc))
            return
        self.stop_picking()
        c.set_manual_pose(pose)
        c.message.emit("Target picked by hand: the pose is labelled manual")
        if self.viewport is not None:
            self.viewport.show_probe_pose(pose["probe_point_m"], pose["probe_normal"], pose["probe_pose"],
                                          np.asarray(pose["precontact_pose"], float)[:3, 3])
            self.viewport.set_visible("probe", True)

    @Slot()
    def use_estimate(self) -> None:
        c = self.controller
        if c.estimate_result is None:
            return
        c.set_estimate(c.estimate_result, params={"head_axis": c.estimate_axes[0],
                                                  "anterior_axis": c.estimate_axes[1]})
        c.message.emit("Back to the estimated pose")

    @Slot()
    def refresh(self, *_) -> None:
        c = self.controller
        pose = c.pose
        self.pick_button.setEnabled(c.raw_points is not None)
        self.estimate_button.setEnabled(is_manual(pose) and c.estimate_result is not None)
        self.info.setText(pick_hint(pose, self.picking, c.raw_points is not None))
