"""Re-posing: the torso stays, the arm turns by the asked angle, the neck flexes, a forearm rests
on the abdomen without entering it, and impossible poses are refused."""

import numpy as np
import pytest

from echogui.devices.sim.patient import XIPHISTERNAL_VERTEX
from echogui.devices.sim.population import load_body, load_rig
from echogui.devices.sim.posture import ArmPose, PoseError, Posture, flex_neck, pose_body


@pytest.fixture(scope="module")
def body():
    return load_body("tune-05")


@pytest.fixture(scope="module")
def rig():
    return load_rig()


def _pose(body, rig, posture, fits=None):
    v = body.vertices
    pmi_xy = np.array([0.5 * (body.joints["joint-l-clavicle"][0] + body.joints["joint-l-shoulder"][0]),
                       v[XIPHISTERNAL_VERTEX, 1]])
    return pose_body(v, body.faces, body.joints, rig, posture, pmi_xy, float(v[XIPHISTERNAL_VERTEX, 1]), fits)


def _plan_angle(vec):
    return np.degrees(np.arctan2(vec[0], -vec[1]))


def test_abduction_turns_the_arm_and_leaves_the_torso(body, rig):
    posed = _pose(body, rig, Posture(left=ArmPose(abduction_deg=60.0), right=ArmPose(abduction_deg=35.0)))
    still = (rig.arms + rig.weights["shoulder_l"] + rig.weights["shoulder_r"]) == 0
    np.testing.assert_array_equal(posed.vertices[still], body.vertices[still])
    for side, asked, sign in (("l", 60.0, 1.0), ("r", 35.0, -1.0)):
        sh = body.joints[f"joint-{side}-shoulder"]
        upper = posed.joints[f"joint-{side}-elbow"] - sh
        assert sign * _plan_angle(upper) == pytest.approx(asked, abs=0.01)
        # turned about the vertical: the arm keeps its heights (it stays on the bed)
        arm = rig.weights[f"upper_{side}"] > 0.99
        np.testing.assert_allclose(posed.vertices[arm, 2], body.vertices[arm, 2], atol=1e-9)
    assert posed.applied["left"]["abduction_deg"] == pytest.approx(60.0)


def test_elbow_flexion_turns_the_forearm_from_the_upper_arm(body, rig):
    flat = _pose(body, rig, Posture(left=ArmPose(abduction_deg=70.0)))
    bent = _pose(body, rig, Posture(left=ArmPose(abduction_deg=70.0, elbow_flexion_deg=45.0, forearm="head")))
    f0 = flat.joints["joint-l-hand"] - flat.joints["joint-l-elbow"]
    f1 = bent.joints["joint-l-hand"] - bent.joints["joint-l-elbow"]
    assert _plan_angle(f1) - _plan_angle(f0) == pytest.approx(45.0, abs=0.01)
    np.testing.assert_allclose(bent.joints["joint-l-elbow"], flat.joints["joint-l-elbow"])


def test_the_bed_limit_reduces_the_abduction_and_says_so(body, rig):
    def fits(side, p):   # e.g. the mattress edge on the robot side
        return side != "l" or p[:, 0].max() < 0.40

    posed = _pose(body, rig, Posture(left=ArmPose(abduction_deg=80.0)), fits)
    a = posed.applied["left"]
    assert a["abduction_deg"] < 80.0 and "bed" in a["limited_by"]
    assert posed.vertices[rig.arm("l") > 0.5, 0].max() < 0.40
    with pytest.raises(PoseError):
        _pose(body, rig, Posture(left=ArmPose(abduction_deg=80.0)), lambda side, p: side != "l")


def test_neck_flexion_turns_the_head_chin_to_chest(body, rig):
    v, j = flex_neck(body.vertices, body.joints, rig, 16.0)
    torso = rig.neck_head == 0
    np.testing.assert_array_equal(v[torso], body.vertices[torso])
    head = rig.weights["head"] > 0.99
    lift = v[head, 2].min() - body.vertices[head, 2].min()
    assert lift > 0.005     # the back of the head rises off the bed (onto the pillow)
    a0 = j["joint-head"] - body.joints["joint-neck"]
    b0 = body.joints["joint-head"] - body.joints["joint-neck"]
    # the chain's 4 quarter-turns about +x turn the neck segment by part of the flexion, upwards
    ang = np.degrees(np.arctan2(a0[2], a0[1]) - np.arctan2(b0[2], b0[1]))
    assert 0.0 < ang < 16.0


def test_a_hand_rests_on_the_abdomen_below_the_xiphoid(body, rig):
    posed = _pose(body, rig, Posture(right=ArmPose(abduction_deg=10.0, hand="abdomen", hand_target_m=(0.02, 0.10))))
    a = posed.applied["right"]
    assert a["hand"] == "abdomen" and 60.0 < a["elbow_flexion_deg"] < 150.0
    fore = rig.weights["forearm_r"] > 0.5
    p = posed.vertices[fore]
    assert p[:, 1].max() < body.vertices[XIPHISTERNAL_VERTEX, 1]     # below the xiphoid level
    # resting, not sunk in: rays down from above the forearm meet the forearm before the torso
    import open3d as o3d

    keep = ~(rig.arm("r") > 0.3)[body.faces].any(axis=1)
    s = o3d.t.geometry.RaycastingScene()
    s.add_triangles(o3d.core.Tensor(posed.vertices.astype(np.float32)),
                    o3d.core.Tensor(body.faces[keep].astype(np.uint32)))
    rays = np.zeros((len(p), 6), np.float32)
    rays[:, :2], rays[:, 2], rays[:, 5] = p[:, :2], 1.0, -1.0
    skin = 1.0 - s.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    over = np.isfinite(skin)
    assert over.mean() > 0.3                                   # it lies over the body
    gap = p[over, 2] - skin[over]
    assert -0.003 < gap.min() < 0.005                         # touching, not inside
    # the hand lies on the skin (the wrist bends, the palm faces down), it does not stand up
    hand = rig.weights["hand_r"][fore] > 0.5
    assert (gap[hand[over]]).max() < 0.07 and 0.0 < a["forearm_rise_deg"] <= 32.0


def test_arm_pose_validation():
    for bad in (dict(abduction_deg=120.0), dict(elbow_flexion_deg=-5.0), dict(hand="chest"), dict(forearm="up")):
        with pytest.raises(ValueError):
            ArmPose(**bad)
    with pytest.raises(ValueError):
        Posture(neck_flexion_deg=45.0)
    p = Posture(left=ArmPose(abduction_deg=30.0), right=ArmPose(hand="abdomen"), neck_flexion_deg=12.0, family="x")
    assert Posture.from_json(p.to_json()) == p
