"""Sweeps aimed by the planner are the planner's; aimed at the patient they follow the patient."""

import numpy as np
import pytest

from echogui.core import planning
from echogui.devices.sim.patient import PatientSpec, Placement, realize
from echogui.devices.sim.sweep_aim import SweepSpec, sweep_paths_for


def test_the_planner_aim_is_the_planners_sweeps():
    a = sweep_paths_for(SweepSpec(), planning.DEFAULT_LAYOUT)
    b = planning.sweep_paths(planning.chest_region(planning.DEFAULT_LAYOUT), planning.NOMINAL_T_C_L)
    for p, q in zip(a, b):
        np.testing.assert_allclose(p.T_start, q.T_start)
        np.testing.assert_allclose(p.T_end, q.T_end)


def test_end_shifts_move_the_ends_along_the_head_axis():
    base = sweep_paths_for(SweepSpec(), planning.DEFAULT_LAYOUT)
    moved = sweep_paths_for(SweepSpec(end_shifts_m=((0.03, -0.04), (-0.05, 0.02))), planning.DEFAULT_LAYOUT)
    for p, q, (s0, s1) in zip(base, moved, ((0.03, -0.04), (-0.05, 0.02))):
        np.testing.assert_allclose(q.T_start[:3, 3] - p.T_start[:3, 3], [0.0, s0, 0.0], atol=1e-12)
        np.testing.assert_allclose(q.T_end[:3, 3] - p.T_end[:3, 3], [0.0, s1, 0.0], atol=1e-12)
        np.testing.assert_allclose(q.T_start[:3, :3], p.T_start[:3, :3])


def test_the_patient_aim_follows_the_patient_not_the_bed_marks():
    at_marks = realize(PatientSpec(body="tune-06"))
    moved = realize(PatientSpec(body="tune-06", placement=Placement(shift_m=(0.06, -0.12))))
    spec = SweepSpec(aim="patient")
    a = sweep_paths_for(spec, planning.DEFAULT_LAYOUT, at_marks.landmarks_m, at_marks.T_B_P)
    b = sweep_paths_for(spec, planning.DEFAULT_LAYOUT, moved.landmarks_m, moved.T_B_P)
    for p, q in zip(a, b):
        np.testing.assert_allclose(q.T_start[:3, 3] - p.T_start[:3, 3], [0.06, -0.12, 0.0], atol=1e-9)
    planner = sweep_paths_for(SweepSpec(), planning.DEFAULT_LAYOUT, moved.landmarks_m, moved.T_B_P)
    assert not np.allclose(planner[0].T_start, b[0].T_start, atol=0.03)
    with pytest.raises(ValueError):
        sweep_paths_for(spec, planning.DEFAULT_LAYOUT)


@pytest.mark.parametrize("bad", [dict(aim="hand"), dict(tilts_deg=(40.0, 0.0)), dict(speed_m_s=1.0),
                                 dict(end_shifts_m=((0.2, 0.0), (0.0, 0.0))), dict(lateral_offsets_m=(0.07,)),
                                 dict(clearance_m=0.0)])
def test_sweep_spec_validation(bad):
    with pytest.raises(ValueError):
        SweepSpec(**bad)
