"""Gated motion: plans the safety gate approves before anything moves, their execution with
STOP and fault handling, the move to a target pose (the pre-contact pose), and the retreat
along the probe axis from near the body.

Nothing here builds a motion the gate has not approved: when the gate refuses a straight move
(a large reorientation over a short distance needs joint speeds it will not allow), the
planner retries slower, then through lifted waypoints, then with a joint move at a safe
height, each segment approved on its own; if nothing passes, the gate's reasons are reported
and the robot does not move.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from echogui.core import kinematics as kin
from echogui.core.geometry import make_T
from echogui.devices.acquisition import (AcquisitionAborted, AcquisitionError, AcquisitionParams, PlanRefused,
                                         ProgressFn, is_stopped, notify, stop_robot, stopping_on_failure)
from echogui.devices.interfaces import Robot
from echogui.devices.safety import ApprovedMotion, SafetyEnvelope, SafetyViolation


def _rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude()))


def planned_duration(m: ApprovedMotion) -> float:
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


def _is_speed_refusal(exc: SafetyViolation) -> bool:
    # The gate words a joint-speed (near-singular) refusal this way; only those improve when
    # slower. Envelope and reach refusals do not, so the ladder stops there.
    return "too fast" in str(exc)


def approve_linear_slowing(envelope: SafetyEnvelope, T_from, q_from, T_to, speed, acc, min_speed) -> ApprovedMotion:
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


def _chain(envelope: SafetyEnvelope, T_from, q_from, waypoints, params: AcquisitionParams,
           allow_joint=()) -> list[ApprovedMotion]:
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


def approve_joint_tcp_capped(envelope: SafetyEnvelope, q_from, q_to, params: AcquisitionParams) -> ApprovedMotion:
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


def _joint_moves_to(envelope: SafetyEnvelope, T_from, q_from, T_to, params: AcquisitionParams, reasons: list):
    """Approved joint moves from q_from to each IK solution of T_to, nearest first."""
    T_ft = kin.tcp_transform(envelope.config.tcp_offset_m)
    q0 = q_from if q_from is not None else kin.ik_closest(T_from, kin.HOME_Q, T_ft)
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
    home = np.asarray(kin.HOME_Q, float)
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


def plan_transfer(envelope: SafetyEnvelope, T_from, q_from, T_to, params: AcquisitionParams = AcquisitionParams(),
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


def _tour_proxy(q_first: np.ndarray, poses, T_ft, params: AcquisitionParams) -> tuple[int, float]:
    """A quick look (IK only, no path checks) at a tour started in joint state q_first:
    (how many hops would need a change of arm configuration or a re-winding joint, i.e. a
    detour, and the summed joint travel). Straight moves track the nearest IK solution, so a
    hop whose nearest solution within the joint limits is in another configuration, or far
    away, is a hop no straight line can make (the tool roll winds up over a tour with the
    scan line yawed ±90 deg, and the wrist's +-2 pi limits end it)."""
    q = np.asarray(q_first, float)
    flags = kin.arm_configuration(q)
    detours, travel = 0, 0.0
    for T in poses:
        qn = kin.ik_closest(T, q, T_ft)
        if qn is None:
            return len(poses) + 1, np.inf
        dq = float(np.max(np.abs(qn - q)))
        if kin.arm_configuration(qn) != flags or dq > 1.5:
            detours += 1
            flags = kin.arm_configuration(qn)
        travel += dq
        q = qn
    return detours, travel


def _tour_start_candidates(envelope: SafetyEnvelope, q_from, T_first, rest,
                           params: AcquisitionParams) -> list[np.ndarray]:
    """Joint states for the first pose of a tour, best first by `_tour_proxy` (fewest
    detours, then the least joint travel including getting there): every IK solution of the
    first pose, each with its joints at the turn nearest q_from and the tool roll (q6) and
    wrist 2 (q4) also one turn either way, within the joint limits."""
    T_ft = kin.tcp_transform(envelope.config.tcp_offset_m)
    lo, hi = np.asarray(envelope.config.joint_limits_rad, float).T
    q_from = np.asarray(q_from, float)
    scored = []
    for sol in kin.ik_solutions(T_first, T_ft):
        if not np.all(np.isfinite(sol)):
            continue
        base = kin.unwrap_to(sol, q_from)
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


def plan_calibration_tour(envelope: SafetyEnvelope, T_from, q_from, poses,
                          params: AcquisitionParams = AcquisitionParams()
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
        return sum(planned_duration(m) for ms in plans for m in ms)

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


def execute_motion(robot: Robot, motion: ApprovedMotion, stop: threading.Event | None, params: AcquisitionParams,
             on_tick: Callable[[], None] | None = None) -> None:
    """Run one approved motion and wait for it, calling `on_tick` about every 10 ms.
    STOP stops the robot at once and raises AcquisitionAborted; robot faults propagate."""
    if is_stopped(stop):
        raise AcquisitionAborted("stopped by the operator")
    robot.execute(motion)
    deadline = time.monotonic() + params.timeout_factor * planned_duration(motion) + 5.0
    while True:
        if is_stopped(stop):
            stop_robot(robot)
            raise AcquisitionAborted("stopped by the operator")
        if on_tick is not None:
            on_tick()
        if robot.wait(0.01):
            break
        if time.monotonic() > deadline:
            stop_robot(robot)
            raise AcquisitionError(f"a motion planned for {planned_duration(motion):.1f} s did not finish in time")
    # STOP halts the robot from another thread as well as setting the flag: the motion can
    # then end (short of its target) before the loop above sees the flag. That is a stop.
    if is_stopped(stop):
        raise AcquisitionAborted("stopped by the operator")
    st = state_after(robot, time.monotonic())
    if is_stopped(stop):
        raise AcquisitionAborted("stopped by the operator")
    if motion.kind == "linear":
        off = float(np.linalg.norm(st.T_B_C[:3, 3] - motion.T_to[:3, 3]))
        if off > params.arrival_tolerance_m:
            raise AcquisitionError(f"the robot stopped {off * 1000:.1f} mm short of the approved target")
    else:
        off = float(np.max(np.abs(np.asarray(st.q) - motion.q_to)))
        if off > params.arrival_tolerance_rad:
            raise AcquisitionError(f"the robot stopped {np.degrees(off):.2f} deg short of the approved joint target")


def state_after(robot: Robot, t_host: float, timeout_s: float = 0.2):
    """The first robot state sampled after host time t_host. The control connection reports
    a finished motion before the receive stream has delivered the final pose, and the next
    motion must be planned from where the robot really is."""
    deadline = time.monotonic() + timeout_s
    while True:
        st = robot.state()
        if st.t_host >= t_host or time.monotonic() > deadline:
            return st
        time.sleep(0.001)


def run_motions(robot: Robot, motions, stop: threading.Event | None, params, on_tick=None) -> None:
    for m in motions:
        execute_motion(robot, m, stop, params, on_tick)


def starts_at(m: ApprovedMotion, st, tol_m: float = 1e-4, tol_rad: float = 1e-3) -> bool:
    """Whether an approval planned ahead starts where the robot is (pose and joints)."""
    return bool(np.linalg.norm(np.asarray(st.T_B_C)[:3, 3] - m.T_from[:3, 3]) <= tol_m
                and np.max(np.abs(np.asarray(st.q, float) - m.q_from)) <= tol_rad)


def move_to_pose(robot: Robot, envelope: SafetyEnvelope, T_target, via_clearance_m: float = 0.10,
                 progress: ProgressFn | None = None,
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
    total = sum(planned_duration(m) for m in motions) or 1.0
    done = 0.0
    with stopping_on_failure(robot, "the move to the target"):
        for i, m in enumerate(motions):
            t0 = done

            def tick(t0=t0, m=m):
                notify(progress, f"moving: segment {i + 1}/{len(motions)}",
                        (t0 + planned_duration(m) * robot.progress()) / total)

            execute_motion(robot, m, stop, params, tick)
            done += planned_duration(m)
    notify(progress, "at the target", 1.0)
    return np.asarray(robot.state().T_B_C, float)


def retreat_target(clear_envelope: SafetyEnvelope, T_from, params: AcquisitionParams = AcquisitionParams(),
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


def plan_retreat(near_envelope: SafetyEnvelope, clear_envelope: SafetyEnvelope, T_from, q_from,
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


def retreat(robot: Robot, near_envelope: SafetyEnvelope, clear_envelope: SafetyEnvelope,
            progress: ProgressFn | None = None,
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
    notify(progress, stage, 0.0)
    with stopping_on_failure(robot, "the retreat"):
        execute_motion(robot, m, stop, params, lambda: notify(progress, stage, robot.progress()))
    notify(progress, "retreated to a safe height", 1.0)
    return dist
