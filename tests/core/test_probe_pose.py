"""p_S, n_S and the probe frame on surfaces whose answer is known."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from echogui.core.errors import InputError
from echogui.core.probe_pose import ProbePoseParams, pca_normal, probe_pose


def _sphere_cap(radius=0.15, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = v[v[:, 2] > 0.5]
    return v * radius


def test_nearest_point_and_radial_normal_on_a_sphere():
    pts = _sphere_cap()
    q = np.array([0.03, -0.02, 0.2])
    pose = probe_pose(pts, q)
    i = np.argmin(np.linalg.norm(pts - q, axis=1))
    assert np.array_equal(pose.point_m, pts[i]) and pose.index == i
    radial = pts[i] / np.linalg.norm(pts[i])
    assert np.degrees(np.arccos(pose.normal @ radial)) < 3.0
    within = np.linalg.norm(pts - pts[i], axis=1) <= ProbePoseParams().normal_radius_m
    assert len(pose.neighbours) == max(30, int(within.sum()))  # the 20 mm disc, or the 30 nearest


def test_probe_frame_z_into_body_x_toward_head_and_standoff():
    pts = _sphere_cap()
    pose = probe_pose(pts, np.array([0.0, 0.05, 0.2]), head_axis="+y", anterior_axis="+z",
                      params=ProbePoseParams(standoff_m=0.07))
    R = pose.T_B_probe[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, 2], -pose.normal)
    assert R[:, 0] @ np.array([0, 1.0, 0]) > 0.9  # head axis projected on the tangent plane
    assert abs(R[:, 0] @ pose.normal) < 1e-12
    assert np.allclose(pose.T_B_precontact[:3, 3], pose.point_m + 0.07 * pose.normal)
    assert np.allclose(pose.T_B_precontact[:3, :3], R)


@settings(max_examples=25, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(0.3, 1), st.integers(0, 10_000))
def test_pca_normal_of_a_noisy_plane_points_outward(a, b, c, seed):
    n = np.array([a, b, c]) / np.linalg.norm([a, b, c])
    rng = np.random.default_rng(seed)
    u = np.cross(n, [1.0, 0, 0]) if abs(n[0]) < 0.9 else np.cross(n, [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    pts = rng.uniform(-0.02, 0.02, (30, 1)) * u + rng.uniform(-0.02, 0.02, (30, 1)) * v
    pts += rng.normal(0, 1e-4, (30, 1)) * n
    est = pca_normal(pts, np.array([0, 0, 1.0]))
    assert est @ n > 0.99


def test_other_anterior_axis_orients_the_normal():
    pts = _sphere_cap() @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]).T  # (x, -z, y): cap faces -y
    pose = probe_pose(pts, np.array([0, -0.2, 0.0]), head_axis="+z", anterior_axis="-y")
    assert pose.normal[1] < -0.9


def test_too_few_points():
    with pytest.raises(InputError):
        probe_pose(np.zeros((10, 3)), np.zeros(3))
