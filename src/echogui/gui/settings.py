"""Operator settings remembered between runs (QSettings), and the dialog that edits them.

The model is a plain dataclass so that pages and workers can be handed a snapshot of it
without touching QSettings from another thread.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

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

from echogui.core.planning import DEFAULT_SWEEP_SPEED_M_S
from echogui.devices.acquisition import AcquisitionParams
from echogui.devices.profile import DeviceProfile
from echogui.workflow.exam import ExamOptions

ORGANISATION = "echogui"
APPLICATION = "echogui"
MAX_RECENT = 8


@dataclass
class AppSettings:
    profile: str = "simulated"  # 'simulated' | 'hardware'
    serial_port: str = ""  # empty = auto-detect the CP210x
    robot_host: str = "192.168.1.10"
    phantom: str = ""  # simulated world: empty = the world's default subject
    # the defaults are the workflow's (workflow.exam.ExamOptions), shown in mm
    clearance_mm: float = 1000.0 * ExamOptions.clearance_m  # d_safe between the LiDAR sweep and the body
    # the planner's sweep speed (core.planning.DEFAULT_SWEEP_SPEED_M_S, which says why 50 mm/s)
    sweep_speed_mm_s: float = 1000.0 * DEFAULT_SWEEP_SPEED_M_S
    move_speed_mm_s: float = 1000.0 * ExamOptions.move_speed_m_s
    standoff_mm: float = 1000.0 * ExamOptions.standoff_m  # pre-contact stand-off along the normal
    # robot transfers between calibration poses / to a sweep start, and LiDAR revolutions a
    # calibration pose: 0 = devices.acquisition.AcquisitionParams' defaults (the one place
    # they are set, with their reasons)
    transfer_speed_mm_s: float = 0.0
    transfer_acc_mm_s2: float = 0.0
    calibration_revolutions: float = 0.0  # LiDAR revolutions per calibration pose; 0 = default
    robot_stale_after_s: float = 0.0  # robot state older than this = connection lost; 0 = per profile
    evaluation_mode: bool = False  # enables the Marker step
    sessions_dir: str = str(Path.home() / "echogui-sessions")
    last_calibration: str = ""  # calibration.json of the last accepted calibration, for reuse
    recent_sessions: list[str] = field(default_factory=list)

    def add_recent(self, path: str | Path) -> None:
        p = str(Path(path))
        self.recent_sessions = [p] + [r for r in self.recent_sessions if r != p]
        del self.recent_sessions[MAX_RECENT:]

    def device_profile(self) -> DeviceProfile:
        # Simulated: the world picks its loopback host; the robot IP only applies to hardware.
        hardware = self.profile == "hardware"
        return DeviceProfile(kind=self.profile, serial_port=self.serial_port or None,
                             robot_host=self.robot_host if hardware else None, phantom=self.phantom or None)

    def acquisition_params(self) -> AcquisitionParams:
        """devices.acquisition.AcquisitionParams with the operator's overrides (0 = its default)."""
        kw = {}
        if self.transfer_speed_mm_s > 0:
            kw["move_speed_m_s"] = self.transfer_speed_mm_s / 1000.0
        if self.transfer_acc_mm_s2 > 0:
            kw["move_acc_m_s2"] = self.transfer_acc_mm_s2 / 1000.0
        if int(self.calibration_revolutions) > 0:
            kw["revolutions_per_pose"] = int(self.calibration_revolutions)
        return dataclasses.replace(AcquisitionParams(), **kw)

    def exam_options(self, template: str = "auto", head_axis: str = "+y", anterior_axis: str = "+z") -> ExamOptions:
        """These settings in the workflow's terms (SI units), with the Estimate page's choices."""
        return ExamOptions(profile=self.device_profile(), acquisition=self.acquisition_params(),
                           clearance_m=self.clearance_mm / 1000.0, sweep_speed_m_s=self.sweep_speed_mm_s / 1000.0,
                           template=template, head_axis=head_axis, anterior_axis=anterior_axis,
                           standoff_m=self.standoff_mm / 1000.0, move_speed_m_s=self.move_speed_mm_s / 1000.0,
                           robot_stale_after_s=self.robot_stale_after_s or None)


def acquisition_defaults() -> dict:
    """What a 0 in the transfer / revolution settings stands for (AcquisitionParams' defaults)."""
    p = AcquisitionParams()
    return {"transfer_speed_mm_s": 1000.0 * p.move_speed_m_s, "transfer_acc_mm_s2": 1000.0 * p.move_acc_m_s2,
            "calibration_revolutions": float(p.revolutions_per_pose)}


def _qsettings() -> QSettings:
    # IniFormat everywhere: tests redirect it with QSettings.setPath(IniFormat, UserScope, tmp).
    return QSettings(QSettings.IniFormat, QSettings.UserScope, ORGANISATION, APPLICATION)


def load_settings() -> AppSettings:
    s = _qsettings()
    out = AppSettings()
    for f in dataclasses.fields(AppSettings):
        if not s.contains(f.name):
            continue
        raw = s.value(f.name)
        default = getattr(out, f.name)
        try:
            if isinstance(default, bool):
                value = raw if isinstance(raw, bool) else str(raw).lower() in ("1", "true", "yes")
            elif isinstance(default, float):
                value = float(raw)
            elif isinstance(default, list):
                value = [] if raw in (None, "") else ([raw] if isinstance(raw, str) else list(raw))
            else:
                value = str(raw)
        except (TypeError, ValueError):
            continue  # a hand-edited or older file must not stop the app from starting
        setattr(out, f.name, value)
    if out.profile not in ("simulated", "hardware"):
        out.profile = "simulated"
    return out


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
