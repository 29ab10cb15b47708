"""Time-stamped captures from the robot and the LiDAR: the calibration routine, the two-sweep
executor, and the move to the pre-contact pose.

All three take the devices through their interfaces (`devices.robot.ur.URRobot`,
`devices.lidar.c1.RPLidarC1`) and every motion through the safety gate
(`devices.safety.SafetyEnvelope`), so they run unchanged on the simulated world and on the
hardware. Nothing here builds a motion the gate has not approved: when the gate refuses a
straight move (a large reorientation over a short distance needs joint speeds it will not
allow), the planner retries slower, then through lifted waypoints, then with a joint move at
a safe height, each segment approved on its own; if nothing passes, the gate's reasons are
reported and the robot does not move.

Captured data goes to the session as it is captured: the calibration capture after every
pose, the sweep capture about once a second while sweeping (by a writer thread, so the loop
that watches STOP and the robot never waits for the disk). An abort, a LiDAR unplug, a
protective stop or a lost robot keeps everything captured so far, marked incomplete.
"""

from __future__ import annotations

import math
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from echogui.core.geometry import make_T
from echogui.core.planning import SweepPath
from echogui.devices.safety import ApprovedMotion, SafetyViolation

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


# ----------------------------------------------------------------------------- small helpers


def _notify(progress: ProgressFn | None, stage: str, fraction: float) -> None:
    if progress is not None:
        progress(stage, float(min(max(fraction, 0.0), 1.0)))


def _stopped(stop: threading.Event | None) -> bool:
    return stop is not None and stop.is_set()


def _stop_robot(robot, cause: BaseException | None = None) -> None:
    """Stop whatever moves. Not when the robot is what was lost: a command to a frozen
    controller would block the error report, and nothing can reach it anyway."""
    from echogui.devices.robot.errors import RobotDisconnected  # noqa: PLC0415

    if isinstance(cause, RobotDisconnected) or isinstance(cause.__cause__ if cause else None, RobotDisconnected):
        return
    try:
        if isinstance(robot.fault(), RobotDisconnected):
            return
        robot.stop()
    except Exception:  # the robot may itself be what failed; the error already says why
        pass


@contextmanager
def _stopping_on_failure(robot, what: str):
    """A motion that fails for any reason but our own (AcquisitionError) stops the robot and
    becomes an AcquisitionError naming `what` ("the retreat stopped: ...")."""
    try:
        yield
    except AcquisitionError:
        raise
    except Exception as exc:
        _stop_robot(robot, exc)
        raise AcquisitionError(f"{what} stopped: {_describe(exc)}") from exc


def _drain(lidar) -> list:
    """Every LiDAR block queued now (raises the driver's error if its reader failed)."""
    blocks = []
    while True:
        b = lidar.read(0.0)
        if b is None:
            return blocks
        blocks.append(b)


def _select(block, mask):
    """The samples of a SampleBlock where mask is true (same type, so callers see blocks)."""
    return type(block)(*(getattr(block, f)[mask] for f in ("t", "angle_deg", "range_m", "quality", "start_flag")))


def _rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude()))


def _duration(m: ApprovedMotion) -> float:
    """Planned duration of an approved motion: a trapezoid over its path length (metres; a
    pure rotation counts radians, as the controller does; joint moves the leading joint)."""
    L = m.length
    if m.kind == "linear" and L < 1e-7:
        L = float(Rotation.from_matrix(m.T_from[:3, :3].T @ m.T_to[:3, :3]).magnitude())
    v, a = m.speed, m.acc
    if L <= 0:
        return 0.0
    if v * v / a >= L:
        return 2.0 * math.sqrt(L / a)
    return L / v + v / a


# ----------------------------------------------------------------------------- planning


def _is_speed_refusal(exc: SafetyViolation) -> bool:
    # The gate words a joint-speed (near-singular) refusal this way; only those improve when
    # slower. Envelope and reach refusals do not, so the ladder stops there.
    return "too fast" in str(exc)


def approve_linear_slowing(envelope, T_from, q_from, T_to, speed, acc, min_speed) -> ApprovedMotion:
    """The gate's approval of a straight move, halving the speed on joint-speed refusals down
    to `min_speed`. Raises the gate's last SafetyViolation."""
    v = float(speed)
    while True:
        try:
            return envelope.approve_linear(T_from, T_to, v, acc, q_from=q_from)
        except SafetyViolation as exc:
            if not _is_speed_refusal(exc) or v <= min_speed * 1.0001:
                raise
            v = max(v / 2.0, min_speed)


def _halfway(T_from: np.ndarray, T_to: np.ndarray) -> np.ndarray:
    """The pose halfway along a straight move (position midpoint, orientation half turned)."""
    R = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_from[:3, :3], T_to[:3, :3]])))([0.5]).as_matrix()[0]
    return make_T(R, 0.5 * (T_from[:3, 3] + T_to[:3, 3]))


