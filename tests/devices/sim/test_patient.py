"""A patient spec realises into a posed, placed body whose PMI follows the contract's rule, and
the same spec gives the same capture."""

import json

import numpy as np
import pytest

from echogui.core.geometry import transform_points
from echogui.devices.sim import capture as cap
from echogui.devices.sim.breathing import Breathing
from echogui.devices.sim.patient import (Build, PatientError, PatientSpec, Placement, pmi_by_rule, realize,
                                         vertex_normals)
from echogui.devices.sim.population import load_body, load_rig
from echogui.devices.sim.posture import ArmPose, Posture
from echogui.devices.sim.sweep_aim import SweepSpec
from echogui.devices.sim.trials import draw_for_body, draw_trial

ABDUCTED = PatientSpec(body="tune-01", posture=Posture(left=ArmPose(abduction_deg=40.0, elbow_flexion_deg=30.0),
                                                       right=ArmPose(abduction_deg=85.0), neck_flexion_deg=12.0,
                                                       family="abducted"),
                       placement=Placement(shift_m=(0.05, -0.10), yaw_deg=9.0, sink_m=0.02),
                       breathing=Breathing(amplitude_m=0.006, rate_bpm=14.0))


def _on_skin(p, v, f):
    import open3d as o3d

    s = o3d.t.geometry.RaycastingScene()
    s.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    return float(s.compute_distance(o3d.core.Tensor(p[None].astype(np.float32))).numpy()[0])


def test_the_pmi_of_a_posed_body_is_on_the_torso_skin():
    p = realize(ABDUCTED)
    c = p.pmi_construction
    assert c["hit_face_arm_weight"] <= 0.5 and 0.08 <= c["lateral_offset_m"] <= 0.115 and p.pmi_normal[2] > 0.5
    assert _on_skin(p.pmi_m, p.vertices, p.faces) < 1e-5
    # x by the rule from the (posed, sunk) joints, y of vertex 1893, 2 cm lower for the sink
    assert p.pmi_m[0] == pytest.approx(0.5 * (p.joints["joint-l-clavicle"][0] + p.joints["joint-l-shoulder"][0]))
    assert p.pmi_m[1] == pytest.approx(p.vertices[1893, 1])
    still = realize(PatientSpec(body="tune-01"))
    assert p.pmi_m[2] == pytest.approx(still.pmi_m[2] - 0.02, abs=0.002)
    # placed: {P} -> {B} by the shift and yaw; the B-frame PMI moved accordingly
    assert p.pmi_B[0] - still.pmi_B[0] == pytest.approx(0.05, abs=0.03)
    assert set(p.posture_applied) >= {"left", "right", "neck_flexion_deg", "pillow_top_m"}
    names = [n for n, *_ in p.extra_meshes_P] + [n for n, *_ in p.bed_meshes]
    assert "pillow" in names and "arm_board_r" in names and "arm_board_l" not in names   # robot side: on the mattress
    assert p.mattress is not None and p.mattress[0][:, 2].min() == pytest.approx(-0.18)


def test_the_pmi_moves_with_a_deformation():
    body = load_body("tune-01")
    base = realize(PatientSpec(body="tune-01"))
    # the vertex nearest the PMI: a 12 mm bump along its normal, 6 cm wide
    k = int(np.argmin(np.linalg.norm(body.vertices - base.pmi_m, axis=1)))
    n = vertex_normals(body.vertices, body.faces)[k]
    bumped = realize(PatientSpec(body="tune-01", build=Build(bumps=((k, 0.06, 0.012),))))
    rise = bumped.pmi_m - base.pmi_m
    assert rise[2] == pytest.approx(0.012 * n[2], abs=0.002)            # the skin rose under the ray
    # the joints move with the field too, so the rule's x follows (a little: they are deep)
    jx = 0.5 * (bumped.joints["joint-l-clavicle"][0] + bumped.joints["joint-l-shoulder"][0])
    assert bumped.pmi_m[0] == pytest.approx(jx) and abs(bumped.pmi_m[0] - base.pmi_m[0]) < 0.012
    assert _on_skin(bumped.pmi_m, bumped.vertices, bumped.faces) < 1e-5


