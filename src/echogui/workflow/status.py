"""The devices' live status as one typed snapshot, and the faults it shows."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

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
                           "" if fault is None else one_line(fault), "" if s.connected else "robot connection lost")
    except Exception as exc:
        return RobotStatus(False, error=one_line(exc))


def read_status(lidar: Lidar | None, robot: Robot | None) -> DeviceStatus:
    return DeviceStatus(time.monotonic(), None if lidar is None else read_lidar_status(lidar),
                        None if robot is None else read_robot_status(robot))
