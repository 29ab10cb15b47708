"""The first look through the gate: its pass approved and drawn before it moves (offline), and
on the live simulated world a patient lying 13 cm toward the feet, found and saved."""

from __future__ import annotations

import numpy as np
import pytest

from echogui.core import planning
from echogui.core.geometry import invert_T, transform_points
from echogui.core.session import Session
from echogui.workflow.first_look import look_params, plan_first_look, run_first_look
from echogui.workflow.preview import preview_sweeps
from test_preview import _Devices


def test_the_pass_is_approved_and_previewed_with_its_transfer():
    d = _Devices()
    plan = plan_first_look(d, planning.NOMINAL_T_C_L)
    assert plan.all_approved and len(plan.paths) == 1 and plan.chest is None
    pv = preview_sweeps(d, plan, look_params())
    assert pv.approved and [p.label for p in pv.paths][-1] == "sweep 1"
    assert pv.paths[0].label == "to sweep 1" and np.allclose(pv.paths[0].q_path[0], d.robot.q, atol=1e-6)
    # the pass at the gate's ceiling, a few seconds of robot time with the move to it
    from echogui.devices.motion import planned_duration

    assert 1.5 < planned_duration(pv.motions[-1]) < 4.0 and pv.duration_s < 12.0


def _truth_levels(population: str, T_B_P) -> tuple[float, float]:
    from echogui.devices.sim.trials import draw_trial

    fam, s, k = population.split(":")
    lm = draw_trial(fam, int(s), int(k)).patient.landmarks_m
    T = invert_T(planning.DEFAULT_LAYOUT.T_B_bed) @ np.asarray(T_B_P, float)
    y = {n: transform_points(T, np.asarray(v, float)[None])[0][1] for n, v in lm.items()}
    return max(y["sternoclavicular_joint_left"], y["sternoclavicular_joint_right"]), y["xiphisternal_junction"]


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.xdist_group("live_world")
def test_a_live_first_look_finds_a_patient_off_the_marks_and_saves_it(tmp_path):
    from test_stored_calibration_check import fresh_loopback_host

    from echogui.devices.profile import DeviceProfile
    from echogui.workflow.connect import connect
    from echogui.workflow.sweeps import plan_sweeps

    population = "tune:0:0"  # arms at the sides, 13 cm toward the feet of the bed's marks
    devices = connect(DeviceProfile(robot_host=fresh_loopback_host(), population=population, seed=1))
    session = Session.create(tmp_path)
    try:
        plan = plan_first_look(devices, planning.NOMINAL_T_C_L)
        assert plan.all_approved, plan.verdicts
        stages = []
        look = run_first_look(devices, session, plan, planning.NOMINAL_T_C_L, progress=lambda s, f: stages.append(s))
        assert look.found, look.message
        assert any(s.startswith("first look: sweep 1/1") for s in stages), stages
        sc, xs = _truth_levels(population, devices.world.info["patient_T_B"])
        assert abs(look.chest.info["clavicle_P_m"] - sc) < 0.05, (look.chest.info, sc)
        assert 2.0 < look.robot_s < 20.0 and 2.0 < look.pass_s < 4.0
        assert "first look found" in look.message
        # the sweeps over it: approved, moved toward the feet with the patient
        nominal = plan_sweeps(devices, planning.NOMINAL_T_C_L, clearance_m=0.10, speed_m_s=0.1)
        found = plan_sweeps(devices, planning.NOMINAL_T_C_L, clearance_m=0.10, speed_m_s=0.1, chest=look.chest)
        assert found.all_approved, found.verdicts
        assert found.paths[0].T_start[1, 3] < nominal.paths[0].T_start[1, 3] - 0.05
        # saved, and the session opens strictly with it
        again = Session.open(session.path, strict=True)
        assert again.has("first_look") and again.has("first_look_capture")
        rec = again.load_first_look()
        assert rec["found"] is True and rec["robot_s"] > 0 and rec["chest"]["clavicle_P_m"] == pytest.approx(
            look.chest.info["clavicle_P_m"])
    finally:
        devices.close()
