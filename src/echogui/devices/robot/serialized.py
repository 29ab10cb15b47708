"""The UR5e driver with one lock around every command from the app's threads.

ur_rtde's control interface is not meant to be driven from two threads at once, yet STOP
must reach the robot while a capture thread is using it. Every call goes through this lock;
the capture loops call the driver in short pieces (`wait(0.01)`, `progress()`), so a STOP
from another thread gets the lock within a few milliseconds and is never interleaved with a
half-sent command. State reads (`state`, `fault`, `history`) lock inside the driver already
and do not wait here: the status monitor must never queue behind a command.
"""

from __future__ import annotations

import threading

from echogui.devices.robot.errors import RobotError
from echogui.devices.robot.state import PoseHistory, RobotState
from echogui.devices.robot.ur import URRobot
from echogui.devices.safety import ApprovedMotion


class SerializedRobot:
    """`devices.interfaces.Robot` over a `URRobot`, each command under one lock."""

    def __init__(self, robot: URRobot):
        self.raw = robot
        self._lock = threading.RLock()

    @property
    def host(self) -> str:
        return self.raw.host

    @property
    def history(self) -> PoseHistory:
        return self.raw.history

    def state(self) -> RobotState:
        return self.raw.state()

    def fault(self) -> RobotError | None:
        return self.raw.fault()

    def connect(self, timeout_s: float | None = None) -> None:
        with self._lock:
            self.raw.connect(timeout_s)

    def disconnect(self) -> None:
        with self._lock:
            self.raw.disconnect()

    def is_connected(self) -> bool:
        with self._lock:
            return self.raw.is_connected()

    def wait_for_sample(self, t_host: float, timeout_s: float = 1.0) -> bool:
        with self._lock:
            return self.raw.wait_for_sample(t_host, timeout_s)

    def execute(self, motion: ApprovedMotion) -> None:
        with self._lock:
            self.raw.execute(motion)

    def progress(self) -> float:
        with self._lock:
            return self.raw.progress()

    def is_moving(self) -> bool:
        with self._lock:
            return self.raw.is_moving()

    def wait(self, timeout_s: float) -> bool:
        with self._lock:
            return self.raw.wait(timeout_s)

    def stop(self, deceleration: float | None = None) -> None:
        with self._lock:
            self.raw.stop(deceleration)

    def recover_protective_stop(self, timeout_s: float = 5.0) -> None:
        with self._lock:
            self.raw.recover_protective_stop(timeout_s)

    def recover_emergency_stop(self, timeout_s: float = 10.0) -> None:
        with self._lock:
            self.raw.recover_emergency_stop(timeout_s)
