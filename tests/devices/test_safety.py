"""The safety gate: readable refusals, sealed approvals, and (property tests) no command
outside the envelope ever reaches the driver boundary."""

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from echogui.core.geometry import make_T
from echogui.devices.robot import kinematics as kin
from echogui.devices.robot.errors import MotionRejected
from echogui.devices.robot.trajectory import LinearPath
from echogui.devices.robot.ur import URRobot
from echogui.devices.safety import (ApprovedMotion, SafetyConfig, SafetyEnvelope, SafetyViolation,
                                    verify_approved)

CFG = SafetyConfig(body_box_min_m=(-0.25, 0.2, 0.0), body_box_max_m=(0.25, 0.7, 0.22))
ENV = SafetyEnvelope(CFG)
DOWN = kin.tool_down_rotation()
T_START = kin.DEFAULT_START_TCP
Q_START = kin.default_start_q()


def _T(x, y, z, R=DOWN):
    return make_T(R, [x, y, z])


def independent_inside(p: np.ndarray) -> np.ndarray:
    """The envelope written out again, independently of the gate's code."""
    c = CFG
    ok = np.all((p >= np.array(c.workspace_min_m) - 1e-9) & (p <= np.array(c.workspace_max_m) + 1e-9), axis=1)
    ok &= (p - np.array(c.head_plane_point_m)) @ np.array(c.head_plane_normal) <= 1e-9
    ok &= p[:, 2] >= c.bed_top_z_m + c.min_clearance_m - 1e-9
    over = ((p[:, 0] >= c.body_box_min_m[0] - c.min_clearance_m) & (p[:, 0] <= c.body_box_max_m[0] + c.min_clearance_m)
            & (p[:, 1] >= c.body_box_min_m[1] - c.min_clearance_m) & (p[:, 1] <= c.body_box_max_m[1] + c.min_clearance_m))
    ok &= ~over | (p[:, 2] >= c.body_box_max_m[2] + c.min_clearance_m - 1e-9)
    return ok


class Recorder:
    """The driver boundary: what URRobot.execute would send, after its own re-verification."""

    def __init__(self):
        self.sent = []

    def execute(self, motion):
        verify_approved(motion)
        self.sent.append(motion)


def test_check_pose_reasons_are_readable():
    assert ENV.check_pose(T_START).ok
    v = ENV.check_pose(_T(0.0, 0.95, 0.4))
    assert not v.ok and any("head-side safety plane" in r for r in v.reasons)
    assert any("workspace box" in r for r in v.reasons)
    v = ENV.check_pose(_T(0.0, 0.45, 0.20))
    assert not v.ok and any("body region" in r for r in v.reasons)
    v = ENV.check_pose(_T(0.5, 0.3, 0.01))
    assert any("bed" in r for r in v.reasons)


def test_approve_linear_checks_the_whole_path_not_just_the_target():
    # Both ends are safe (beside the body, low); the straight line between them cuts through it.
    a = _T(-0.40, 0.45, 0.10)
    b = _T(0.40, 0.45, 0.10)
    assert ENV.check_pose(a).ok and ENV.check_pose(b).ok
    with pytest.raises(SafetyViolation, match="path comes within 30 mm of the body region"):
        ENV.approve_linear(a, b, 0.1, 1.0)


def test_approve_linear_limits_and_reach():
    with pytest.raises(SafetyViolation, match="speed 0.5 m/s exceeds"):
        ENV.approve_linear(T_START, _T(0.1, 0.45, 0.45), 0.5, 1.0, q_from=Q_START)
    with pytest.raises(SafetyViolation, match="acceleration must be positive"):
        ENV.approve_linear(T_START, _T(0.1, 0.45, 0.45), 0.1, 0.0, q_from=Q_START)
    far = SafetyEnvelope(SafetyConfig(workspace_min_m=(-2, -2, 0.02), workspace_max_m=(2, 2, 2),
                                      head_plane_point_m=(0, 5, 0)))
    with pytest.raises(SafetyViolation, match="reachable workspace|singularity"):
        far.approve_linear(T_START, _T(0.0, 1.2, 0.45), 0.1, 1.0, q_from=Q_START)


def test_approved_motion_carries_a_continuous_path():
    m = ENV.approve_linear(T_START, _T(0.1, 0.55, 0.40), 0.2, 1.0, q_from=Q_START)
    assert m.kind == "linear" and len(m.s) == len(m.T_path) == len(m.q_path) > 50
    assert np.max(np.abs(np.diff(m.q_path, axis=0))) < 0.01
    np.testing.assert_allclose(kin.fk_batch(m.q_path, kin.tcp_transform()), m.T_path, atol=1e-9)
    np.testing.assert_allclose(m.q_path[0], Q_START, atol=1e-9)