def _chain(envelope, T_from, q_from, waypoints, params: AcquisitionParams, allow_joint=()) -> list[ApprovedMotion]:
    """Approve T_from -> waypoints[0] -> ... as straight moves (each with the slower ladder).

    For segment indices in `allow_joint`, a refused straight move may become a joint move to
    any IK solution of the waypoint (nearest first) from which the rest of the chain is
    approved too: the arm may have to change its wrist or elbow branch, which no straight
    line can do. The gate checks the joint move's TCP path as well, and it must not swing
    below the lower of its ends (the envelope does not know the board or its table).
    """
    T = np.asarray(T_from, float)
    q = None if q_from is None else np.asarray(q_from, float)
    for i, W in enumerate(waypoints):
        W = np.asarray(W, float)
        if np.linalg.norm(W[:3, 3] - T[:3, 3]) < 1e-4 and _rotation_deg(T[:3, :3], W[:3, :3]) < 0.05:
            continue
        try:
            m = approve_linear_slowing(envelope, T, q, W, params.move_speed_m_s, params.move_acc_m_s2,
                                       params.min_move_speed_m_s)
        except SafetyViolation as exc:
            if i not in allow_joint:
                raise
            rest = waypoints[i + 1:]
            later = tuple(j - i - 1 for j in allow_joint if j > i)
            reasons = list(exc.reasons)
            for mj in _joint_moves_to(envelope, T, q, W, params, reasons):
                try:
                    return [mj] + _chain(envelope, np.asarray(mj.T_to, float), mj.q_to, rest, params, later)
                except SafetyViolation as exc2:
                    reasons.append(f"after a joint move: {exc2}")
            raise SafetyViolation(reasons) from None
        head = [m]
        return head + _chain(envelope, np.asarray(m.T_to, float), np.asarray(m.q_to, float), waypoints[i + 1:],
                             params, tuple(j - i - 1 for j in allow_joint if j > i))
    return []


def joint_move_peak_tcp_speed(m: ApprovedMotion) -> float:
    """The highest TCP speed (m/s) along an approved joint move at its cruise speed: the
    leading joint turns at `m.speed`, so the path parameter runs at speed / length."""
    L = m.length
    if m.kind != "joint" or L <= 0:
        return 0.0
    dp = np.linalg.norm(np.diff(m.T_path[:, :3, 3], axis=0), axis=1)
    ds = np.maximum(np.diff(m.s), 1e-12)
    return float(np.max(dp / ds)) * m.speed / L


def approve_joint_tcp_capped(envelope, q_from, q_to, params: AcquisitionParams) -> ApprovedMotion:
    """The gate's approval of a joint move at `params.joint_speed_rad_s`, slowed (speed and
    acceleration by the same factor) so that the probe tip never exceeds
    `params.joint_move_tcp_speed_m_s` (default: the gate's own TCP speed limit) anywhere along
    the swing. The gate limits a joint move's joint speeds only; a base rotation at 1 rad/s
    would carry the tip at half a metre a second."""
    w, a = params.joint_speed_rad_s, params.joint_acc_rad_s2
    m = envelope.approve_joint(q_from, q_to, w, a)
    cap = params.joint_move_tcp_speed_m_s or envelope.config.max_tcp_speed_m_s
    peak = joint_move_peak_tcp_speed(m)
    if peak > cap:
        k = cap / peak
        m = envelope.approve_joint(q_from, q_to, w * k, a * k)
    return m


def _joint_moves_to(envelope, T_from, q_from, T_to, params: AcquisitionParams, reasons: list):
    """Approved joint moves from q_from to each IK solution of T_to, nearest first."""
    from echogui.devices.robot import kinematics as kin  # noqa: PLC0415 - only for this fallback

    T_ft = kin.tcp_transform(envelope.config.tcp_offset_m)
    q0 = q_from if q_from is not None else kin.ik_closest(T_from, kin._HOME_SEED, T_ft)
    if q0 is None:
        return
    lo, hi = np.asarray(envelope.config.joint_limits_rad, float).T
    cands = []
    for sol in kin.ik_solutions(T_to, T_ft):
        if not np.all(np.isfinite(sol)):
            continue
        # each joint to its turn nearest q0 that the joint limits allow
        turns = sol[None, :] + 2 * np.pi * np.arange(-2, 3)[:, None]
        dist = np.where((turns >= lo - 1e-9) & (turns <= hi + 1e-9), np.abs(turns - q0), np.inf)
        if np.all(np.isfinite(dist.min(axis=0))):
            cands.append(turns[np.argmin(dist, axis=0), np.arange(6)])
    # The home posture's branch first: the plans (core.planning) are checked on it, so later
    # straight moves are likeliest to pass from there; then the nearest.
    home = np.asarray(kin._HOME_SEED, float)
    cands.sort(key=lambda q1: (float(np.abs(np.angle(np.exp(1j * (q1 - home)))).sum()), float(np.max(np.abs(q1 - q0)))))
    floor = min(T_from[2, 3], T_to[2, 3]) - 0.005
    for q1 in cands:
        try:
            m = approve_joint_tcp_capped(envelope, q0, q1, params)
        except SafetyViolation as exc:
            reasons.append(f"joint move: {exc}")
            continue
        if float(np.min(m.T_path[:, 2, 3])) < floor:
            reasons.append("a joint move there would swing below its end points")
            continue
        yield m


