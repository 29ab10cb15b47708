"""Gated motion through the real protocols: plans checked by the safety gate before anything
moves (slower, lifted, over-the-top alternatives), joint moves under the TCP speed limit, the
retreat along the probe axis, the move to the pre-contact pose, and STOP."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from echogui.core import calibration_planning, planning
from echogui.core.geometry import make_T
from echogui.devices import acquisition as acq
from echogui.devices import motion
from echogui.devices.robot import kinematics as kin
from echogui.devices.safety import SafetyEnvelope, SafetyViolation, verify_approved
from scipy.spatial.transform import Rotation

from acquisition_helpers import LAYOUT, chained, still

# One xdist worker for the live-world tests (see tests/gui/test_flow.py).
pytestmark = [pytest.mark.usefixtures("no_leaked_threads"), pytest.mark.xdist_group("live_world")]

T_FT = kin.tcp_transform()


@pytest.fixture
def gate(cell_config):
    """The work cell's gate without a world (planning only)."""
    return SafetyEnvelope(cell_config())


def test_a_transfer_the_gate_refuses_is_retried_slower_then_via_waypoints(gate, fast):
    poses = calibration_planning.calibration_poses(LAYOUT.board_T_B, n=20, seed=0)
    slow = deep = None
    for k in range(len(poses) - 1):
        a, b = poses[k], poses[k + 1]
        for q in (kin.ik_solutions(a, T_FT)):
            if not (np.all(np.isfinite(q)) and kin.within_joint_limits(q)):
                continue
            try:
                gate.approve_linear(a, b, fast.move_speed_m_s, fast.move_acc_m_s2, q_from=q)
                continue
            except SafetyViolation as exc:
                assert "too fast" in str(exc)
            try:
                gate.approve_linear(a, b, fast.min_move_speed_m_s, fast.move_acc_m_s2, q_from=q)
                slow = slow or (a, b, q)
            except SafetyViolation:
                deep = deep or (a, b, q)
        if slow and deep:
            break
    assert slow and deep, "the default tour no longer has a move the gate refuses at transfer speed"
    a, b, q = slow
    ms = motion.plan_transfer(gate, a, q, b, fast)
    chained(gate, ms, a, b)
    assert len(ms) == 1 and ms[0].speed < fast.move_speed_m_s  # slower, same straight line
    a, b, q = deep
    ms = motion.plan_transfer(gate, a, q, b, fast)
    chained(gate, ms, a, b)
    assert len(ms) > 1  # no straight line at any speed: through waypoints
    # the waypoints are lifted: the path rises above both ends
    assert max(m.T_path[:, 2, 3].max() for m in ms) > max(a[2, 3], b[2, 3]) + 0.05


def test_a_target_outside_the_envelope_is_refused_with_the_gates_reasons(gate, fast):
    a = calibration_planning.calibration_poses(LAYOUT.board_T_B, n=20, seed=0)[0]
    into_chest = make_T(kin.tool_down_rotation(), planning.chest_region(LAYOUT).center_B - [0, 0, 0.05])
    with pytest.raises(acq.PlanRefused, match="body region") as e:
        motion.plan_transfer(gate, a, None, into_chest, fast)
    assert e.value.reasons and not e.value.partial


def test_joint_moves_never_carry_the_tip_faster_than_the_gates_tcp_limit(gate):
    """The gate bounds a joint move's joint speeds only; the planner also keeps the probe tip
    under the gate's TCP speed limit along the swing (here: from the board across the base to
    the first sweep, where 1 rad/s on the base would carry the tip at ~0.5 m/s)."""
    params = acq.AcquisitionParams()
    pose = calibration_planning.calibration_poses(LAYOUT.board_T_B, n=20, seed=0)[0]
    sweep = planning.sweep_paths(planning.chest_region(LAYOUT), planning.NOMINAL_T_C_L)[0]
    ms = motion.plan_transfer(gate, pose, None, sweep.T_start, params)
    chained(gate, ms, pose, sweep.T_start)
    joints = [m for m in ms if m.kind == "joint"]
    assert joints, [m.kind for m in ms]
    cap = gate.config.max_tcp_speed_m_s
    for m in joints:
        assert motion.joint_move_peak_tcp_speed(m) <= cap + 1e-9
        uncapped = gate.approve_joint(m.q_from, m.q_to, params.joint_speed_rad_s, params.joint_acc_rad_s2)
        assert motion.joint_move_peak_tcp_speed(uncapped) > cap  # the cap is what slowed it
        assert m.speed < params.joint_speed_rad_s
    # the peak is measured on the sampled path: finite differences at the cruise speed
    m = joints[0]
    v = np.linalg.norm(np.diff(m.T_path[:, :3, 3], axis=0), axis=1) / np.diff(m.s) * m.speed / m.length
    assert v.max() == pytest.approx(motion.joint_move_peak_tcp_speed(m))


