"""Breathing raises the chest and abdomen, not the back or the arms; the ray caster's first-order
range correction agrees with a re-cast of the displaced mesh; the sensor sees it in time."""

import numpy as np
import pytest

from echogui.core.geometry import invert_T, transform_points
from echogui.devices.sim.breathing import Breathing
from echogui.devices.sim.patient import PatientSpec, realize
from echogui.devices.sim.population import load_rig
from echogui.devices.sim.scene import build_scene
from echogui.devices.sim.sensor import C1Model, C1Sensor

BREATH = Breathing(amplitude_m=0.010, rate_bpm=15.0, phase_rad=np.pi / 2)   # t = 0: top of a breath


@pytest.fixture(scope="module")
def patient():
    return realize(PatientSpec(body="tune-02", breathing=BREATH))


def test_the_weight_is_on_the_front_of_the_trunk(patient):
    w, v, rig = patient.breathing_w, patient.vertices, load_rig()
    xs = patient.landmarks_m["xiphisternal_junction"]
    sternum = (np.linalg.norm(v[:, :2] - xs[:2], axis=1) < 0.03) & (v[:, 2] > xs[2] - 0.02)   # front skin only
    assert w[sternum].min() > 0.8 and w.max() <= 1.0
    assert w[v[:, 2] < 0.03].max() < 0.01                     # the back on the bed stays
    assert w[rig.arms > 0.5].max() == 0.0 and w[rig.neck_head > 0.5].max() == 0.0
    legs = v[:, 1] < patient.joints["joint-pelvis"][1] - 0.02
    assert w[legs].max() == 0.0
    # the rise at the PMI is what the truth records
    assert 0.5 * BREATH.amplitude_m < patient.pmi_breathing_amplitude_m <= BREATH.amplitude_m


def test_the_range_correction_agrees_with_a_re_cast(patient):
    scene = build_scene((patient.vertices, patient.faces), patient_T_B=patient.T_B_P, with_room=False)
    scene.motion = patient.motion(scene.index("body"))
    displaced = transform_points(invert_T(patient.T_B_P),
                                 scene.motion.displaced(transform_points(patient.T_B_P, patient.vertices), 0.0))
    ref = build_scene((displaced, patient.faces), patient_T_B=patient.T_B_P, with_room=False)
    rng = np.random.default_rng(1)
    n = 4000
    o = np.broadcast_to(patient.pmi_B + [0.0, 0.0, 0.35], (n, 3))
    tgt = np.column_stack([patient.pmi_B[0] + rng.uniform(-0.2, 0.2, n), patient.pmi_B[1] + rng.uniform(-0.15, 0.15, n),
                           np.full(n, patient.pmi_B[2] - 0.1)])
    moved = scene.cast(o, tgt - o, times_s=0.0)
    recast = ref.cast(o, tgt - o)
    static = scene.cast(o, tgt - o)
    body = scene.index("body")
    both = (moved.geometry == body) & (recast.geometry == body)
    assert both.sum() > 2000
    err = np.abs(moved.distance_m - recast.distance_m)[both]
    # stated tolerance (devices/sim/breathing.py): exact where the weight is uniform, 0.5 mm
    # at the 95th percentile, >= 98 % within 2 mm (grazing rays and occlusion changes are not)
    assert np.median(err) < 1e-5 and np.percentile(err, 95) < 5e-4 and np.mean(err < 0.002) > 0.98
    # and it matters: the still mesh is ~5 mm off at the top of a 10 mm breath
    assert np.median(np.abs(static.distance_m - recast.distance_m)[both]) > 0.003


def test_the_sensor_sees_the_chest_rise_and_fall(patient):
    scene = build_scene((patient.vertices, patient.faces), patient_T_B=patient.T_B_P, with_room=False)
    scene.motion = patient.motion(scene.index("body"))
    sensor = C1Sensor(scene, C1Model(range_sigma_m=0.0, range_sigma_rel=0.0, angle_jitter_deg=0.0, dropout_p=0.0,
                                     outlier_p=0.0, mixed_pixel_p=0.0), seed=0)
    # a LiDAR 35 cm above the PMI looking down (-x_L) with its scan plane across the body
    T = np.eye(4)
    T[:3, :3] = np.column_stack([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    T[:3, 3] = patient.pmi_B + [0.0, 0.0, 0.35]
    angle = np.full(1, 180.0)          # straight down
    period = 60.0 / BREATH.rate_bpm
    r_top, _ = sensor.measure(T, angle, np.array([0.0]))
    r_low, _ = sensor.measure(T, angle, np.array([period / 2]))
    r_mid, _ = sensor.measure(T, angle, None)
    assert r_low[0] - r_top[0] == pytest.approx(patient.pmi_breathing_amplitude_m, abs=3e-4)
    assert r_mid[0] == pytest.approx(0.5 * (r_top[0] + r_low[0]), abs=3e-4)
