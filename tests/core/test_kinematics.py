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


def test_the_dh_frames_end_at_the_flange_and_start_at_the_base():
    from echogui.core.kinematics import DH_D, fk, joint_frames

    rng = np.random.default_rng(3)
    for q in rng.uniform(-np.pi, np.pi, (20, 6)):
        F = joint_frames(q)
        assert F.shape == (7, 4, 4)
        assert np.allclose(F[0], np.eye(4))
        assert np.allclose(F[6], fk(q), atol=1e-12)  # the same arm as ur_analytic_ik's
        assert np.isclose(F[1][2, 3], DH_D[0])  # the shoulder sits d1 above the base
        for T in F:
            assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_the_closest_solution_is_the_nearest_valid_one_of_all():
    """ik_closest (all solutions at once) against the definition, solution by solution: unwrap
    each finite one next to the seed, keep those within the limits, the first of the nearest
    by max joint distance; None when no solution is left (unreachable poses included)."""
    rng = np.random.default_rng(3)
    T_FT = kin.tcp_transform()
    found = none = 0
    for i in range(3000):
        q = rng.uniform(-2 * np.pi, 2 * np.pi, 6)
        T = kin.fk(q, T_FT)
        if i % 5 == 0:
            T = T.copy()
            T[:3, 3] += rng.normal(0, 0.6, 3)  # often out of reach
        seed = q + rng.normal(0, 0.7, 6)
        best, best_d = None, np.inf
        for s in kin.ik_solutions(T, T_FT):
            if not np.all(np.isfinite(s)):
                continue
            s = kin.unwrap_to(s, seed)
            if kin.within_joint_limits(s) and np.max(np.abs(s - seed)) < best_d:
                best, best_d = s, float(np.max(np.abs(s - seed)))
        got = kin.ik_closest(T, seed, T_FT)
        if best is None:
            assert got is None
            none += 1
        else:
            np.testing.assert_array_equal(got, best)
            found += 1
    assert found > 1000 and none > 100