def _near_body(cell_config):
    """(the approach gate with a scanned chest surface as its obstacle, a pre-contact-like pose
    5 cm off that surface, tilted 20 deg) - where the ordinary gate refuses everything."""
    import dataclasses

    c = planning.chest_region(LAYOUT)
    g = np.linspace(-0.15, 0.15, 31)
    x, y = np.meshgrid(g, g)
    skin_z = LAYOUT.T_B_bed[2, 3] + 0.22
    surface = np.c_[c.center_B[0] + x.ravel(), c.center_B[1] + y.ravel(), np.full(x.size, skin_z)]
    near = SafetyEnvelope(dataclasses.replace(cell_config(), body_box_min_m=None, body_box_max_m=None))
    near.update_obstacles(surface)
    R = Rotation.from_rotvec(np.radians(20.0) * np.array([0.0, 1.0, 0.0])).as_matrix() @ kin.tool_down_rotation()
    n = -R[:, 2]  # the outward normal the probe looks along
    T = make_T(R, np.array([c.center_B[0] + 0.08, c.center_B[1], skin_z]) + 0.05 * n)
    return near, T


def test_retreat_from_the_precontact_pose_backs_out_along_the_probe_axis(gate, cell_config):
    near, T_pre = _near_body(cell_config)
    assert near.check_pose(T_pre).ok and not gate.check_pose(T_pre).ok
    sweep = planning.sweep_paths(planning.chest_region(LAYOUT), planning.NOMINAL_T_C_L)[0]
    # the bug: from there the gate refuses any transfer to a new sweep
    with pytest.raises(acq.PlanRefused, match="body region"):
        motion.plan_transfer(gate, T_pre, None, sweep.T_start, acq.AcquisitionParams())
    params = acq.AcquisitionParams()
    m = motion.plan_retreat(near, gate, T_pre, None, params)
    verify_approved(m)
    assert m.kind == "linear" and m.speed == params.retreat_speed_m_s
    # straight back along -z_C (out of the patient), orientation unchanged
    d = m.T_path[:, :3, 3] - T_pre[:3, 3]
    along = d @ -T_pre[:3, 2]
    assert np.linalg.norm(d - along[:, None] * -T_pre[:3, 2], axis=1).max() < 1e-9
    assert np.all(np.diff(along) >= 0) and along[-1] > 0.01
    np.testing.assert_allclose(m.T_path[:, :3, :3], np.broadcast_to(T_pre[:3, :3], m.T_path[:, :3, :3].shape),
                               atol=1e-9)
    # it ends where the ordinary gate accepts the pose, and not far beyond (margin + one step)
    assert gate.check_pose(m.T_to).ok
    short = T_pre.copy()
    short[:3, 3] -= (along[-1] - params.retreat_margin_m - 0.006) * T_pre[:3, 2]
    assert not gate.check_pose(short).ok
    # and from there the transfer to the sweep passes
    ms = motion.plan_transfer(gate, m.T_to, m.q_to, sweep.T_start, params)
    chained(gate, ms, m.T_to, sweep.T_start)
    # nothing to do when the pose is clear already
    assert motion.plan_retreat(near, gate, sweep.T_start, None, params) is None


def test_a_retreat_the_gate_cannot_approve_is_refused_with_a_message(gate, cell_config):
    near, T_pre = _near_body(cell_config)
    # checked against the ordinary gate, the path starts inside its body region: refused
    with pytest.raises(acq.PlanRefused, match="refuses the retreat") as e:
        motion.plan_retreat(gate, gate, T_pre, None, acq.AcquisitionParams())
    assert e.value.reasons and not e.value.partial
    # a probe pointing up cannot back out upward
    up = T_pre.copy()
    up[:3, :3] = up[:3, :3] @ Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix()
    with pytest.raises(acq.PlanRefused, match="pendant"):
        motion.plan_retreat(near, gate, up, None, acq.AcquisitionParams())


def _precontact_target():
    """A pre-contact pose over the left chest: tool tilted 20 deg, its tip 4 cm above the
    chest envelope's top (the gate's clearance is 3 cm)."""
    c = planning.chest_region(LAYOUT)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(np.radians(20.0) * np.array([0.0, 1.0, 0.0])).as_matrix() @ kin.tool_down_rotation()
    return make_T(R, c.center_B + 0.08 * c.left_axis + [0.0, 0.02, 0.04])


