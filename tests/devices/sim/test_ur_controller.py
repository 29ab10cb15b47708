"""The simulated UR5e controller against the real ur_rtde clients (controller in a child
process: ur_rtde's constructors hold the GIL while connecting) and against raw sockets."""

import importlib.util
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from echogui.core.geometry import pose_vector_to_T
from echogui.devices.robot import kinematics as kin
from echogui.devices.sim import rtde_wire as W
from echogui.devices.sim.ur_controller import ControllerProcess, SimulatedURController

pytestmark = pytest.mark.timeout(60)

_spec = importlib.util.spec_from_file_location("_robot_conftest", Path(__file__).parents[1] / "robot" / "conftest.py")
_conf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_conf)
fresh_loopback_host = _conf.fresh_loopback_host


@pytest.fixture(scope="module")
def clients():
    import rtde_control
    import rtde_receive
    host = fresh_loopback_host()
    with ControllerProcess(host) as cp:
        r = rtde_receive.RTDEReceiveInterface(host)
        c = rtde_control.RTDEControlInterface(host, flags=rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT)
        yield cp, r, c
        c.stopScript()
        c.disconnect()
        r.disconnect()


def test_receive_defaults_and_program_running(clients):
    cp, r, c = clients
    assert r.isConnected() and c.isConnected() and c.isProgramRunning()
    assert r.getRobotMode() == 7 and r.getSafetyMode() == 1 and r.getRuntimeState() == 2
    np.testing.assert_allclose(r.getActualTCPPose()[:3], kin.DEFAULT_START_TCP[:3, 3], atol=1e-6)
    t0 = r.getTimestamp()
    time.sleep(0.2)
    assert 0.1 < r.getTimestamp() - t0 < 0.4
    assert len(r.getJointTemperatures()) == 6 and len(r.getActualToolAccelerometer()) == 3


def test_movel_reaches_target(clients):
    cp, r, c = clients
    target = list(r.getActualTCPPose())
    target[0] += 0.06
    target[2] -= 0.04
    assert c.moveL(target, 0.25, 1.2)
    time.sleep(0.02)
    assert np.linalg.norm(np.array(r.getActualTCPPose()[:3]) - target[:3]) < 1e-4


def test_movej_reaches_target(clients):
    cp, r, c = clients
    q = np.array(r.getActualQ()) + [0.1, -0.05, 0.05, 0.0, 0.0, 0.1]
    assert c.moveJ(q.tolist(), 1.0, 1.4)
    time.sleep(0.02)
    np.testing.assert_allclose(r.getActualQ(), q, atol=1e-9)


def test_async_progress_and_stopl_mid_move(clients):
    cp, r, c = clients
    start = np.array(r.getActualTCPPose())
    target = start.copy()
    target[1] += 0.15
    assert c.getAsyncOperationProgress() < 0  # nothing running
    assert c.moveL(target.tolist(), 0.1, 0.5, asynchronous=True)
    assert c.getAsyncOperationProgressEx().isAsyncOperationRunning()
    assert c.getAsyncOperationProgress() >= 0
    time.sleep(0.5)
    y_mid = r.getActualTCPPose()[1]
    assert start[1] + 0.01 < y_mid < target[1] - 0.01
    c.stopL(2.0)
    assert c.getAsyncOperationProgress() < 0
    time.sleep(0.05)
    y_stop = r.getActualTCPPose()[1]
    time.sleep(0.2)
    assert r.getActualTCPPose()[1] == pytest.approx(y_stop, abs=1e-9)
    assert y_stop < target[1] - 0.02
    assert max(abs(v) for v in r.getActualTCPSpeed()) < 1e-9


def test_protective_stop_fails_command_and_recovers(clients):
    cp, r, c = clients
    target = list(r.getActualTCPPose())
    target[1] -= 0.1
    assert c.moveL(target, 0.05, 0.5, asynchronous=True)
    time.sleep(0.2)
    cp.trigger_protective_stop()
    time.sleep(0.1)
    assert r.isProtectiveStopped() and r.getSafetyMode() == 3 and not c.isProgramRunning()
    assert not c.moveL(target, 0.05, 0.5)  # refused while stopped
    import dashboard_client
    d = dashboard_client.DashboardClient(cp.host)
    d.connect()
    d.unlockProtectiveStop()
    d.disconnect()
    assert c.reuploadScript()
    deadline = time.monotonic() + 3
    while not c.isProgramRunning() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert c.isProgramRunning() and r.getSafetyMode() == 1
    assert c.moveL(target, 0.25, 1.2)
    # moveL returns on the control connection; the receive client may be one state behind
    deadline = time.monotonic() + 2
    while np.linalg.norm(np.array(r.getActualTCPPose()[:3]) - target[:3]) >= 1e-4 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert np.linalg.norm(np.array(r.getActualTCPPose()[:3]) - target[:3]) < 1e-4