def plan_transfer(envelope, T_from, q_from, T_to, params: AcquisitionParams = AcquisitionParams(),
                  travel_z: float | None = None, approach_m: float = 0.0) -> list[ApprovedMotion]:
    """Approved motions that take the TCP from T_from (joint angles q_from) to T_to.

    Tried in order, first that the gate approves wins:
    1. the straight move, slower on joint-speed refusals;
    2. through one lifted waypoint (halfway, orientation half turned, `lift_m` and then
       2 x `lift_m` above the higher end): the reorientation is spread over more distance;
    3. a route: straight up to the travel height (`travel_z`, default the higher end +
       `lift_m`), across at that height turning to the target orientation (a joint move if no
       straight line passes, e.g. across the robot's base), down to `approach_m` before the
       target along its tool axis, and in along the tool axis.
    Raises PlanRefused with the gate's reasons when none passes.
    """
    T_from, T_to = np.asarray(T_from, float), np.asarray(T_to, float)
    q_from = None if q_from is None else np.asarray(q_from, float)
    reasons: list[str] = []

    def attempt(what, fn):
        try:
            return fn()
        except SafetyViolation as exc:
            reasons.append(f"{what}: {exc}")
            return None

    out = attempt("straight", lambda: _chain(envelope, T_from, q_from, [T_to], params))
    if out is not None:
        return out
    if approach_m <= 0:
        z_top = max(T_from[2, 3], T_to[2, 3])
        for lift in (params.lift_m, 2 * params.lift_m):
            W = _halfway(T_from, T_to)
            W[2, 3] = z_top + lift
            out = attempt(f"via a waypoint {lift * 100:.0f} cm up",
                          lambda W=W: _chain(envelope, T_from, q_from, [W, T_to], params))
            if out is not None:
                return out
    A = T_to.copy()
    A[:3, 3] -= approach_m * T_to[:3, 2]  # back along the tool axis (z_C points into the patient)
    z = max(T_from[2, 3], A[2, 3]) + (params.lift_m if travel_z is None else 0.0)
    if travel_z is not None:
        z = max(z, float(travel_z))
    up = T_from.copy()
    up[2, 3] = z
    across = A.copy()
    across[2, 3] = z
    out = attempt("via the travel height", lambda: _chain(envelope, T_from, q_from, [up, across, A, T_to], params,
                                                          allow_joint=(1,)))
    if out is not None:
        return out
    raise PlanRefused("the safety gate approves no path to the target: " + " | ".join(reasons), reasons)


def _arm_flags(q: np.ndarray) -> tuple[int, int, int]:
    """The UR arm configuration of q: shoulder (wrist centre ahead of or behind the base in
    the arm plane), elbow (sign of sin q3), wrist (sign of sin q5). A straight move keeps
    them; changing one takes a joint move."""
    reach = -0.425 * math.cos(q[1]) - 0.3922 * math.cos(q[1] + q[2])  # UR5e a2, a3
    return (1 if reach >= 0 else -1, 1 if math.sin(q[2]) >= 0 else -1, 1 if math.sin(q[4]) >= 0 else -1)


def _tour_proxy(q_first: np.ndarray, poses, T_ft, params: AcquisitionParams) -> tuple[int, float]:
    """A quick look (IK only, no path checks) at a tour started in joint state q_first:
    (how many hops would need a change of arm configuration or a re-winding joint, i.e. a
    detour, and the summed joint travel). Straight moves track the nearest IK solution, so a
    hop whose nearest solution within the joint limits is in another configuration, or far
    away, is a hop no straight line can make (the tool roll winds up over a tour with the
    scan line yawed ±90 deg, and the wrist's +-2 pi limits end it)."""
    from echogui.devices.robot import kinematics as kin  # noqa: PLC0415

    q = np.asarray(q_first, float)
    flags = _arm_flags(q)
    detours, travel = 0, 0.0
    for T in poses:
        qn = kin.ik_closest(T, q, T_ft)
        if qn is None:
            return len(poses) + 1, np.inf
        dq = float(np.max(np.abs(qn - q)))
        if _arm_flags(qn) != flags or dq > 1.5:
            detours += 1
            flags = _arm_flags(qn)
        travel += dq
        q = qn
    return detours, travel


def _tour_start_candidates(envelope, q_from, T_first, rest, params: AcquisitionParams) -> list[np.ndarray]:
    """Joint states for the first pose of a tour, best first by `_tour_proxy` (fewest
    detours, then the least joint travel including getting there): every IK solution of the
    first pose, each with its joints at the turn nearest q_from and the tool roll (q6) and
    wrist 2 (q4) also one turn either way, within the joint limits."""
    from echogui.devices.robot import kinematics as kin  # noqa: PLC0415

    T_ft = kin.tcp_transform(envelope.config.tcp_offset_m)
    lo, hi = np.asarray(envelope.config.joint_limits_rad, float).T
    q_from = np.asarray(q_from, float)
    scored = []
    for sol in kin.ik_solutions(T_first, T_ft):
        if not np.all(np.isfinite(sol)):
            continue
        base = kin._unwrap_to(sol, q_from)
        for d4 in (0, -1, 1):
            for d6 in (0, -1, 1):
                q1 = base + 2 * np.pi * np.array([0, 0, 0, d4, 0, d6])
                if np.any(q1 < lo - 1e-9) or np.any(q1 > hi + 1e-9):
                    continue
                detours, travel = _tour_proxy(q1, rest, T_ft, params)
                reach = float(np.max(np.abs(q1 - q_from)))
                scored.append((detours, travel + reach, q1))
    scored.sort(key=lambda x: (x[0], x[1]))
    return scored


