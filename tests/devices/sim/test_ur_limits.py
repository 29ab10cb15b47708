"""The simulated controller holds every client to the limits a real UR5e has (tool and joint
speed, safety planes) and survives any command, through the real ur_rtde clients."""

import importlib.util
import math
import time
from pathlib import Path

import numpy as np
import pytest

from echogui.core.planning import DEFAULT_LAYOUT
from echogui.devices.robot.rtde_stream import RTDEStateStream
from echogui.devices.robot.trajectory import LinearPath
from echogui.devices.sim.ur_controller import ControllerProcess, SimulatedURController
from echogui.devices.sim.ur_motion import WORKCELL_TCP_SPEED_MAX_M_S, SafetyLimits

pytestmark = pytest.mark.timeout(60)

_spec = importlib.util.spec_from_file_location("_robot_conftest", Path(__file__).parents[1] / "robot" / "conftest.py")
_conf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_conf)

BED_TOP_Z = DEFAULT_LAYOUT.safety_hints()["bed_top_z_m"]
VARS = ("timestamp", "actual_TCP_pose", "actual_qd", "safety_mode")


@pytest.fixture(scope="module")
def cell():
    """A controller with the work cell's limits, ur_rtde's control client, our state stream."""
    import rtde_control
    host = _conf.fresh_loopback_host()
    with ControllerProcess(host, extra_args=["--workcell-limits"]) as cp:
        c = rtde_control.RTDEControlInterface(host, flags=rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT)
        rows = []
        s = RTDEStateStream(host, VARS, on_samples=lambda b, t: rows.append(b.rows().copy()), batch=10)
        s.connect(5.0)
        yield cp, c, rows
        s.close()
        c.stopScript()
        c.disconnect()


def _recover(cp, c):
    import dashboard_client
    d = dashboard_client.DashboardClient(cp.host)
    d.connect()
    d.unlockProtectiveStop()
    d.disconnect()
    assert c.reuploadScript()
    deadline = time.monotonic() + 5
    while not c.isProgramRunning():
        assert time.monotonic() < deadline
        time.sleep(0.01)


def _since(rows, n0):
    r = np.concatenate(rows[n0:])
    return r["timestamp"], r["actual_TCP_pose"][:, :3], r["actual_qd"], r["safety_mode"]


def test_a_move_into_the_bed_at_3_m_s_stops_at_the_plane_at_the_tool_speed_limit(cell):
    cp, c, rows = cell
    start = cp.status()["tcp_pose"]
    target = list(start)
    target[2] = BED_TOP_Z - 0.10  # 10 cm into the mattress
    n0 = len(rows)
    assert not c.moveL(target, 3.0, 10.0)  # ends in a protective stop, not at the target
    time.sleep(0.1)
    st = cp.status()
    assert st["safety_mode"] == 3 and "safety plane" in st["fault_reason"]
    t, p, _, _ = _since(rows, n0)
    assert p[:, 2].min() >= BED_TOP_Z, "the TCP went below the bed top"
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.maximum(np.diff(t), 1e-9)
    assert v.max() <= WORKCELL_TCP_SPEED_MAX_M_S * 1.06, f"TCP at {v.max():.2f} m/s"
    assert st["tcp_pose"][2] >= BED_TOP_Z
    _recover(cp, c)
    assert c.moveL(start, 0.25, 1.2)  # back up, within the limits: runs


def test_a_fast_joint_move_is_slowed_so_tool_and_joints_stay_within_their_limits(cell):
    cp, c, rows = cell
    q0 = np.array(cp.status()["q"])
    q1 = q0 + [0.6, 0.0, 0.0, 0.0, 0.0, 0.0]  # base swing: the tool moves fast on a long lever
    n0 = len(rows)
    assert c.moveJ(q1.tolist(), 3.14, 40.0)
    time.sleep(0.05)
    t, p, qd, sm = _since(rows, n0)
    assert (sm == 1).all()
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.maximum(np.diff(t), 1e-9)
    assert WORKCELL_TCP_SPEED_MAX_M_S * 0.8 < v.max() <= WORKCELL_TCP_SPEED_MAX_M_S * 1.06
    assert np.abs(qd).max() <= math.pi * 1.05
    np.testing.assert_allclose(cp.status()["q"], q1, atol=1e-9)
    assert c.moveJ(q0.tolist(), 1.0, 1.4)


