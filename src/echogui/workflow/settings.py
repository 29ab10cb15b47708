"""The operator's settings: a plain dataclass, so that pages and workers can be handed a
snapshot of it without touching its storage (QSettings, in gui/settings.py) from another
thread; in the units the operator reads (mm), with the conversion to the workflow's options."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from echogui.core.planning import BEDSIDE_SWEEP_SPEED_M_S
from echogui.devices.acquisition import AcquisitionParams
from echogui.devices.profile import DeviceProfile
from echogui.workflow.exam import ExamOptions

MAX_RECENT = 8


@dataclass
class AppSettings:
    profile: str = "simulated"  # 'simulated' | 'hardware'
    serial_port: str = ""  # empty = auto-detect the CP210x
    robot_host: str = "192.168.1.10"
    # simulated world: a shipped phantom or population body by name, or a drawn trial of the
    # widened population 'FAMILY:SUBJECT[:TRIAL]' (e.g. tune:3:1); empty = the default subject
    phantom: str = ""
    # the defaults are the workflow's (workflow.exam.ExamOptions), shown in mm
    clearance_mm: float = 1000.0 * ExamOptions.clearance_m  # d_safe between the LiDAR sweep and the body
    # the bedside sweep speed (core.planning.BEDSIDE_SWEEP_SPEED_M_S: 10 mm scan lines, and why)
    sweep_speed_mm_s: float = 1000.0 * BEDSIDE_SWEEP_SPEED_M_S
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

    def profile_text(self) -> str:
        """The device profile as the Connect step names it."""
        if self.profile == "simulated":
            return "simulated world" + (f" (subject {self.phantom})" if self.phantom else "")
        return f"hardware — LiDAR {self.serial_port or 'auto-detect'}, robot {self.robot_host}"

    def device_profile(self) -> DeviceProfile:
        # Simulated: the world picks its loopback host; the robot IP only applies to hardware.
        hardware = self.profile == "hardware"
        trial = ":" in self.phantom
        return DeviceProfile(kind=self.profile, serial_port=self.serial_port or None,
                             robot_host=self.robot_host if hardware else None,
                             phantom=None if trial else (self.phantom or None),
                             population=self.phantom if trial else None)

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


def stored_settings(stored: dict) -> AppSettings:
    """AppSettings from what was stored, {field: value} for the fields present (QSettings gives
    strings from an INI file, or the bool / list it was handed): each value made the field's
    type; one that cannot be (a hand-edited or older file) is left at its default, and so is an
    unknown profile, so a bad file never stops the app from starting."""
    out = AppSettings()
    for f in dataclasses.fields(AppSettings):
        if f.name not in stored:
            continue
        raw = stored[f.name]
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
            continue
        setattr(out, f.name, value)
    if out.profile not in ("simulated", "hardware"):
        out.profile = "simulated"
    return out