def test_approved_motion_cannot_be_forged_or_altered():
    m = ENV.approve_linear(T_START, _T(0.1, 0.45, 0.45), 0.1, 1.0, q_from=Q_START)
    with pytest.raises(TypeError):
        ApprovedMotion(**{f.name: getattr(m, f.name) for f in dataclasses.fields(m) if f.name != "_token"})
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.speed = 3.0
    with pytest.raises(ValueError):
        m.T_to[0, 3] = 5.0  # read-only arrays
    forged = dataclasses.replace(m, speed=3.0)  # the token is copied, the seal no longer matches
    with pytest.raises(SafetyViolation, match="altered"):
        verify_approved(forged)
    rob = URRobot("127.0.0.1")  # rejected before any connection is needed
    with pytest.raises(MotionRejected):
        rob.execute(forged)
    with pytest.raises(MotionRejected):
        rob.execute("moveL")


def test_obstacle_cloud_clearance():
    env = SafetyEnvelope(SafetyConfig())
    xs, ys = np.meshgrid(np.linspace(-0.2, 0.2, 41), np.linspace(0.3, 0.6, 31))
    chest = np.c_[xs.ravel(), ys.ravel(), 0.25 + 0.0 * xs.ravel()]
    env.update_obstacles(chest)
    assert env.check_pose(_T(0.0, 0.45, 0.29)).ok
    v = env.check_pose(_T(0.0, 0.45, 0.27))
    assert not v.ok and "obstacle" in v.reasons[0]
    assert not env.check_pose(_T(0.215, 0.45, 0.26)).ok  # beside the edge, within clearance
    assert env.check_pose(_T(0.30, 0.45, 0.10)).ok
    env.update_obstacles(np.empty((0, 3)))
    assert env.check_pose(_T(0.0, 0.45, 0.27)).ok


def test_approve_joint_uses_fk_along_the_path():
    m = ENV.approve_joint(Q_START, Q_START + [0.2, 0, 0, 0, 0, 0.3], 0.5, 1.0)
    assert m.kind == "joint" and len(m.T_path) > 10
    with pytest.raises(SafetyViolation, match="joint 3"):
        ENV.approve_joint(Q_START, Q_START + [0, 0, 3.0, 0, 0, 0], 0.5, 1.0)
    with pytest.raises(SafetyViolation):  # shoulder swings the tip down into the bed/body
        ENV.approve_joint(Q_START, Q_START + [0, 0.9, 0, 0, 0, 0], 0.5, 1.0)


coord = st.floats(-0.9, 1.0, allow_nan=False)
speed = st.sampled_from([0.01, 0.1, 0.25, 0.3, 1.0])


