"""The plan shown before a motion: the same plan the motion runs, with the gate's verdict."""

import numpy as np

from echogui.core import kinematics as kin
from echogui.core.planning import DEFAULT_LAYOUT
from echogui.devices import motion
from echogui.devices.robot.kinematics import default_start_q
from echogui.workflow.connect import workcell_envelope
from echogui.workflow.preview import approved_paths, preview_sweeps, refused_path
from echogui.workflow.sweeps import PlannedSweeps
from echogui.core.planning import SweepPath


def test_the_move_plan_is_the_motion_that_runs():
    env = workcell_envelope(DEFAULT_LAYOUT)
    q0 = np.asarray(default_start_q())
    T0 = kin.fk(q0, kin.tcp_transform())
    target = T0.copy()
    target[:3, 3] += [0.05, -0.10, -0.05]
    motions = motion.plan_move_to_pose(env, T0, q0, target)
    paths = approved_paths(motions)
    assert all(p.approved for p in paths)
    assert np.allclose(paths[0].q_path[0], q0, atol=1e-6)
    assert np.allclose(kin.fk(paths[-1].q_path[-1], kin.tcp_transform())[:3, 3], target[:3, 3], atol=1e-6)


def test_a_refused_line_is_drawn_as_far_as_the_arm_reaches():
    q0 = np.asarray(default_start_q())
    T0 = kin.fk(q0, kin.tcp_transform())
    far = T0.copy()
    far[:3, 3] += [0.0, 2.0, 0.0]  # out of reach
    p = refused_path(T0, far, q0)
    assert not p.approved and 1 <= len(p.q_path) < 24
    assert np.allclose(p.q_path[0], q0)


class _Devices:
    envelope = workcell_envelope(DEFAULT_LAYOUT)


def test_sweep_preview_keeps_each_verdict():
    q0 = np.asarray(default_start_q())
    T0 = kin.fk(q0, kin.tcp_transform())
    T1 = T0.copy()
    T1[1, 3] -= 0.1
    env = _Devices.envelope
    ok = env.approve_linear(T0, T1, 0.05, 0.5, q_from=q0)
    planned = PlannedSweeps([SweepPath(T0, T1, 0.05), SweepPath(T0, T1, 0.05)],
                            [(True, []), (False, ["path crosses the head-side safety plane"])], [ok, None])
    pv = preview_sweeps(_Devices(), planned)
    assert not pv.approved and [p.approved for p in pv.paths] == [True, False]
    assert pv.reasons == ["sweep 2: path crosses the head-side safety plane"]
    assert pv.motions == [ok] and pv.duration_s > 0