def test_an_arm_over_the_pmi_makes_the_spec_invalid():
    b = load_body("tune-01")
    with pytest.raises(PatientError, match="arm"):
        pmi_by_rule(b.vertices, b.faces, b.joints, np.ones(len(b.vertices)))
    rig = load_rig()
    pmi, _, c = pmi_by_rule(b.vertices, b.faces, b.joints, rig.arms)
    assert c["hit_face_arm_weight"] == 0.0


def test_spec_json_round_trip_and_validation():
    tr = draw_trial("tune", 2, 3)
    spec = tr.patient_spec
    again = PatientSpec.from_json(json.loads(json.dumps(spec.to_json())))
    assert again == spec and SweepSpec.from_json(json.loads(json.dumps(tr.sweep_spec.to_json()))) == tr.sweep_spec
    for bad in ({"body": "tune-01", "colour": "red"}, {"posture": {}},
                {"body": "tune-01", "placement": {"shift_m": [0.5, 0.0]}},
                {"body": "tune-01", "breathing": {"rate_bpm": 100}},
                {"body": "tune-01", "posture": {"left": {"elbow": 3}}}):
        with pytest.raises(ValueError):
            PatientSpec.from_json(bad)


def test_draws_are_reproducible_and_families_draw_differently():
    a, b = draw_trial("tune", 1, 2), draw_trial("tune", 1, 2)
    assert a.patient_spec == b.patient_spec and a.sweep_spec == b.sweep_spec and a.seed == b.seed
    np.testing.assert_allclose(a.patient.vertices, b.patient.vertices)
    c = draw_trial("validate", 1, 2)
    assert c.patient_spec.placement != a.patient_spec.placement and c.seed != a.seed
    d = draw_for_body("male_thin", seed=3, posture_family="abdomen")
    assert d.posture_family == "abdomen" and "abdomen" in (d.patient_spec.posture.left.hand, d.patient_spec.posture.right.hand)


def test_the_crown_stays_on_the_mattress():
    p = realize(PatientSpec(body="tune-09", placement=Placement(shift_m=(0.0, 0.15))))
    crown_bed = transform_points(np.linalg.inv(cap.planning.DEFAULT_LAYOUT.T_B_bed) @ p.T_B_P, p.vertices)[:, 1].max()
    assert crown_bed <= 1.0 - 0.02 + 1e-9 and p.posture_applied["shift_applied_m"][1] < 0.15


def test_the_same_spec_gives_the_same_capture():
    tr = draw_trial("tune", 4, 1)
    fast = SweepSpec(aim="patient", speed_m_s=0.2, clearance_m=0.15)
    o = tr.sim_options(sweep=fast)
    a1, t1 = cap.simulate_sweeps(o)
    a2, t2 = cap.simulate_sweeps(o)
    for k in a1:
        np.testing.assert_allclose(a1[k], a2[k], atol=1e-9, err_msg=k)
    np.testing.assert_allclose(t1["pmi_B"], t2["pmi_B"])
    assert t1["patient_spec"] == tr.patient_spec.to_json() and t1["posture_family"] == tr.posture_family
    assert t1["sweep_spec"] == fast.to_json() and t1["phantom"] == "tune-04"
    assert t1["pmi_breathing_amplitude_m"] > 0
    # the body is seen: points within a few mm of its truth surface, near the PMI
    from echogui.core.reconstruction import reconstruct

    raw = np.asarray(reconstruct(a1, np.asarray(t1["T_C_L"])).points)
    near = raw[np.linalg.norm(raw - t1["pmi_B"], axis=1) < 0.03]
    assert len(near) > 20
