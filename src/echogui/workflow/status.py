"""The devices' live status as one typed snapshot, and the faults it shows."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.devices.interfaces import Lidar, Robot
from echogui.workflow.child_process import one_line


@dataclass(frozen=True)
class LidarStatus:
    connected: bool
    scanning: bool = False
    samples_per_s: float = 0.0
    rpm: float = 0.0
    error: str = ""  # why it is not connected


@dataclass(frozen=True)
class RobotStatus:
    connected: bool
    robot_mode: str = "?"
    safety_mode: str = "?"
    protective_stop: bool = False
    emergency_stop: bool = False
    T_B_C: np.ndarray | None = None
    fault: str = ""  # the driver's active fault, in one line
    error: str = ""  # why it is not connected
    q: np.ndarray | None = None  # joint angles (rad)


@dataclass(frozen=True)
class RobotPose:
    """The arm's state for drawing it, read more often than the rest of the status (20 Hz)."""

    t: float  # host monotonic s of the robot's sample
    T_B_C: np.ndarray
    q: np.ndarray


@dataclass(frozen=True)
class DeviceStatus:
    t: float  # host monotonic s
    lidar: LidarStatus | None  # None: no LiDAR connected
    robot: RobotStatus | None

    def faults(self) -> dict[str, tuple[str, str]]:
        """{kind: (title, what to do)} for every fault this snapshot shows."""
        out = {}
        r, lidar = self.robot, self.lidar
        if r is not None and r.emergency_stop:
            out["estop"] = ("Emergency stop", "The robot is emergency-stopped. Release the e-stop, then reconnect.")
        elif r is not None and r.protective_stop:
            out["pstop"] = ("Protective stop", "The robot made a protective stop. Check the patient and the path, "
                            "then unlock it on the pendant (or reconnect).")
        if r is not None and not r.connected:
            out["robot"] = ("Robot connection lost", r.error or "no data from the robot")
        if lidar is not None and not lidar.connected:
            out["lidar"] = ("LiDAR not responding", f"{lidar.error or 'no data'} — is it unplugged? "
                            "Plug it in and reconnect.")
        return out


def read_lidar_status(lidar: Lidar) -> LidarStatus:
    # Only counters: a request (get_health) would share the serial line with a running scan
    # on another thread. Health is read once at connect time.
    try:
        st = lidar.stats()
        if st.error:
            return LidarStatus(False, st.scanning, st.samples_per_s, st.rpm, st.error)
        if not lidar.is_open:
            return LidarStatus(False, st.scanning, st.samples_per_s, st.rpm, "port closed")
        return LidarStatus(True, st.scanning, st.samples_per_s, st.rpm)
    except Exception as exc:  # a driver that fails to answer is a lost device, with why
        return LidarStatus(False, error=one_line(exc))


def read_robot_status(robot: Robot) -> RobotStatus:
    try:
        s = robot.state()
        fault = robot.fault()
        return RobotStatus(s.connected, s.robot_mode_name, s.safety_mode_name, s.protective_stopped,
                           s.emergency_stopped, np.array(s.T_B_C, dtype=float),
                           "" if fault is None else one_line(fault), "" if s.connected else "robot connection lost",
                           np.array(s.q, dtype=float))
    except Exception as exc:
        return RobotStatus(False, error=one_line(exc))


def read_robot_pose(robot: Robot) -> RobotPose | None:
    """The robot's latest TCP pose and joint angles (a state read: no command, no lock), or None
    when it gives none (the status says why)."""
    try:
        s = robot.state()
        return RobotPose(float(s.t_host), np.array(s.T_B_C, dtype=float), np.array(s.q, dtype=float))
    except Exception:
        return None


def read_status(lidar: Lidar | None, robot: Robot | None) -> DeviceStatus:
    return DeviceStatus(time.monotonic(), None if lidar is None else read_lidar_status(lidar),
                        None if robot is None else read_robot_status(robot))


# ---------------------------------------------------------------------------------------
# what the status area shows: a level (its colour) and a line per device

GOOD_SAFETY = {"NORMAL", "REDUCED", "1", "2", "SAFETY_MODE_NORMAL", "SAFETY_MODE_REDUCED"}


@dataclass(frozen=True)
class StatusLine:
    level: str  # "ok", "warn", "bad" or "off" (not connected)
    text: str
    tooltip: str | None = None  # the whole fault when the text cuts it (None: leave the tooltip)


def short(text, n: int = 48) -> str:
    """A fault text cut to `n` characters (a status line must never widen the window)."""
    text = str(text)
    return text if len(text) <= n else text[: n - 1] + "…"


def lidar_line(lidar: LidarStatus | None, health: str | None) -> StatusLine:
    """`health`: the LiDAR's health read at connect (the snapshot has counters only)."""
    if lidar is None:
        return StatusLine("off", "not connected")
    if not lidar.connected:
        return StatusLine("bad", short(lidar.error or "lost"), lidar.error)
    health = health or "?"
    rate = f"scanning {lidar.samples_per_s / 1000:.1f} kS/s, {lidar.rpm / 60:.1f} Hz" if lidar.scanning else "idle"
    return StatusLine("ok" if health.lower() == "good" else "warn", f"health {health}, {rate}")


def robot_line(robot: RobotStatus | None) -> StatusLine:
    if robot is None:
        return StatusLine("off", "not connected")
    if not robot.connected:
        return StatusLine("bad", short(robot.error or "lost"), robot.error)
    level = "ok" if robot.safety_mode.upper() in GOOD_SAFETY else "bad"
    return StatusLine(level, f"mode {robot.robot_mode}, safety {robot.safety_mode}")


def tcp_text(T_B_C: np.ndarray) -> str:
    """The TCP pose as the operator reads it: position in mm, rotation vector in degrees."""
    p = 1000.0 * T_B_C[:3, 3]
    rv = np.rad2deg(Rotation.from_matrix(T_B_C[:3, :3]).as_rotvec())
    return f"({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm  rotvec ({rv[0]:.1f}, {rv[1]:.1f}, {rv[2]:.1f})°"
