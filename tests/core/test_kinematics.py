"""The UR5e model core owns (planning, the gate, the driver and the simulator share it)."""

import numpy as np

from echogui.core import kinematics as kin


def test_ik_inverts_fk_with_the_tool_and_the_nearest_solution_is_the_seed():
    T_ft = kin.tcp_transform()
    q = kin.HOME_Q + np.array([0.3, -0.2, 0.4, 0.1, -0.3, 0.5])
    T = kin.fk(q, T_ft)
    assert np.allclose(T[:3, 3] - kin.fk(q)[:3, 3], kin.DEFAULT_TCP_OFFSET_M * T[:3, 2])
    sols = kin.ik_solutions(T, T_ft)
    assert len(sols) == 8 and all(np.allclose(kin.fk(s, T_ft), T, atol=1e-9) for s in sols)
    assert np.allclose(kin.ik_closest(T, q, T_ft), q, atol=1e-9)
    turned = q + 2 * np.pi * np.eye(6)[0]  # the base one turn on: the same pose, unwrapped to it
    assert np.allclose(kin.ik_closest(T, turned, T_ft), turned, atol=1e-9)


def test_the_home_branch_and_the_arm_configuration():
    T = kin.fk(kin.HOME_Q + 0.1)
    q = kin.ik_nearest_home(T)
    assert np.allclose(q, kin.HOME_Q + 0.1, atol=1e-9)
    assert kin.arm_configuration(kin.HOME_Q) == (-1, 1, -1)
    elbow_down = [s for s in kin.ik_solutions(T) if kin.arm_configuration(s)[1] != kin.arm_configuration(q)[1]]
    assert elbow_down and all(np.allclose(kin.fk(s), T, atol=1e-9) for s in elbow_down)
    assert np.allclose(kin.wrist_centre(T), T[:3, 3] - kin.DH_D[5] * T[:3, 2])
    far = np.eye(4)
    far[0, 3] = 5.0  # out of reach
    assert kin.ik_nearest_home(far) is None and kin.ik_closest(far, kin.HOME_Q) is None


def test_joint_limits_and_unwrapping():
    q = np.array([0.0, 0.0, 3.5, 0.0, 0.0, 0.0])
    assert not kin.within_joint_limits(q)  # the elbow stops at ±π
    assert np.allclose(kin.unwrap_to(np.array([3.0] * 6), np.array([-3.0] * 6)), 3.0 - 2 * np.pi)