@settings(max_examples=2000, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(x=coord, y=coord, z=st.floats(-0.1, 1.0), rx=st.floats(-0.6, 0.6), ry=st.floats(-0.6, 0.6), v=speed)
def test_property_no_linear_command_outside_the_envelope_reaches_the_driver(x, y, z, rx, ry, v):
    from scipy.spatial.transform import Rotation
    rec = Recorder()
    target = _T(x, y, z, DOWN @ Rotation.from_rotvec([rx, ry, 0]).as_matrix())
    try:
        rec.execute(ENV.approve_linear(T_START, target, v, 1.0, q_from=Q_START))
    except SafetyViolation as exc:
        assert exc.reasons and all(isinstance(r, str) and r for r in exc.reasons)
    for m in rec.sent:
        # independent dense re-sampling of the straight line the controller will execute
        P = LinearPath(m.T_from, m.T_to).poses(np.linspace(0, 1, 400))[:, :3, 3]
        assert independent_inside(P).all()
        assert m.speed <= CFG.max_tcp_speed_m_s
        assert np.all(m.q_path >= kin.JOINT_LIMITS_RAD[:, 0]) and np.all(m.q_path <= kin.JOINT_LIMITS_RAD[:, 1])


@settings(max_examples=600, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(dq=st.lists(st.floats(-0.8, 0.8), min_size=6, max_size=6), v=st.sampled_from([0.2, 1.0, 2.0]))
def test_property_no_joint_command_outside_the_envelope_reaches_the_driver(dq, v):
    rec = Recorder()
    try:
        rec.execute(ENV.approve_joint(Q_START, Q_START + np.array(dq), v, 1.0))
    except SafetyViolation as exc:
        assert exc.reasons
    for m in rec.sent:
        Q = Q_START[None] + np.linspace(0, 1, 300)[:, None] * (m.q_to - m.q_from)[None]
        P = kin.fk_batch(Q, kin.tcp_transform())[:, :3, 3]
        assert independent_inside(P).all()
        assert m.speed <= CFG.max_joint_speed_rad_s


# ---------------------------------------------------------------- the gate's own inputs
def _no_sampling(monkeypatch):
    """Fail if the gate samples a path: bad inputs must be refused before any sampling."""
    def refuse(self, s):
        raise AssertionError("the gate sampled the path of a motion it should have refused first")
    monkeypatch.setattr(LinearPath, "poses", refuse)


SHEAR = np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
MIRROR = np.diag([1.0, 1.0, -1.0])


@pytest.mark.parametrize("T", [
    _T(0.1, 0.45, 0.45, SHEAR @ DOWN),                     # sheared rotation
    _T(0.1, 0.45, 0.45, 1.01 * DOWN),                      # scaled rotation
    _T(0.1, 0.45, 0.45, DOWN @ MIRROR),                    # a reflection: orthonormal, det -1
    np.vstack([_T(0.1, 0.45, 0.45)[:3], [0.5, 0.0, 0.0, 7.0]]),  # not a homogeneous transform
    _T(0.1, 0.45, np.nan), _T(0.1, 0.45, np.inf), np.eye(3), "pose", None, [[1, 2], [3]],
], ids=["shear", "scale", "reflection", "bottom-row", "nan", "inf", "3x3", "string", "none", "ragged"])
def test_a_pose_that_is_not_a_rigid_transform_is_refused_before_anything_is_sampled(T, monkeypatch):
    _no_sampling(monkeypatch)
    assert not ENV.check_pose(T).ok
    with pytest.raises(SafetyViolation):
        ENV.approve_linear(T_START, T, 0.1, 1.0, q_from=Q_START)
    with pytest.raises(SafetyViolation):
        ENV.approve_linear(T, T_START, 0.1, 1.0)


@pytest.mark.parametrize("target", [_T(1e6, 0.45, 0.45), _T(0.1, -1e9, 0.45), _T(0.1, 0.45, 1e300)])
def test_a_target_far_outside_the_box_is_refused_without_sampling_its_path(target, monkeypatch):
    _no_sampling(monkeypatch)
    with pytest.raises(SafetyViolation, match="workspace box"):
        ENV.approve_linear(T_START, target, 0.1, 1.0, q_from=Q_START)
    assert not ENV.check_pose(target).ok


@pytest.mark.parametrize("speed, acc", [("0.1", 1.0), (0.1, "fast"), (None, 1.0), (True, 1.0), ([0.1], 1.0),
                                        (np.nan, 1.0), (0.1, np.inf), (-0.1, 1.0), (1e300, 1.0)])
def test_speeds_must_be_finite_positive_numbers_within_the_limits(speed, acc):
    with pytest.raises(SafetyViolation):
        ENV.approve_linear(T_START, _T(0.1, 0.45, 0.45), speed, acc, q_from=Q_START)
    with pytest.raises(SafetyViolation):
        ENV.approve_joint(Q_START, Q_START + 0.05, speed, acc)


@pytest.mark.parametrize("q", [Q_START[:5], np.append(Q_START, 0.0), Q_START + [np.nan, 0, 0, 0, 0, 0],
                               Q_START + [1e9, 0, 0, 0, 0, 0], "joints", None])
def test_joint_vectors_must_be_six_finite_numbers_within_the_limits(q):
    with pytest.raises(SafetyViolation):
        ENV.approve_joint(Q_START, q, 0.5, 1.0)
    with pytest.raises(SafetyViolation):
        ENV.approve_joint(q, Q_START, 0.5, 1.0)
    if q is not None:
        with pytest.raises(SafetyViolation):
            ENV.approve_linear(T_START, _T(0.1, 0.45, 0.45), 0.1, 1.0, q_from=q)


def test_obstacles_far_away_are_ignored_and_garbage_is_refused():
    env = SafetyEnvelope(SafetyConfig())
    xs, ys = np.meshgrid(np.linspace(-0.2, 0.2, 41), np.linspace(0.3, 0.6, 31))
    chest = np.c_[xs.ravel(), ys.ravel(), 0.25 + 0.0 * xs.ravel()]
    stray = np.array([[1e4, 1e4, 0.3], [-1e9, 0.4, 0.3], [100.0, 100.0, 1e6], [np.nan, 0.4, 0.3]])
    env.update_obstacles(np.vstack([chest, stray]))
    assert env._height[0].size < 200_000  # the map covers the workspace, not the stray points
    assert not env.check_pose(_T(0.0, 0.45, 0.27)).ok and env.check_pose(_T(0.0, 0.45, 0.29)).ok
    for bad in ("points", [[0.0, 0.1]], object()):
        with pytest.raises(SafetyViolation):
            env.update_obstacles(bad)
    assert not env.check_pose(_T(0.0, 0.45, 0.27)).ok  # a refused update keeps the earlier obstacles