def plan_calibration_tour(envelope, T_from, q_from, poses, params: AcquisitionParams = AcquisitionParams()
                          ) -> list[list[ApprovedMotion]]:
    """Every transfer of a calibration tour, approved by the gate before the robot moves: one
    list of motions per pose (from the previous pose, the first from T_from / q_from).

    Hop by hop with `plan_transfer`; when that chain needs detours (a hop no straight line can
    make: a change of arm configuration, or the tool roll winding into its joint limit), the
    tour is also planned starting with a joint move into the configurations and joint turns
    that `_tour_start_candidates` predicts to need the fewest; the first such chain without a
    detour is kept, else the one with the shortest planned duration. On the default plan this
    turns two wrist re-windings (~19 s of capped joint moves at a lifted height) into one 4 s
    joint move at the start. Raises PlanRefused (nothing moved) when a hop has no approved
    path."""
    poses = np.asarray(poses, float)
    T_from = np.asarray(T_from, float)
    q_from = None if q_from is None else np.asarray(q_from, float)

    def chain(T, q, targets, first=None, stop_at_detour=False):
        plans = [] if first is None else [first]
        offset = len(plans)
        for k, P in enumerate(targets):
            try:
                ms = plan_transfer(envelope, T, q, P, params)
            except PlanRefused as exc:
                raise PlanRefused(f"no approved path to pose {k + 1 + offset}: {exc}", exc.reasons) from None
            if stop_at_detour and len(ms) > 1:
                return None
            plans.append(ms)
            T, q = np.asarray(ms[-1].T_to, float), np.asarray(ms[-1].q_to, float)
        return plans

    def duration(plans):
        return sum(_duration(m) for ms in plans for m in ms)

    # the straight chain, abandoned at its first detour while alternatives are worth a look
    quick = q_from is not None and len(poses) >= 2
    straight = chain(T_from, q_from, poses, stop_at_detour=quick)
    if straight is not None:
        return straight
    floor = min(T_from[2, 3], poses[0][2, 3]) - 0.005
    found = []
    for _detours, _travel, q1 in _tour_start_candidates(envelope, q_from, poses[0], poses[1:], params)[:4]:
        try:
            mj = approve_joint_tcp_capped(envelope, q_from, q1, params)
        except SafetyViolation:
            continue
        if float(np.min(mj.T_path[:, 2, 3])) < floor:
            continue  # it would swing below its ends (the gate does not know the board's table)
        try:
            alt = chain(np.asarray(mj.T_to, float), np.asarray(mj.q_to, float), poses[1:], first=[mj])
        except PlanRefused:
            continue
        if not any(len(ms) > 1 for ms in alt[1:]):
            return alt  # no detour: a joint move in beats a detour (each >= 3 s) on the way
        found.append(alt)
    found.append(chain(T_from, q_from, poses))  # the straight chain in full, detours and all
    return min(found, key=duration)


# ----------------------------------------------------------------------------- executing


def _execute(robot, motion: ApprovedMotion, stop, params: AcquisitionParams,
             on_tick: Callable[[], None] | None = None) -> None:
    """Run one approved motion and wait for it, calling `on_tick` about every 10 ms.
    STOP stops the robot at once and raises AcquisitionAborted; robot faults propagate."""
    if _stopped(stop):
        raise AcquisitionAborted("stopped by the operator")
    robot.execute(motion)
    deadline = time.monotonic() + params.timeout_factor * _duration(motion) + 5.0
    while True:
        if _stopped(stop):
            _stop_robot(robot)
            raise AcquisitionAborted("stopped by the operator")
        if on_tick is not None:
            on_tick()
        if robot.wait(0.01):
            break
        if time.monotonic() > deadline:
            _stop_robot(robot)
            raise AcquisitionError(f"a motion planned for {_duration(motion):.1f} s did not finish in time")
    # STOP halts the robot from another thread as well as setting the flag: the motion can
    # then end (short of its target) before the loop above sees the flag. That is a stop.
    if _stopped(stop):
        raise AcquisitionAborted("stopped by the operator")
    st = _state_after(robot, time.monotonic())
    if _stopped(stop):
        raise AcquisitionAborted("stopped by the operator")
    if motion.kind == "linear":
        off = float(np.linalg.norm(st.T_B_C[:3, 3] - motion.T_to[:3, 3]))
        if off > params.arrival_tolerance_m:
            raise AcquisitionError(f"the robot stopped {off * 1000:.1f} mm short of the approved target")
    else:
        off = float(np.max(np.abs(np.asarray(st.q) - motion.q_to)))
        if off > params.arrival_tolerance_rad:
            raise AcquisitionError(f"the robot stopped {np.degrees(off):.2f} deg short of the approved joint target")


def _state_after(robot, t_host: float, timeout_s: float = 0.2):
    """The first robot state sampled after host time t_host. The control connection reports
    a finished motion before the receive stream has delivered the final pose, and the next
    motion must be planned from where the robot really is."""
    deadline = time.monotonic() + timeout_s
    while True:
        st = robot.state()
        if st.t_host >= t_host or time.monotonic() > deadline:
            return st
        time.sleep(0.001)


def _run(robot, motions, stop, params, on_tick=None) -> None:
    for m in motions:
        _execute(robot, m, stop, params, on_tick)


def move_to_pose(robot, envelope, T_target, via_clearance_m: float = 0.10, progress: ProgressFn | None = None,
                 stop: threading.Event | None = None, params: AcquisitionParams = AcquisitionParams(),
                 travel_z: float | None = None) -> np.ndarray:
    """Take the TCP to T_target (e.g. the pre-contact pose) by a path inside the envelope:
    straight up to a safe height, across above, down to `via_clearance_m` before the target
    along its tool axis, then in along the axis (along the skin normal for the pre-contact
    pose). Every segment is approved by the gate before the first one moves. The safe height
    is the higher of where the robot is and the approach point, and at least `travel_z`.
    Returns the reached T_B_C. Raises PlanRefused (nothing moved), AcquisitionAborted (STOP)
    or AcquisitionError (a robot fault, with its message)."""
    T_target = np.asarray(T_target, float)
    verdict = envelope.check_pose(T_target)
    if not verdict.ok:
        raise PlanRefused("the target pose is outside the safety envelope: " + "; ".join(verdict.reasons),
                          verdict.reasons)
    st = robot.state()
    T0 = np.asarray(st.T_B_C, float)
    A = T_target.copy()
    A[:3, 3] -= via_clearance_m * T_target[:3, 2]
    z = max(T0[2, 3], A[2, 3], -np.inf if travel_z is None else float(travel_z))
    up, across = T0.copy(), A.copy()
    up[2, 3] = z
    across[2, 3] = z
    try:
        motions = _chain(envelope, T0, st.q, [up, across, A, T_target], params, allow_joint=(1,))
    except SafetyViolation as exc:
        raise PlanRefused(f"the safety gate refuses the path to the target: {exc}", exc.reasons) from None
    total = sum(_duration(m) for m in motions) or 1.0
    done = 0.0
    with _stopping_on_failure(robot, "the move to the target"):
        for i, m in enumerate(motions):
            t0 = done

            def tick(t0=t0, m=m):
                _notify(progress, f"moving: segment {i + 1}/{len(motions)}",
                        (t0 + _duration(m) * robot.progress()) / total)

            _execute(robot, m, stop, params, tick)
            done += _duration(m)
    _notify(progress, "at the target", 1.0)
    return np.asarray(robot.state().T_B_C, float)


