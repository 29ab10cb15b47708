"""The operator's settings (`workflow.settings.AppSettings`) remembered between runs in
QSettings, and the dialog that edits them."""

from __future__ import annotations

import dataclasses

from PySide6.QtCore import QSettings
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDialog,
    QDialogButtonBox,
    QDoubleSpinBox,
    QFormLayout,
    QLineEdit,
    QVBoxLayout,
    QWidget,
)

from echogui.workflow.settings import AppSettings, acquisition_defaults, stored_settings

ORGANISATION = "echogui"
APPLICATION = "echogui"


def _qsettings() -> QSettings:
    # IniFormat everywhere: tests redirect it with QSettings.setPath(IniFormat, UserScope, tmp).
    return QSettings(QSettings.IniFormat, QSettings.UserScope, ORGANISATION, APPLICATION)


def load_settings() -> AppSettings:
    s = _qsettings()
    return stored_settings({f.name: s.value(f.name) for f in dataclasses.fields(AppSettings) if s.contains(f.name)})


def save_settings(settings: AppSettings) -> None:
    s = _qsettings()
    for f in dataclasses.fields(AppSettings):
        s.setValue(f.name, getattr(settings, f.name))
    s.sync()


class SettingsDialog(QDialog):
    """Device profile (simulated or hardware), clearance and speeds."""

    def __init__(self, settings: AppSettings, parent: QWidget | None = None):
        super().__init__(parent)
        self.setWindowTitle("Settings")
        self._initial = settings
        form = QFormLayout()
        self.profile = QComboBox()
        self.profile.addItem("Simulated world", "simulated")
        self.profile.addItem("Hardware (RPLIDAR C1 + UR5e)", "hardware")
        self.profile.setCurrentIndex(0 if settings.profile == "simulated" else 1)
        self.serial_port = QLineEdit(settings.serial_port)
        self.serial_port.setPlaceholderText("auto-detect (CP210x)")
        self.robot_host = QLineEdit(settings.robot_host)
        self.phantom = QLineEdit(settings.phantom)
        self.phantom.setPlaceholderText("default subject")
        self.phantom.setToolTip("A shipped phantom (e.g. female_small), a population body (tune-03) or a drawn "
                                "trial of the widened population, FAMILY:SUBJECT[:TRIAL] (e.g. tune:3:1: its "
                                "posture, placement, build and breathing)")
        self.clearance = self._spin(settings.clearance_mm, 20, 400, " mm")
        self.sweep_speed = self._spin(settings.sweep_speed_mm_s, 1, 100, " mm/s")
        self.move_speed = self._spin(settings.move_speed_mm_s, 1, 250, " mm/s")
        self.standoff = self._spin(settings.standoff_mm, 5, 200, " mm")
        self.transfer_speed = self._spin(settings.transfer_speed_mm_s, 0, 250, " mm/s")
        defaults = acquisition_defaults()
        self.transfer_speed.setSpecialValueText(f"default ({defaults['transfer_speed_mm_s']:.0f} mm/s)")
        self.revolutions = self._spin(settings.calibration_revolutions, 0, 50, " rev")
        self.revolutions.setDecimals(0)
        self.revolutions.setSpecialValueText(f"default ({defaults['calibration_revolutions']:.0f} rev)")
        self.evaluation = QCheckBox("Evaluation mode (marker step)")
        self.evaluation.setChecked(settings.evaluation_mode)
        self.sessions_dir = QLineEdit(settings.sessions_dir)
        form.addRow("Device profile", self.profile)
        form.addRow("Serial port", self.serial_port)
        form.addRow("Robot IP", self.robot_host)
        form.addRow("Simulated subject", self.phantom)
        form.addRow("Clearance d_safe", self.clearance)
        form.addRow("Sweep speed", self.sweep_speed)
        form.addRow("Approach speed", self.move_speed)
        form.addRow("Pre-contact stand-off", self.standoff)
        form.addRow("Transfer speed", self.transfer_speed)
        form.addRow("Calibration: revolutions a pose", self.revolutions)
        self.revolutions.setToolTip("At the first pose; then as many as the measured line noise needs")
        form.addRow("", self.evaluation)
        form.addRow("Sessions folder", self.sessions_dir)
        self.profile.currentIndexChanged.connect(self._sync_enabled)
        self._sync_enabled()
        buttons = QDialogButtonBox(QDialogButtonBox.Ok | QDialogButtonBox.Cancel)
        buttons.accepted.connect(self.accept)
        buttons.rejected.connect(self.reject)
        lay = QVBoxLayout(self)
        lay.addLayout(form)
        lay.addWidget(buttons)

    @staticmethod
    def _spin(value: float, lo: float, hi: float, suffix: str) -> QDoubleSpinBox:
        w = QDoubleSpinBox()
        w.setRange(lo, hi)
        w.setDecimals(1)
        w.setSuffix(suffix)
        w.setValue(value)
        return w

    def _sync_enabled(self) -> None:
        hardware = self.profile.currentData() == "hardware"
        self.serial_port.setEnabled(hardware)
        self.robot_host.setEnabled(hardware)
        self.phantom.setEnabled(not hardware)

    def result_settings(self) -> AppSettings:
        return dataclasses.replace(
            self._initial,
            profile=self.profile.currentData(),
            serial_port=self.serial_port.text().strip(),
            robot_host=self.robot_host.text().strip(),
            phantom=self.phantom.text().strip(),
            clearance_mm=self.clearance.value(),
            sweep_speed_mm_s=self.sweep_speed.value(),
            move_speed_mm_s=self.move_speed.value(),
            standoff_mm=self.standoff.value(),
            transfer_speed_mm_s=self.transfer_speed.value(),
            calibration_revolutions=self.revolutions.value(),
            evaluation_mode=self.evaluation.isChecked(),
            sessions_dir=self.sessions_dir.text().strip() or self._initial.sessions_dir,
        )
