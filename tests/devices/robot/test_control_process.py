"""ur_rtde's command clients run in a child process: killing it mid-motion is a reported
robot fault, the motion halts, this process and its state stream live on, and a reconnect
brings the robot back."""

import os
import signal
import time

import numpy as np
import pytest

from echogui.devices.robot.control_process import CONTROL_METHODS, ControlClient
from echogui.devices.robot.errors import RobotDisconnected, RobotError
from echogui.devices.robot.ur import URRobot
from echogui.devices.safety import SafetyConfig, SafetyEnvelope

pytestmark = pytest.mark.timeout(90)


def _until(pred, timeout_s=10.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.003)


@pytest.fixture
def robot(controller):
    rob = URRobot(controller.host, connect_timeout_s=10.0, stale_after_s=2.0)
    rob.connect()
    yield rob
    rob.disconnect()


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGABRT])
def test_killing_the_command_child_mid_motion_is_a_robot_fault_and_the_motion_halts(robot, controller, sig):
    env = SafetyEnvelope(SafetyConfig())
    st = robot.state()
    target = st.T_B_C.copy()
    target[1, 3] += 0.2
    robot.execute(env.approve_linear(st.T_B_C, target, 0.1, 1.0, q_from=st.q))
    _until(lambda: robot.state().T_B_C[1, 3] > st.T_B_C[1, 3] + 0.01, what="1 cm of motion")
    pid = robot._control.pid
    assert pid != os.getpid()
    os.kill(pid, sig)  # ur_rtde's abort(), or the OOM killer
    with pytest.raises(RobotDisconnected, match=f"robot control process ended .*{sig.name}"):
        robot.wait(10.0)
    # The motion halts although the client that commanded it is gone (dashboard stop).
    _until(lambda: not controller.status()["moving"], 5.0, "the arm to stop")
    y_stop = controller.status()["tcp_pose"][1]
    assert y_stop < target[1, 3] - 0.02
    time.sleep(0.2)
    assert controller.status()["tcp_pose"][1] == pytest.approx(y_stop, abs=1e-9)
    # This process and its state stream live on: the robot is still seen, the fault named.
    assert robot.state().T_B_C[1, 3] == pytest.approx(y_stop, abs=1e-6)
    assert isinstance(robot.fault(), RobotDisconnected)
    with pytest.raises(RobotDisconnected):
        robot.execute(env.approve_linear(robot.state().T_B_C, target, 0.1, 1.0, q_from=robot.state().q))
    # Reconnecting starts a new child; the robot moves again.
    robot.disconnect()
    robot.connect()
    assert robot._control.pid != pid and robot.fault() is None
    st = robot.state()
    robot.execute(env.approve_linear(st.T_B_C, target, 0.2, 1.0, q_from=st.q))
    assert robot.wait(10.0)
    assert np.linalg.norm(robot.state().T_B_C[:3, 3] - target[:3, 3]) < 1e-4


def test_stop_with_a_dead_child_still_halts_the_arm(robot, controller):
    env = SafetyEnvelope(SafetyConfig())
    st = robot.state()
    target = st.T_B_C.copy()
    target[0, 3] += 0.2
    robot.execute(env.approve_linear(st.T_B_C, target, 0.05, 1.0, q_from=st.q))
    _until(lambda: controller.status()["moving"], what="motion")
    robot._control._closing = True  # the watcher stays quiet: only STOP may halt the arm now
    os.kill(robot._control.pid, signal.SIGKILL)
    robot._control._proc.wait(5.0)
    with pytest.raises(RobotDisconnected):
        robot.stop()
    _until(lambda: not controller.status()["moving"], 5.0, "the arm to stop")


def test_the_channel_runs_only_its_listed_commands(controller):
    c = ControlClient(controller.host)
    c.start(10.0)
    try:
        assert c.call("control", "isConnected") is True
        running, op = c.call("control", "async_status")
        assert running is False and isinstance(op, int)
        with pytest.raises(RobotError, match="not a command of the channel"):
            c.call("control", "__class__")
        with pytest.raises(RobotError):
            c.call("nowhere", "isConnected")
        assert "moveL" in CONTROL_METHODS and "__init__" not in CONTROL_METHODS
        assert c.call("control", "isProgramRunning") is True  # the child serves on after errors
    finally:
        c.close()
    assert not c.alive()
    with pytest.raises(RobotDisconnected):
        c.call("control", "isConnected")


def test_a_pulled_cable_mid_motion_halts_the_arm_by_the_watchdog(robot, controller):
    """The controller closes every connection: nothing can reach it, STOP answers at once,
    and the controller's RTDE watchdog (kicked by the driver) stops the program and the arm."""
    env = SafetyEnvelope(SafetyConfig())
    st = robot.state()
    target = st.T_B_C.copy()
    target[1, 3] += 0.2
    robot.execute(env.approve_linear(st.T_B_C, target, 0.05, 1.0, q_from=st.q))
    _until(lambda: controller.status()["moving"], what="motion")
    controller.drop_connections("close")
    t0 = time.monotonic()
    _until(lambda: isinstance(robot.fault(), RobotDisconnected), 5.0, "the loss to be seen")
    with pytest.raises(RobotDisconnected):
        robot.stop()
    assert time.monotonic() - t0 < 4.0
    _until(lambda: not controller.status()["moving"], 5.0, "the watchdog to stop the arm")
    assert "watchdog" in controller.status()["fault_reason"]
    controller.clear_faults()
