"""What the acquisition shares: how it drives the robot and the LiDAR (`AcquisitionParams`), how
it fails (`AcquisitionError`, `AcquisitionAborted`, `PlanRefused`), and how it reports, stops
and words a robot fault for the operator.

The acquisition itself: `devices.motion` (gated motion plans, their execution, the move to the
pre-contact pose, the retreat from near the body) and `devices.capture` (the calibration tour
and the two sweeps, saved to the session as they are captured). Both take the devices through
their interfaces (`devices.interfaces.Robot`, `Lidar`) and every motion through the safety gate
(`devices.safety.SafetyEnvelope`), so they run unchanged on the simulated world and on the
hardware.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable

from echogui.devices.interfaces import Robot
from echogui.devices.robot.errors import EmergencyStop, ProtectiveStop, RobotDisconnected

ProgressFn = Callable[[str, float], None]


class AcquisitionError(Exception):
    """A capture or motion that could not finish. `partial` says whether data was saved."""

    def __init__(self, message: str, partial: bool = False):
        super().__init__(message)
        self.partial = partial


class AcquisitionAborted(AcquisitionError):
    """The operator (or the STOP control) stopped the capture."""


class PlanRefused(AcquisitionError):
    """The plan failed a check before anything moved (the safety gate, the pose set)."""

    def __init__(self, message: str, reasons=()):
        super().__init__(message, partial=False)
        self.reasons = list(reasons)


@dataclass(frozen=True)
class AcquisitionParams:
    """How the acquisition drives the robot and the LiDAR. These are the app's defaults (the
    settings' 0 means "this value"); the safety gate's limits are the ceiling above them.

    Transfers (between calibration poses, to and between the sweeps) go at 200 mm/s, 1.0 m/s²:
    80 % of the gate's 250 mm/s TCP ceiling (the ISO 10218-1 reduced speed) and below UR's own
    moveL defaults (250 mm/s, 1.2 m/s²), so the ceiling stays a margin, not the operating
    point. Joint moves (only where no straight line passes: a branch change, across the base)
    go at 1.0 rad/s, 1.2 rad/s², slowed further so that the probe tip never moves faster than
    the gate's TCP ceiling along the way (the gate bounds a joint move's joint speeds, not its
    TCP speed). The sweeps themselves keep the planner's speed (core.planning) with a gentle
    0.25 m/s² ramp; the final approach to the pre-contact pose uses the operator's approach
    speed (50 mm/s).
    """

    # transfers between poses / to a sweep start; the gate's TCP limits bound these
    move_speed_m_s: float = 0.20
    move_acc_m_s2: float = 1.0
    # slower retries halve the speed down to this before waypoints are tried
    min_move_speed_m_s: float = 0.012
    # lifted waypoint between two calibration poses, above the higher of them
    lift_m: float = 0.10
    # joint move at the safe height when no straight line there passes (e.g. across the base)
    joint_speed_rad_s: float = 1.0
    joint_acc_rad_s2: float = 1.2
    # a joint move's peak TCP speed; None: the gate's TCP speed limit (max_tcp_speed_m_s)
    joint_move_tcp_speed_m_s: float | None = None
    # the sweep's ramp: 50 mm/s in 0.2 s (samples during the ramps count like the rest)
    sweep_acc_m_s2: float = 0.25
    # Dwell after a calibration move before recording. The controller reports a move done
    # when the arm stands at the target; recording then starts at the LiDAR's next revolution
    # (<= 0.1 s later) and the pose must hold still while it lasts (`still_tolerance_*`), so a
    # longer dwell buys nothing.
    settle_s: float = 0.05
    sweep_settle_s: float = 0.05  # dwell at a sweep start
    # run each sweep from whichever end of its line the robot reaches sooner (the second sweep
    # then starts where the first ended instead of travelling back over the chest); the
    # reconstruction places every sample by its own time stamp, so the direction is immaterial
    sweep_from_either_end: bool = True
    # LiDAR revolutions recorded per calibration pose (1 s a pose at the C1's 10 Hz). Measured
    # on the simulated world with the 20 planned poses: the median extrinsic error is 0.56 mm
    # with 5 revolutions and 0.40 mm with 10; the calibration's own 1-sigma along the probe axis
    # is 0.73 / 0.51 / 0.36 mm at 5 / 10 / 20. At 10 a calibration lands past 1 mm now and
    # then (1.04 mm seen on the live world), so the end-to-end test, which holds the system to
    # 1 mm / 0.2 deg, records 20 (tests/devices/test_end_to_end.py); at the bedside 20 would add
    # ~20 s to every calibration for 0.15 mm of sigma, against a probe-point error of ~8 mm.
    revolutions_per_pose: int = 10
    lidar_timeout_s: float = 3.0  # no samples this long while recording: the LiDAR is gone
    save_interval_s: float = 1.0
    # the robot must hold the calibration pose while recording
    still_tolerance_m: float = 0.0005
    still_tolerance_deg: float = 0.05
    # the robot must end a motion where the gate's path ends
    arrival_tolerance_m: float = 0.002
    arrival_tolerance_rad: float = 0.01
    # a motion may take this factor (+ 5 s) over its planned duration before we give up
    timeout_factor: float = 2.0
    # calibration: diversity check of the plan (None: core.calibration's defaults)
    calibration: object | None = None
    # retreat from near the body (e.g. the pre-contact pose) along the tool axis: speed,
    # acceleration, the margin beyond the first pose the gate accepts, and the longest retreat
    retreat_speed_m_s: float = 0.05
    retreat_acc_m_s2: float = 0.25
    retreat_margin_m: float = 0.02
    max_retreat_m: float = 0.40


def notify(progress: ProgressFn | None, stage: str, fraction: float) -> None:
    if progress is not None:
        progress(stage, float(min(max(fraction, 0.0), 1.0)))


def is_stopped(stop: threading.Event | None) -> bool:
    return stop is not None and stop.is_set()


def stop_robot(robot: Robot, cause: BaseException | None = None) -> None:
    """Stop whatever moves. Not when the robot is what was lost: a command to a frozen
    controller would block the error report, and nothing can reach it anyway."""
    if isinstance(cause, RobotDisconnected) or isinstance(cause.__cause__ if cause else None, RobotDisconnected):
        return
    try:
        if isinstance(robot.fault(), RobotDisconnected):
            return
        robot.stop()
    except Exception:  # the robot may itself be what failed; the error already says why
        pass


@contextmanager
def stopping_on_failure(robot: Robot, what: str):
    """A motion that fails for any reason but our own (AcquisitionError) stops the robot and
    becomes an AcquisitionError naming `what` ("the retreat stopped: ...")."""
    try:
        yield
    except AcquisitionError:
        raise
    except Exception as exc:
        stop_robot(robot, exc)
        raise AcquisitionError(f"{what} stopped: {describe_fault(exc)}") from exc


def describe_fault(exc: Exception) -> str:
    """One line for the operator: what happened and what to do."""
    if isinstance(exc, ProtectiveStop):
        return (f"{exc}; the robot stopped and the sweep was aborted (clear the cause, recover the "
                "protective stop, repeat the sweeps)")
    if isinstance(exc, EmergencyStop):
        return f"{exc}; release the emergency stop, power the robot on again and repeat the sweeps"
    if isinstance(exc, RobotDisconnected):
        return f"{exc}; the connection to the robot was lost, check the network cable and the controller"
    return str(exc)