# ----------------------------------------------------------------------------- retreat


def retreat_target(clear_envelope, T_from, params: AcquisitionParams = AcquisitionParams(),
                   step_m: float = 0.005) -> tuple[np.ndarray, float] | None:
    """Where a retreat along the tool axis ends: the first pose back along -z_C (out of the
    patient: z_C points into the body) that `clear_envelope` (the gate the next transfer is
    planned with) accepts, plus `retreat_margin_m`, and how far that is (m). (T_from, 0.0)
    when T_from is already clear; None when no pose within `max_retreat_m` is clear, or the
    probe points up (backing out would go down)."""
    T_from = np.asarray(T_from, float)
    if clear_envelope.check_pose(T_from).ok:
        return T_from, 0.0
    back = -T_from[:3, 2]
    if back[2] < -1e-6:
        return None
    T = T_from.copy()
    for d in np.arange(step_m, params.max_retreat_m + 1e-9, step_m):
        T[:3, 3] = T_from[:3, 3] + d * back
        if not clear_envelope.check_pose(T).ok:
            continue
        for dd in (d + params.retreat_margin_m, d):
            if dd > params.max_retreat_m + 1e-9:
                continue
            T[:3, 3] = T_from[:3, 3] + dd * back
            if clear_envelope.check_pose(T).ok:
                return T.copy(), float(dd)
    return None


def plan_retreat(near_envelope, clear_envelope, T_from, q_from,
                 params: AcquisitionParams = AcquisitionParams()) -> ApprovedMotion | None:
    """The approved straight move back along the tool axis to the first pose `clear_envelope`
    accepts (see `retreat_target`), or None when T_from is already clear.

    `near_envelope` approves the move itself: the gate the probe came in with (the scanned
    body surface as the obstacle, `workflow.move.approach_envelope`), since the ordinary gate
    refuses any path that starts inside its body region. Raises PlanRefused (nothing moves)
    with a message for the operator when there is no such pose or the gate refuses the path."""
    target = retreat_target(clear_envelope, T_from, params)
    if target is None:
        raise PlanRefused(f"the probe is near the patient and backing out along its axis does not reach a safe "
                          f"height within {params.max_retreat_m * 100:.0f} cm: move it clear on the pendant")
    T_to, dist = target
    if dist == 0.0:
        return None
    try:
        return near_envelope.approve_linear(np.asarray(T_from, float), T_to, params.retreat_speed_m_s,
                                            params.retreat_acc_m_s2, q_from=q_from)
    except SafetyViolation as exc:
        raise PlanRefused(f"the safety gate refuses the retreat of {dist * 1000:.0f} mm along the probe axis: {exc}",
                          exc.reasons) from None


def retreat(robot, near_envelope, clear_envelope, progress: ProgressFn | None = None,
            stop: threading.Event | None = None, params: AcquisitionParams = AcquisitionParams()) -> float:
    """Back the probe out along its axis until `clear_envelope` accepts where it is (e.g. from
    the pre-contact pose before new sweeps or a calibration). Returns the distance moved (m;
    0 when it was clear already). Raises PlanRefused (nothing moved), AcquisitionAborted
    (STOP) or AcquisitionError (a robot fault)."""
    st = robot.state()
    m = plan_retreat(near_envelope, clear_envelope, st.T_B_C, st.q, params)
    if m is None:
        return 0.0
    dist = float(np.linalg.norm(m.T_to[:3, 3] - m.T_from[:3, 3]))
    stage = f"retreating {dist * 1000:.0f} mm along the probe axis"
    _notify(progress, stage, 0.0)
    with _stopping_on_failure(robot, "the retreat"):
        _execute(robot, m, stop, params, lambda: _notify(progress, stage, robot.progress()))
    _notify(progress, "retreated to a safe height", 1.0)
    return dist


# ----------------------------------------------------------------------------- calibration


def _check_poses_in_envelope(envelope, poses) -> None:
    bad = []
    for k, T in enumerate(poses):
        v = envelope.check_pose(T)
        if not v.ok:
            bad.append(f"pose {k + 1}: {'; '.join(v.reasons)}")
    if bad:
        raise PlanRefused(f"{len(bad)} of {len(poses)} planned poses are outside the safety envelope, "
                          "nothing was moved: " + " | ".join(bad), bad)


def _record_revolutions(robot, lidar, stop, revolutions: int, t_from: float, timeout_s: float):
    """`revolutions` complete LiDAR revolutions measured after t_from (start flag to start
    flag), while watching STOP and robot faults."""
    got, flags = [], 0
    last = time.monotonic()
    while flags < revolutions + 1:
        if _stopped(stop):
            raise AcquisitionAborted("stopped by the operator")
        fault = robot.fault()
        if fault is not None:
            raise fault
        b = lidar.read(0.05)
        now = time.monotonic()
        if b is None:
            if now - last > timeout_s:
                raise AcquisitionError(f"the LiDAR sent no samples for {timeout_s:.0f} s")
            continue
        last = now
        b = _select(b, b.t >= t_from)
        if not len(b.t):
            continue
        if not got and flags == 0:
            first = np.flatnonzero(b.start_flag)
            if not first.size:
                continue
            b = _select(b, np.arange(len(b.t)) >= first[0])
        got.append(b)
        flags += int(np.count_nonzero(b.start_flag))
    cat = {f: np.concatenate([getattr(b, f) for b in got])
           for f in ("t", "angle_deg", "range_m", "quality", "start_flag")}
    end = np.flatnonzero(cat["start_flag"])[revolutions]
    return {k: v[:end] for k, v in cat.items()}