def test_move_to_pose_stays_inside_the_envelope_and_ends_along_the_normal(robot, envelope, fast):
    target = _precontact_target()
    seen = []
    t0 = time.monotonic()
    reached = motion.move_to_pose(robot, envelope, target, via_clearance_m=0.10,
                               progress=lambda s, f: seen.append(f), params=fast)
    t1 = time.monotonic()
    assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 0.001
    assert np.degrees(np.arccos(np.clip((np.trace(reached[:3, :3].T @ target[:3, :3]) - 1) / 2, -1, 1))) < 0.1
    t, T = robot.history.window(t0, t1)
    p = T[:, :3, 3]
    assert envelope.contains_positions(p[:: max(1, len(p) // 400)]).all()  # an independent look at the path
    # the last 10 cm run along the target's tool axis (the skin normal), not across the chest
    near = np.linalg.norm(p - target[:3, 3], axis=1) < 0.095
    off_axis = np.linalg.norm(np.cross(p[near] - target[:3, 3], target[:3, 2]), axis=1)
    assert near.sum() > 20 and off_axis.max() < 0.001
    assert seen and seen[-1] == 1.0 and max(seen) <= 1.0


def test_stop_stops_the_robot_at_once(robot, envelope, fast):
    stop = threading.Event()
    marks = {}

    def progress(stage, fraction):
        # STOP from the callback: the same thread, so the timing is deterministic
        if "t0" not in marks:
            marks["t0"] = time.monotonic()
        elif time.monotonic() - marks["t0"] > 0.8 and not stop.is_set():
            marks["speed"] = float(np.linalg.norm(robot.state().tcp_speed[:3]))
            marks["stop"] = time.monotonic()
            stop.set()

    with pytest.raises(acq.AcquisitionAborted, match="stopped by the operator"):
        motion.move_to_pose(robot, envelope, _precontact_target(), progress=progress, stop=stop, params=fast)
    raised = time.monotonic()
    assert marks["speed"] > 0.05  # it was moving when STOP came
    time.sleep(0.5)
    t, T = robot.history.window(marks["stop"], time.monotonic())
    p = T[:, :3, 3]
    moving = np.flatnonzero(np.linalg.norm(p - p[-1], axis=1) > 1e-5)
    t_still = t[moving[-1] + 1] if moving.size else t[0]
    # Robot side: the stop command reaches the controller within a control-loop tick and the
    # stopL ramp (10 m/s² from 0.25 m/s) takes 25 ms and ~3 mm; the bounds leave room for a
    # 2-core machine loaded by other jobs (latencies of 0.1-0.4 s have been seen there).
    assert t_still - marks["stop"] < 0.3, f"still moving {t_still - marks['stop']:.3f} s after STOP"
    assert np.linalg.norm(p - p[0], axis=1).max() < 0.03
    assert raised - marks["stop"] < 0.5
    assert still(robot) < 1e-5


def test_a_stop_pressed_after_a_fault_the_phase_had_not_seen_names_the_fault(robot, world):
    """The operator is often quicker than a dropped connection's stale time: the message must
    still say what happened to the robot, not only that STOP was pressed."""
    aborted = acq.AcquisitionAborted("stopped by the operator")
    assert acq.explain(aborted, robot) == "stopped by the operator"  # a healthy robot: the stop is all
    assert world.command("pstop") == "ok"
    deadline = time.monotonic() + 5.0
    while robot.fault() is None:
        assert time.monotonic() < deadline, "the protective stop was never reported"
        time.sleep(0.01)
    with pytest.raises(acq.AcquisitionAborted) as ei:
        with acq.stopping_on_failure(robot, "the move to the target"):
            raise aborted
    text = str(ei.value)
    assert text.startswith("the move to the target stopped: ") and "protective stop" in text.lower()
    assert text.endswith("(then stopped by the operator)") and "\n" not in text


def test_a_stop_pressed_after_the_lidar_failed_names_the_lidar():
    """A phase planning its next move reads no LiDAR: an unplug then is first seen by the
    driver, and the operator's STOP must not hide it (the fault campaign's finding)."""
    from types import SimpleNamespace

    class Lidar:
        def __init__(self, error):
            self.error = error

        def stats(self):
            return SimpleNamespace(error=self.error)

    aborted = acq.AcquisitionAborted("stopped by the operator")
    gone = "/dev/ttyUSB0: the LiDAR stopped responding: read failed (EIO); check the USB cable"
    assert acq.explain(aborted, None, Lidar(None)) == "stopped by the operator"
    assert acq.explain(aborted, None, Lidar(gone)) == gone + " (then stopped by the operator)"
    assert acq.explain(RuntimeError("another fault"), None, Lidar(gone)) == "another fault"
