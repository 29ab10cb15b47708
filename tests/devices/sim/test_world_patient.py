"""The live world holds a widened patient: the GUI's profile passes the spec to the world process,
whose ready line reports it, and its LiDAR sees the patient breathe at emission time."""

import os

import numpy as np
import pytest

from echogui.devices.profile import DeviceProfile, start_world
from echogui.devices.sim.breathing import Breathing
from echogui.devices.sim.patient import PatientSpec, Placement, realize
from echogui.devices.sim.posture import ArmPose, Posture
from echogui.devices.sim.world import World, WorldConfig

# A loopback address of our own (test_world.py uses 127.71.*): the UR ports are fixed.
HOST = f"127.72.{os.getpid() % 250}.1"
SPEC = PatientSpec(body="tune-08", posture=Posture(left=ArmPose(abduction_deg=45.0), right=ArmPose(abduction_deg=80.0),
                                                   family="abducted"),
                   placement=Placement(shift_m=(0.04, -0.06), yaw_deg=-7.0, sink_m=0.015),
                   breathing=Breathing(amplitude_m=0.008, rate_bpm=18.0))


def test_the_profile_hands_the_spec_to_the_world_process():
    h = start_world(DeviceProfile(robot_host=HOST, patient=SPEC), timeout_s=60.0)
    try:
        assert h.info["phantom"] == "tune-08" and h.info["posture_family"] == "abducted"
        assert PatientSpec.from_json(h.info["patient_spec"]) == SPEC
        np.testing.assert_allclose(h.info["pmi_B"], realize(SPEC).pmi_B, atol=1e-9)
    finally:
        assert h.stop() == 0


def test_the_worlds_scene_breathes_at_the_emission_time():
    w = World(WorldConfig(patient=SPEC, seed=1))
    assert w.scene.motion is not None and w.phantom == "tune-08"
    assert {"pillow", "arm_board_r", "body"} <= set(w.scene.names)
    # a beam straight down onto the PMI from 30 cm above it, at two instants half a breath apart
    pmi = np.asarray(w.ready_info()["pmi_B"])
    o, d = pmi + [0.0, 0.0, 0.3], np.array([0.0, 0.0, -1.0])
    period = 60.0 / SPEC.breathing.rate_bpm
    t0 = (np.pi / 2 - SPEC.breathing.phase_rad) / (2 * np.pi) * period   # the top of a breath
    r = [w.scene.cast(o[None], d[None], times_s=t).distance_m[0] for t in (t0, t0 + period / 2)]
    assert r[1] - r[0] == pytest.approx(w.patient.pmi_breathing_amplitude_m, abs=3e-4)
    assert w.patient.pmi_breathing_amplitude_m > 0.004