def _held_pose(robot, t0: float, t1: float, params: AcquisitionParams, k: int) -> np.ndarray:
    """The pose the robot reported while recording (the middle sample of the window), after
    checking that it held still."""
    t, T = robot.history.window(t0, t1)
    if len(t) < 2:
        return np.asarray(robot.state().T_B_C, float)
    mid = T[len(T) // 2]
    dp = float(np.max(np.linalg.norm(T[:, :3, 3] - mid[:3, 3], axis=1)))
    rel = np.einsum("ji,njk->nik", mid[:3, :3], T[:, :3, :3])
    dr = float(np.degrees(np.max(Rotation.from_matrix(rel).magnitude())))
    if dp > params.still_tolerance_m or dr > params.still_tolerance_deg:
        raise AcquisitionError(f"the robot moved {dp * 1000:.2f} mm / {dr:.2f} deg while recording pose {k + 1}")
    return np.array(mid)


def calibrate_capture(robot, lidar, envelope, poses: np.ndarray, session=None,
                      progress: ProgressFn | None = None, stop: threading.Event | None = None,
                      params: AcquisitionParams = AcquisitionParams()) -> dict:
    """Visit the K calibration poses, record `revolutions_per_pose` LiDAR revolutions at
    each, and return the contract calibration capture, saved to the session after every pose.

    Before anything moves: the pose set's diversity (core.calibration.check_pose_diversity;
    a degenerate plan raises DegenerateCalibrationError with its findings and advice) and
    every pose against the envelope (PlanRefused). `tcp_poses` are the poses the robot
    reported while recording, not the planned ones.
    """
    from echogui.core.calibration import CalibrationParams, check_pose_diversity
    from echogui.core.errors import DegenerateCalibrationError

    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not np.all(np.isfinite(poses)):
        raise PlanRefused(f"calibration poses must be a finite (K,4,4) array, got shape {poses.shape}")
    cal = params.calibration or CalibrationParams()
    nominal = None if cal.nominal_T_C_L is None else np.asarray(cal.nominal_T_C_L, float)
    report = check_pose_diversity(poses, cal, nominal)
    if not report.ok:
        raise DegenerateCalibrationError(f"calibration plan refused before moving: {report.message()}")
    _check_poses_in_envelope(envelope, poses)
    K = len(poses)
    tcp, idx, ang, rng, qual = [], [], [], [], []

    def arrays():
        if not tcp:
            return None
        return {"tcp_poses": np.stack(tcp), "pose_index": np.concatenate(idx).astype(np.int32),
                "angle_deg": np.concatenate(ang).astype(float), "range_m": np.concatenate(rng).astype(float),
                "quality": np.concatenate(qual).astype(np.uint8)}

    started_scan = not getattr(lidar, "scanning", False)
    k = 0
    _notify(progress, "planning the tour", 0.0)
    try:
        st = robot.state()
        tour = plan_calibration_tour(envelope, st.T_B_C, st.q, poses, params)
    except PlanRefused as exc:
        raise PlanRefused(f"the calibration tour is refused before moving: {exc}", exc.reasons) from exc
    except Exception as exc:
        cls = AcquisitionAborted if isinstance(exc, AcquisitionAborted) else AcquisitionError
        raise cls(f"calibration capture stopped before the first move: {_describe(exc)}") from exc
    try:
        if started_scan:
            lidar.start_scan()
        for k, T in enumerate(poses):
            _notify(progress, f"moving to pose {k + 1}/{K}", k / K)
            st = robot.state()
            motions = tour[k]
            if not _starts_at(motions[0], st):  # not where the plan expected it: plan from here
                motions = plan_transfer(envelope, st.T_B_C, st.q, T, params)
            _run(robot, motions, stop, params, on_tick=lambda: _drain(lidar))
            t_settle = time.monotonic() + params.settle_s
            while time.monotonic() < t_settle:
                if _stopped(stop):
                    raise AcquisitionAborted("stopped by the operator")
                _drain(lidar)
                time.sleep(0.01)
            _notify(progress, f"recording pose {k + 1}/{K}", (k + 0.5) / K)
            rec = _record_revolutions(robot, lidar, stop, params.revolutions_per_pose, t_settle,
                                      params.lidar_timeout_s)
            tcp.append(_held_pose(robot, rec["t"][0], rec["t"][-1], params, k))
            n = len(rec["t"])
            idx.append(np.full(n, k, np.int32))
            ang.append(rec["angle_deg"])
            rng.append(rec["range_m"])
            qual.append(rec["quality"])
            if session is not None:
                session.save_calibration_capture(arrays())
        _notify(progress, "calibration capture complete", 1.0)
        return arrays()
    except PlanRefused as exc:
        _stop_robot(robot)
        exc.partial = session is not None and bool(tcp)
        raise PlanRefused(f"at pose {k + 1}/{K}: {exc}" + _kept(tcp, K, exc.partial), exc.reasons) from exc
    except Exception as exc:
        _stop_robot(robot, exc)
        saved = session is not None and bool(tcp)
        cls = AcquisitionAborted if isinstance(exc, AcquisitionAborted) else AcquisitionError
        raise cls(f"calibration capture stopped at pose {k + 1}/{K}: {_describe(exc)}" + _kept(tcp, K, saved),
                  partial=saved) from exc
    finally:
        if started_scan:
            _safe_stop_scan(lidar)


def _starts_at(m: ApprovedMotion, st, tol_m: float = 1e-4, tol_rad: float = 1e-3) -> bool:
    """Whether an approval planned ahead starts where the robot is (pose and joints)."""
    return bool(np.linalg.norm(np.asarray(st.T_B_C)[:3, 3] - m.T_from[:3, 3]) <= tol_m
                and np.max(np.abs(np.asarray(st.q, float) - m.q_from)) <= tol_rad)


def _kept(tcp, K, saved) -> str:
    return f" ({len(tcp)} of {K} poses captured" + (", saved)" if saved else ")")


# ----------------------------------------------------------------------------- sweeps


class _SweepWriter:
    """Saves the latest snapshot of the sweep capture (marked incomplete) on its own thread,
    so the loop that watches STOP and the robot never waits for the disk. `close()` drops
    what is pending and waits for a save in progress, so the caller's final save is the last
    word; a failed save is kept in `error` and raised by `check()`."""

    def __init__(self, session, build):
        self.session, self.build = session, build
        self._pending = None
        self._cv = threading.Condition()
        self._closed = False
        self.error: Exception | None = None
        self.saves = 0
        self._thread = None
        if session is not None:
            self._thread = threading.Thread(target=self._loop, name="sweep-writer", daemon=True)
            self._thread.start()

    def submit(self, snapshot) -> None:
        if self._thread is None:
            return
        with self._cv:
            self._pending = snapshot
            self._cv.notify()

    def _loop(self):
        while True:
            with self._cv:
                while self._pending is None and not self._closed:
                    self._cv.wait()
                snap, self._pending = self._pending, None
                if self._closed:  # the caller's final save supersedes anything pending
                    return
            try:
                a = self.build(*snap)
                if a is not None:
                    self.session.save_sweep_capture(a, complete=False)
                    self.saves += 1
            except Exception as exc:  # reported to the sweep loop by check()
                self.error = exc

    def check(self):
        if self.error is not None:
            raise AcquisitionError(f"cannot save the sweep capture: {self.error}")

    def close(self, timeout_s: float = 10.0) -> None:
        if self._thread is None:
            return
        with self._cv:
            self._closed = True
            self._pending = None
            self._cv.notify_all()
        self._thread.join(timeout_s)
        self._thread = None


def _sweep_arrays(robot, blocks, windows):
    """The contract sweep capture from (block, sweep index) pairs and the sweep windows; the
    robot stream is the history over each window (±50 ms), in time order."""
    if not blocks or not windows:
        return None
    rts, rTs, last = [], [], -np.inf
    for t0, t1 in windows:
        t, T = robot.history.window(t0 - 0.05, t1 + 0.05)
        keep = t > last
        if keep.any():
            rts.append(t[keep])
            rTs.append(T[keep])
            last = float(t[keep][-1])
    if not rts or sum(len(t) for t in rts) < 2:
        return None

    def cat(name):
        return np.concatenate([getattr(b, name) for b, _ in blocks])

    return {"robot_t": np.concatenate(rts).astype(float), "robot_tcp_poses": np.concatenate(rTs).astype(float),
            "lidar_t": cat("t").astype(float), "angle_deg": cat("angle_deg").astype(float),
            "range_m": cat("range_m").astype(float), "quality": cat("quality").astype(np.uint8),
            "sweep_index": np.concatenate([np.full(len(b.t), i, np.int8) for b, i in blocks])}


def check_sweep_paths(envelope, paths, params: AcquisitionParams = AcquisitionParams()) -> None:
    """Every sweep through the gate before anything moves (from the arm's usual branch; the
    sweep is approved again from the robot's actual joints when it starts). PlanRefused lists
    each refusal."""
    bad = []
    for i, p in enumerate(paths):
        if not (np.isfinite(p.speed_m_s) and p.speed_m_s > 0):
            bad.append(f"sweep {i + 1}: speed must be positive, got {p.speed_m_s}")
            continue
        try:
            envelope.approve_linear(p.T_start, p.T_end, p.speed_m_s, params.sweep_acc_m_s2)
        except SafetyViolation as exc:
            bad.append(f"sweep {i + 1}: {exc}")
    if bad:
        raise PlanRefused("the safety gate refuses the sweep plan, nothing was moved: " + " | ".join(bad), bad)


def _plan_sweep_start(envelope, st, path: SweepPath, params: AcquisitionParams):
    """(approved transfer to where the sweep starts, that start, its end). With
    `sweep_from_either_end` the sweep runs from whichever end of its line the robot reaches
    sooner (the planned transfer durations): the second sweep then starts where the first
    ended instead of travelling back over the chest, and the first starts at the end that a
    straight move from the board reaches. It is the same line either way, so the same
    approval, and it is approved again from the robot's joints before it runs. PlanRefused
    when neither end can be reached."""
    a, b = np.asarray(path.T_start, float), np.asarray(path.T_end, float)
    options, refusals = [], []
    for T_first, T_last in ((a, b), (b, a)) if params.sweep_from_either_end else ((a, b),):
        try:
            ms = plan_transfer(envelope, st.T_B_C, st.q, T_first, params)
        except PlanRefused as exc:
            refusals.append(exc)
            continue
        options.append((sum(_duration(m) for m in ms), ms, T_first, T_last))
    if not options:
        raise refusals[0]
    _t, ms, T_first, T_last = min(options, key=lambda o: o[0])
    return ms, T_first, T_last


def sweep_capture(robot, lidar, envelope, paths: list[SweepPath], session=None,
                  progress: ProgressFn | None = None, stop: threading.Event | None = None,
                  on_samples: Callable[[object, int], None] | None = None,
                  params: AcquisitionParams = AcquisitionParams()) -> tuple[dict, bool]:
    """Run the linear sweeps, recording LiDAR samples only while a sweep moves. Each runs
    along its planned line, from the end the robot reaches sooner
    (`params.sweep_from_either_end`): the second sweep starts where the first ended.

    Returns (capture arrays, complete=True). On STOP, a robot fault, a lost robot or LiDAR,
    the robot is stopped, the capture so far is saved marked incomplete and an
    AcquisitionError (AcquisitionAborted for STOP) says what happened and what was kept
    (`partial`). `on_samples(block, sweep_index)` gets every recorded LiDAR block as it
    arrives (live display); it runs on this thread, so it must be quick.
    """
    paths = list(paths)
    if not paths:
        raise PlanRefused("no sweep paths given")
    check_sweep_paths(envelope, paths, params)
    blocks: list[tuple[object, int]] = []
    windows: list[tuple[float, float]] = []
    writer = _SweepWriter(session, lambda b, w: _sweep_arrays(robot, b, w))
    started_scan = not getattr(lidar, "scanning", False)
    n = len(paths)
    i = 0
    where = ["before the first sweep"]
    try:
        if started_scan:
            lidar.start_scan()
        for i, path in enumerate(paths):
            where[0] = f"moving to the start of sweep {i + 1}/{n}"
            _notify(progress, where[0], i / n)
            st = robot.state()
            transfer, T_first, T_last = _plan_sweep_start(envelope, st, path, params)
            _run(robot, transfer, stop, params, on_tick=lambda: _drain(lidar))
            t_settle = time.monotonic() + params.sweep_settle_s
            while time.monotonic() < t_settle:
                if _stopped(stop):
                    raise AcquisitionAborted("stopped by the operator")
                _drain(lidar)
                time.sleep(0.005)
            _drain(lidar)  # what the LiDAR saw before the sweep is not part of it
            st = robot.state()
            try:
                m = envelope.approve_linear(st.T_B_C, T_last, path.speed_m_s, params.sweep_acc_m_s2, q_from=st.q)
            except SafetyViolation as exc:
                raise PlanRefused(f"the safety gate refuses sweep {i + 1} from where the robot is: {exc}",
                                  exc.reasons) from None
            where[0] = f"during sweep {i + 1}/{n}"
            t0 = time.monotonic()
            windows.append((t0, t0))
            last_save = [t0]

            def tick(i=i, t0=t0):
                now = time.monotonic()
                for b in _drain(lidar):
                    b = _select(b, b.t >= t0)
                    if len(b.t):
                        blocks.append((b, i))
                        if on_samples is not None:
                            on_samples(b, i)
                windows[-1] = (t0, now)
                writer.check()
                if now - last_save[0] >= params.save_interval_s:
                    writer.submit((list(blocks), list(windows)))
                    last_save[0] = now
                _notify(progress, f"sweep {i + 1}/{n}", (i + robot.progress()) / n)

            _execute(robot, m, stop, params, tick)
            t1 = time.monotonic()
            windows[-1] = (t0, t1)
            for b in _drain(lidar):
                b = _select(b, (b.t >= t0) & (b.t <= t1))
                if len(b.t):
                    blocks.append((b, i))
                    if on_samples is not None:
                        on_samples(b, i)
        writer.close()
        writer.check()
        # the robot stream must cover the last samples of the last sweep (and its 50 ms margin)
        _state_after(robot, windows[-1][1] + 0.05)
        arrays = _sweep_arrays(robot, blocks, windows)
        if arrays is None:
            raise AcquisitionError("the sweeps recorded no LiDAR samples")
        if session is not None:
            session.save_sweep_capture(arrays, complete=True)
        _notify(progress, "sweeps complete", 1.0)
        return arrays, True
    except Exception as exc:
        _stop_robot(robot, exc)
        writer.close()
        saved = False
        note = ""
        try:
            a = _sweep_arrays(robot, blocks, windows)
            if session is not None and a is not None:
                session.save_sweep_capture(a, complete=False)
                saved = True
        except Exception as save_exc:  # say so: the operator must know the data is not on disk
            note = f" (saving failed: {save_exc})"
        count = sum(len(b.t) for b, _ in blocks)
        kept = (f"the {count} samples captured so far are saved, marked incomplete" if saved
                else f"nothing was saved{note}" if count == 0 or session is None
                else f"the {count} samples captured were not saved{note}")
        msg = f"sweeps stopped {where[0]}: {_describe(exc)}; {kept}"
        if isinstance(exc, PlanRefused) and not blocks:
            raise PlanRefused(msg, exc.reasons) from exc
        cls = AcquisitionAborted if isinstance(exc, AcquisitionAborted) else AcquisitionError
        raise cls(msg, partial=saved) from exc
    finally:
        writer.close()
        if started_scan:
            _safe_stop_scan(lidar)


def _describe(exc: Exception) -> str:
    """One line for the operator: what happened and what to do."""
    from echogui.devices.robot.errors import EmergencyStop, ProtectiveStop, RobotDisconnected  # noqa: PLC0415

    if isinstance(exc, ProtectiveStop):
        return (f"{exc}; the robot stopped and the sweep was aborted (clear the cause, recover the "
                "protective stop, repeat the sweeps)")
    if isinstance(exc, EmergencyStop):
        return f"{exc}; release the emergency stop, power the robot on again and repeat the sweeps"
    if isinstance(exc, RobotDisconnected):
        return f"{exc}; the connection to the robot was lost, check the network cable and the controller"
    return str(exc)


def _safe_stop_scan(lidar) -> None:
    try:
        lidar.stop_scan()
    except Exception:  # an unplugged LiDAR cannot be stopped; the error is already raised
        pass
