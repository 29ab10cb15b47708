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

    Transfers (between calibration poses, to and between the sweeps) go at the gate's ceiling,
    250 mm/s and 1.2 m/s² (devices.safety.SafetyConfig: the ISO 10218-1 reduced speed, and UR's
    own moveL defaults): every transfer runs clear of the patient (the gate refuses any that
    comes near the body), the gate re-checks each motion's speed and acceleration, and the
    time is the examination's (issue 14: 6.5 s of transfers at 200 mm/s). Joint moves (only
    where no straight line passes: a branch change, across the base) go at the gate's
    1.05 rad/s, 1.4 rad/s², slowed further so that the probe tip never moves faster than the
    gate's TCP ceiling along the way (the gate bounds a joint move's joint speeds, not its TCP
    speed). The sweeps themselves keep the planner's speed (core.planning) with a gentle
    0.25 m/s² ramp; the final approach to the pre-contact pose uses the operator's approach
    speed (50 mm/s).
    """

    # transfers between poses / to a sweep start; the gate's TCP limits bound these
    move_speed_m_s: float = 0.25
    move_acc_m_s2: float = 1.2
    # slower retries halve the speed down to this before waypoints are tried
    min_move_speed_m_s: float = 0.012
    # lifted waypoint between two calibration poses, above the higher of them
    lift_m: float = 0.10
    # a joint move across the base at the safe height may first draw the TCP in to this
    # distance from the base axis (shorter arc at the gate's TCP speed); 0: never
    transfer_radius_m: float = 0.30
    # joint move at the safe height when no straight line there passes (e.g. across the base)
    joint_speed_rad_s: float = 1.05
    joint_acc_rad_s2: float = 1.4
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
    # LiDAR revolutions recorded per calibration pose (0.1 s each at the C1's 10 Hz). The fast
    # plan (core.calibration_planning.calibration_plan, the default) starts with these and then records as
    # many as the measured line noise needs (core.calibration_schedule); its poses were chosen
    # for 15 (at 10 it needs ~2 more poses, each ~1.2 s of moving, for the same sigma; at 20 the
    # recording outgrows the moves saved). The fixed 20-pose protocol (calibrate(n_poses=20))
    # records this many at every pose: measured there, the median extrinsic error is 0.56 mm
    # with 5 revolutions and 0.40 mm with 10; the end-to-end test records 20
    # (tests/devices/test_end_to_end.py).
    revolutions_per_pose: int = 15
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
    becomes an AcquisitionError naming `what` ("the retreat stopped: ..."). A STOP while the
    robot has a fault says the fault (`explain`)."""
    try:
        yield
    except AcquisitionAborted as exc:
        text = explain(exc, robot)
        if text == str(exc):
            raise
        raise AcquisitionAborted(f"{what} stopped: {text}", partial=exc.partial) from exc
    except AcquisitionError:
        raise
    except Exception as exc:
        stop_robot(robot, exc)
        raise AcquisitionError(f"{what} stopped: {describe_fault(exc)}") from exc


def explain(exc: Exception, robot: Robot | None = None, lidar=None) -> str:
    """`describe_fault(exc)`, except for a STOP pressed while the robot or the LiDAR (`lidar`,
    a devices.interfaces.Lidar) had a fault the phase had not seen yet (a dropped connection is
    noticed within the stale time; a phase planning its next move reads no LiDAR; the operator
    is often quicker): then the fault comes first, since it is what the operator must act on."""
    if isinstance(exc, AcquisitionAborted) and robot is not None:
        try:
            fault = robot.fault()
        except Exception:  # noqa: BLE001 - a robot that cannot say has nothing to add
            fault = None
        if fault is not None:
            return f"{describe_fault(fault)} (then stopped by the operator)"
    if isinstance(exc, AcquisitionAborted) and lidar is not None:
        try:
            error = lidar.stats().error
        except Exception:  # noqa: BLE001 - a LiDAR that cannot say has nothing to add
            error = None
        if error:
            return f"{error} (then stopped by the operator)"
    return describe_fault(exc)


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