def test_dashboard_replies(clients):
    import dashboard_client
    cp, r, c = clients
    d = dashboard_client.DashboardClient(cp.host)
    d.connect()
    assert d.polyscopeVersion().startswith("5.15")
    assert d.getSerialNumber().isdigit()
    assert "RUNNING" in d.robotmode() and "NORMAL" in d.safetymode()
    assert d.isInRemoteControl()
    assert d.programState().startswith("PLAYING")
    d.closeSafetyPopup()
    d.disconnect()


# ---------------------------------------------------------------- raw protocol, in-process
@pytest.fixture
def sim():
    ctrl = SimulatedURController(fresh_loopback_host()).start()
    yield ctrl
    ctrl.close()


def _rpc(sock, mtype, payload=b""):
    sock.sendall(W.pack(mtype, payload))
    reader = W.MessageReader()
    while True:
        msgs = reader.feed(sock.recv(65536))
        if msgs:
            return msgs[0]


def test_rtde_setup_types_recipe_ids_and_stream_rate(sim):
    with socket.create_connection((sim.host, 30004), timeout=2) as s:
        assert _rpc(s, W.REQUEST_PROTOCOL_VERSION, b"\x00\x02") == (W.REQUEST_PROTOCOL_VERSION, b"\x01")
        mtype, p = _rpc(s, W.GET_URCONTROL_VERSION)
        assert struct.unpack(">IIII", p)[:2] == (5, 15)
        names = "timestamp,actual_q,joint_mode,actual_digital_input_bits,runtime_state,payload_cog,"
        mtype, p = _rpc(s, W.CONTROL_PACKAGE_SETUP_OUTPUTS, struct.pack(">d", 500.0) + names.encode())
        assert p[1:].decode().split(",") == ["DOUBLE", "VECTOR6D", "VECTOR6INT32", "UINT64", "UINT32", "VECTOR3D"]
        _, p = _rpc(s, W.CONTROL_PACKAGE_SETUP_OUTPUTS, struct.pack(">d", 500.0) + b"timestamp,no_such_thing,")
        assert p[1:].decode().split(",") == ["DOUBLE", "NOT_FOUND"]
        ids = [_rpc(s, W.CONTROL_PACKAGE_SETUP_INPUTS, b"input_int_register_0,input_double_register_0,")[1][0]
               for _ in range(3)]
        assert ids == [1, 2, 3]
        _rpc(s, W.CONTROL_PACKAGE_SETUP_OUTPUTS, struct.pack(">d", 500.0) + b"timestamp,")
        assert _rpc(s, W.CONTROL_PACKAGE_START)[1] == b"\x01"
        reader, ts, t0 = W.MessageReader(), [], time.monotonic()
        while time.monotonic() - t0 < 0.5:
            for mtype, p in reader.feed(s.recv(65536)):
                if mtype == W.DATA_PACKAGE:
                    ts.append(struct.unpack(">Bd", p)[1])
        rate = len(ts) / 0.5
        assert rate > 250, f"stream at {rate:.0f} Hz"  # 500 Hz nominal; loaded CI machines skip ticks
        assert np.all(np.diff(ts) > 0)


def test_tcp_pose_at_history_follows_motion(sim):
    T0 = sim.tcp_pose()
    t_before = time.monotonic()
    with sim._lock:
        from echogui.devices.robot.trajectory import LinearPath
        T1 = T0.copy()
        T1[0, 3] += 0.05
        sim.script.start_motion(LinearPath(T0, T1), 0.25, 2.0, True, sim.t_controller())
    time.sleep(0.6)
    t_after = time.monotonic()
    np.testing.assert_allclose(sim.tcp_pose_at(t_before - 0.01)[:3, 3], T0[:3, 3], atol=1e-9)
    np.testing.assert_allclose(sim.tcp_pose_at(t_after - 0.05)[:3, 3], T1[:3, 3], atol=1e-9)
    T, valid = sim.tcp_poses_at(np.linspace(t_before, t_after - 0.05, 200))
    assert valid.all()
    x = T[:, 0, 3]
    assert np.all(np.diff(x) >= -1e-12) and x[0] < x[-1]
    np.testing.assert_allclose(T[:, 1:3, 3], np.broadcast_to(T0[1:3, 3], (200, 2)), atol=1e-9)


def test_refuses_non_loopback():
    with pytest.raises(ValueError):
        SimulatedURController("0.0.0.0")


def test_pose_vector_roundtrip_of_start_pose(sim):
    np.testing.assert_allclose(pose_vector_to_T(np.array(sim.status()["tcp_pose"])), sim.tcp_pose(), atol=1e-12)