def test_a_nan_tcp_offset_is_a_script_error_and_the_controller_keeps_running(cell):
    cp, c, rows = cell
    import dashboard_client
    c.setTcp([math.nan] * 6)
    deadline = time.monotonic() + 3
    while cp.status()["runtime_state"] == 2:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    st = cp.status()
    assert st["loop_alive"] and "not finite" in st["fault_reason"]
    t0 = st["t"]
    time.sleep(0.1)
    assert cp.status()["t"] > t0  # the control loop still ticks
    d = dashboard_client.DashboardClient(cp.host)
    d.connect()
    assert d.programState().startswith("STOPPED")  # says what is true, not RUNNING a dead loop
    d.disconnect()
    assert np.all(np.isfinite(st["tcp_pose"]))
    assert c.reuploadScript()
    deadline = time.monotonic() + 5
    while not c.isProgramRunning():
        assert time.monotonic() < deadline
        time.sleep(0.01)
    start = cp.status()["tcp_pose"]
    target = list(start)
    target[0] += 0.02
    assert c.moveL(target, 0.1, 1.0) and c.moveL(start, 0.1, 1.0)


def test_a_nan_speed_or_target_never_moves_the_arm():
    ctrl = SimulatedURController(_conf.fresh_loopback_host()).start()
    try:
        with ctrl.lock:
            ctrl.script.start_program()
            pose = ctrl.arm.pose.copy()
            for bad in ([*pose[:5], math.nan, 0.1, 1.0], [*pose, math.nan, 1.0], [*pose, -1.0, 1.0]):
                ctrl.script.start_program()
                ctrl.script.in_double[:8] = bad
                ctrl.script.in_int[0] = 3
                ctrl.script.step(ctrl.t_controller())
                assert not ctrl.script.playing and "script runtime error" in ctrl.fault_reason
                ctrl.script.in_int[0] = 0
        time.sleep(0.05)
        np.testing.assert_allclose(ctrl.tcp_pose()[:3, 3], pose_T(pose)[:3, 3], atol=1e-12)
    finally:
        ctrl.close()


def pose_T(pose):
    from echogui.core.geometry import pose_vector_to_T
    return pose_vector_to_T(np.asarray(pose))


def test_an_exception_inside_a_tick_halts_the_arm_and_the_loop_lives_on(monkeypatch):
    ctrl = SimulatedURController(_conf.fresh_loopback_host(), limits=SafetyLimits.for_workcell(DEFAULT_LAYOUT)).start()
    try:
        T0 = ctrl.tcp_pose()
        T1 = T0.copy()
        T1[0, 3] += 0.1
        with ctrl.lock:
            ctrl.script.start_program()
            ctrl.script.start_motion(LinearPath(T0, T1), 0.1, 1.0, True, ctrl.t_controller())

        def broken(t, dt):
            raise FloatingPointError("injected")

        time.sleep(0.1)
        monkeypatch.setattr(ctrl.arm, "step", broken)
        time.sleep(0.05)
        st = ctrl.status()
        assert st["loop_alive"] and "FloatingPointError" in st["fault_reason"]
        assert not st["moving"] and st["runtime_state"] == 1
        t0 = st["t"]
        time.sleep(0.05)
        assert ctrl.status()["t"] > t0
    finally:
        ctrl.close()


def test_the_workcell_planes_lie_outside_the_apps_envelope():
    """Defence in depth: the controller's planes never refuse what the gate allows."""
    h = DEFAULT_LAYOUT.safety_hints()
    lim = SafetyLimits.for_workcell(DEFAULT_LAYOUT)
    lo, hi = np.array(h["workspace_min_m"]), np.array(h["workspace_max_m"])
    rng = np.random.default_rng(0)
    p = rng.uniform(lo, hi, size=(2000, 3))
    gate_ok = (p[:, 2] >= h["bed_top_z_m"] + h["min_clearance_m"]) & (p[:, 1] <= h["head_plane_point_m"][1])
    assert gate_ok.any()
    assert all(lim.plane_violation(x) is None for x in p[gate_ok])
    assert lim.plane_violation([0.0, 0.0, h["bed_top_z_m"] - 0.001]) is not None


def test_the_rtde_watchdog_stops_the_program_when_the_client_goes_silent(cell):
    cp, c, rows = cell
    start = cp.status()["tcp_pose"]
    target = list(start)
    target[0] += 0.15
    assert c.setWatchdog(5.0)
    for _ in range(6):  # kicked: the program runs on
        time.sleep(0.1)
        assert c.kickWatchdog()
    assert cp.status()["runtime_state"] == 2
    assert c.moveL(target, 0.05, 0.5, asynchronous=True)
    t0 = time.monotonic()
    while cp.status()["runtime_state"] == 2:  # no more kicks: stopped after 0.2 s
        assert time.monotonic() - t0 < 3.0
        time.sleep(0.01)
    assert 0.15 < time.monotonic() - t0 < 1.5
    deadline = time.monotonic() + 2
    while cp.status()["moving"]:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    st = cp.status()
    assert "watchdog" in st["fault_reason"] and st["tcp_pose"][0] < target[0] - 0.05
    assert c.reuploadScript()
    deadline = time.monotonic() + 5
    while not c.isProgramRunning():
        assert time.monotonic() < deadline
        time.sleep(0.01)
    assert c.moveL(start, 0.25, 1.2)
