"""Calibration poses (core.calibration_planning) see the board with the whole sector, are
reachable and seeded, and determine T_C_L."""

import numpy as np
import pytest
from ur_analytic_ik import ur5e

from echogui.core import calibration_planning as CP
from echogui.core import planning as P
from echogui.core.geometry import invert_T, rotation_angle_deg
from echogui.devices.sim.scene import Mesh, Scene, box_mesh

LAYOUT = P.DEFAULT_LAYOUT


@pytest.fixture(scope="module")
def poses():
    return CP.calibration_poses(LAYOUT.board_T_B, n=20, seed=0)


def _board_only_scene():
    bx, by = LAYOUT.board_size_m
    v, f = box_mesh([-bx / 2, -by / 2, -0.01], [bx / 2, by / 2, 0.0])
    v = v @ LAYOUT.board_T_B[:3, :3].T + LAYOUT.board_T_B[:3, 3]
    return Scene([Mesh("board", v, f)])


def test_twenty_poses_each_see_the_board_with_the_whole_sector(poses):
    assert poses.shape == (20, 4, 4)
    scene = _board_only_scene()  # independent of the planner's own ray-plane maths
    ang = np.radians(np.arange(135.0, 225.01, 0.72))
    d_L = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1)
    for T in poses:
        T_B_L = T @ P.NOMINAL_T_C_L
        h = scene.cast(np.broadcast_to(T_B_L[:3, 3], d_L.shape), d_L @ T_B_L[:3, :3].T)
        assert np.all(h.geometry == 0), "a sector ray misses the board"
        assert np.all((h.distance_m > 0.1) & (h.distance_m < 0.8))


def test_poses_are_diverse_reachable_and_clear_of_the_board(poses):
    n_B = LAYOUT.board_T_B[:3, 2]
    z_L = np.einsum("nij,j->ni", poses[:, :3, :3], P.NOMINAL_T_C_L[:3, 2])  # scan-plane normals
    tilt_out = np.degrees(np.arcsin(np.abs(z_L @ n_B)))
    assert tilt_out.max() > 10.0  # scan planes tilted away from the board normal
    view = -np.einsum("nij,j->ni", poses[:, :3, :3], P.NOMINAL_T_C_L[:3, 0])
    assert np.degrees(np.arccos(np.clip(-view @ n_B, -1, 1))).max() > 10.0
    yaw = np.degrees(np.arctan2(z_L[:, 1], z_L[:, 0]))
    assert np.ptp(np.mod(yaw, 180.0)) > 60.0  # scan lines in many directions
    heights = (poses[:, :3, 3] - LAYOUT.board_T_B[:3, 3]) @ n_B
    assert heights.min() >= 0.06 and np.ptp(heights) > 0.05
    pair = [rotation_angle_deg(poses[i, :3, :3].T @ poses[j, :3, :3]) for i in range(20) for j in range(i)]
    assert min(pair) > 1.0  # no two poses the same
    for T in poses:
        assert ur5e.inverse_kinematics(np.ascontiguousarray(T @ invert_T(P.NOMINAL_T_F_C)))


def test_pose_set_is_well_conditioned_and_degenerate_sets_are_not(poses):
    good = CP.predicted_uncertainty(poses, LAYOUT.board_T_B)
    assert good["ok"]
    assert np.all(good["sigma_translation_m"] < 0.0015) and np.all(good["sigma_rotation_deg"] < 0.25)
    # the same pose 20 times leaves directions unobservable
    same = CP.predicted_uncertainty(np.repeat(poses[:1], 20, axis=0), LAYOUT.board_T_B)
    assert not same["ok"] and same["condition"] > 1e3 * good["condition"]
    # pure height changes with one orientation cannot separate offset and mount translation
    stack = np.repeat(poses[:1], 20, axis=0).copy()
    stack[:, 2, 3] += np.linspace(0, 0.1, 20)
    assert not CP.predicted_uncertainty(stack, LAYOUT.board_T_B)["ok"]


def test_poses_are_seeded():
    a = CP.calibration_poses(LAYOUT.board_T_B, n=20, seed=3)
    b = CP.calibration_poses(LAYOUT.board_T_B, n=20, seed=3)
    c = CP.calibration_poses(LAYOUT.board_T_B, n=20, seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_unreachable_board_is_refused():
    far = LAYOUT.board_T_B.copy()
    far[0, 3] = 2.0
    with pytest.raises(ValueError, match="reachable"):
        CP.calibration_poses(far, n=20, seed=0)
