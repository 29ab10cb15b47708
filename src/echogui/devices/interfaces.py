"""The device interfaces the workflow is written against: a 2D LiDAR and a robot arm.

Like ophyd's device protocols: one declared interface per device kind, and the code above
(`echogui.workflow`, `devices.acquisition`, `devices.motion`) is typed against it, never
against a driver class. Behind `Lidar` in production there is only the C1 driver
(`devices.lidar.c1.RPLidarC1`), behind `Robot` only the UR5e driver (`devices.robot.ur.URRobot`,
optionally under `devices.robot.serialized.SerializedRobot`, a lock around its calls): the
simulated world sits behind their wire protocols (a pty, the RTDE ports), not behind these
interfaces. `tests/devices/test_interfaces.py` checks that the drivers implement every member
with the declared signature and that nothing else in `src/` does.

Only what the app uses is declared (driver-specific requests such as `get_samplerate` or
`reset` stay on the driver).
"""

from __future__ import annotations

from typing import Protocol

from echogui.devices.lidar.samples import LidarHealth, LidarInfo, LidarStats, SampleBlock
from echogui.devices.robot.errors import RobotError
from echogui.devices.robot.state import PoseHistory, RobotState
from echogui.devices.safety import ApprovedMotion


class Lidar(Protocol):
    """A 2D LiDAR streaming time-stamped samples (host monotonic clock)."""

    @property
    def is_open(self) -> bool: ...

    @property
    def scanning(self) -> bool: ...

    def open(self) -> "Lidar": ...

    def close(self) -> None: ...

    def get_info(self) -> LidarInfo: ...

    def get_health(self) -> LidarHealth: ...

    def start_scan(self, force: bool = False, check_health: bool = True, mode: str | int = "standard") -> None: ...

    def stop_scan(self) -> None: ...

    def read(self, timeout_s: float = 1.0) -> SampleBlock | None:
        """Every sample decoded since the last call (None after `timeout_s` without any);
        raises the stream's error (unplugged, stopped) once the samples before it are taken."""

    def stats(self) -> LidarStats: ...


class Robot(Protocol):
    """A robot arm that executes only gate-approved motions and reports a pose history."""

    host: str
    history: PoseHistory

    def connect(self, timeout_s: float | None = None) -> None: ...

    def disconnect(self) -> None: ...

    def is_connected(self) -> bool: ...

    def state(self) -> RobotState: ...

    def wait_for_sample(self, t_host: float, timeout_s: float = 1.0) -> bool: ...

    def fault(self) -> RobotError | None:
        """The active fault (protective stop, emergency stop, lost connection) or None."""

    def execute(self, motion: ApprovedMotion) -> None:
        """Start an approved motion asynchronously."""

    def progress(self) -> float:
        """The fraction of the current motion done, 0..1."""

    def is_moving(self) -> bool: ...

    def wait(self, timeout_s: float) -> bool:
        """True when the current motion finished, False on timeout; raises on a fault."""

    def stop(self, deceleration: float | None = None) -> None: ...

    def recover_protective_stop(self, timeout_s: float = 5.0) -> None: ...

    def recover_emergency_stop(self, timeout_s: float = 10.0) -> None: ...
