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


class _Robot:
    """A robot standing still at q: what the previews read of it."""

    def __init__(self, q):
        self.q = np.asarray(q, float)
        self.T_B_C = kin.fk(self.q, kin.tcp_transform())

    def state(self):
        return self


class _Devices:
    envelope = workcell_envelope(DEFAULT_LAYOUT)
    layout = DEFAULT_LAYOUT

    def __init__(self, q=None):
        self.robot = _Robot(default_start_q() if q is None else q)


def test_sweep_preview_keeps_each_verdict():
    q0 = np.asarray(default_start_q())
    T0 = kin.fk(q0, kin.tcp_transform())
    T1 = T0.copy()
    T1[1, 3] -= 0.1
    env = _Devices.envelope
    ok = env.approve_linear(T0, T1, 0.05, 0.5, q_from=q0)
    planned = PlannedSweeps([SweepPath(T0, T1, 0.05), SweepPath(T0, T1, 0.05)],
                            [(True, []), (False, ["path crosses the head-side safety plane"])], [ok, None])
    pv = preview_sweeps(_Devices(q0), planned)  # the robot at the first sweep's start: no transfer
    assert not pv.approved and [p.approved for p in pv.paths] == [True, False]
    assert pv.reasons == ["sweep 2: path crosses the head-side safety plane"]
    assert len(pv.motions) == 1 and pv.duration_s > 0
    assert np.allclose(pv.paths[0].q_path[0], q0, atol=1e-6)


def test_the_sweeps_preview_shows_the_transfers_the_capture_runs():
    """From where the robot is to the first sweep, that sweep, on to the second from where the
    first ends (each from the end it reaches sooner, as `sweep_capture` plans them)."""
    from echogui.core.planning import NOMINAL_T_C_L
    from echogui.devices.acquisition import AcquisitionParams
    from echogui.devices.capture import plan_sweep_start
    from echogui.workflow.sweeps import plan_sweeps

    d = _Devices()
    planned = plan_sweeps(d, NOMINAL_T_C_L, clearance_m=0.15, speed_m_s=0.05)
    assert planned.all_approved
    pv = preview_sweeps(d, planned)
    assert pv.approved and not pv.reasons
    labels = [p.label for p in pv.paths]
    assert labels[0] == "to sweep 1" and labels.count("sweep 1") == 1 and labels.count("sweep 2") == 1
    assert labels.index("to sweep 2") > labels.index("sweep 1")
    assert np.allclose(pv.paths[0].q_path[0], d.robot.q, atol=1e-6)  # it starts where the arm is
    # every motion starts where the one before it ended: one continuous path of the arm
    for a, b in zip(pv.paths, pv.paths[1:]):
        assert np.allclose(a.q_path[-1], b.q_path[0], atol=1e-4)
    # the first transfer is the one the capture would run from here
    transfer, T_first, _ = plan_sweep_start(d.envelope, d.robot.state(), planned.paths[0], AcquisitionParams())
    assert np.allclose(pv.motions[len(transfer) - 1].T_to, T_first, atol=1e-6)
    first = labels.index("sweep 1")
    assert np.allclose(kin.fk(pv.paths[first].q_path[0], kin.tcp_transform()), T_first, atol=1e-6)


def test_the_run_reuses_the_previewed_transfers_only_while_nothing_changed():
    """The sweeps' transfers the preview planned are what the run gets (no second route
    search), for the same paths and parameters while the gate's obstacles are the same; a new
    obstacle set, other paths or other parameters: planned again."""
    from dataclasses import replace

    from echogui.core.planning import NOMINAL_T_C_L
    from echogui.devices.acquisition import AcquisitionParams
    from echogui.workflow.sweeps import plan_sweeps, reused_starts

    d = _Devices()
    d.envelope = workcell_envelope(DEFAULT_LAYOUT)  # its own gate: its obstacles change below
    params = AcquisitionParams()
    planned = plan_sweeps(d, NOMINAL_T_C_L, clearance_m=0.15, speed_m_s=0.05)
    pv = preview_sweeps(d, planned, params)
    starts = reused_starts(pv, d, planned.paths, params)
    assert starts is not None and len(starts) == 2
    # they are the motions drawn: the transfer to each sweep, then the sweep
    (t1, first1, _), (t2, first2, _) = starts
    assert [m.T_to.tobytes() for m in t1] == [m.T_to.tobytes() for m in pv.motions[:len(t1)]]
    assert np.allclose(pv.motions[len(t1)].T_from, first1) and t2 and np.allclose(t2[-1].T_to, first2)
    assert reused_starts(pv, d, planned.paths[::-1], params) is None
    assert reused_starts(pv, d, planned.paths, replace(params, move_speed_m_s=0.1)) is None
    assert reused_starts(None, d, planned.paths, params) is None
    d.envelope.update_obstacles(np.array([[0.3, 0.2, 0.1]]))
    assert reused_starts(pv, d, planned.paths, params) is None


def test_a_refused_transfer_is_drawn_red_with_the_gates_reason():
    """A robot that cannot leave where it stands (the probe down near the chest, where the gate
    refuses every transfer): the transfer in red, its reason, and the sweeps still drawn."""
    from echogui.core.planning import NOMINAL_T_C_L
    from echogui.workflow.sweeps import plan_sweeps

    d = _Devices()
    planned = plan_sweeps(d, NOMINAL_T_C_L, clearance_m=0.15, speed_m_s=0.05)
    T = np.asarray(planned.paths[0].T_start, float).copy()
    T[2, 3] -= 0.13  # 2 cm over the chest
    assert not d.envelope.check_pose(T).ok
    q = kin.ik_closest(T, np.asarray(planned.approved[0].q_from), kin.tcp_transform())
    d.robot = _Robot(q)
    pv = preview_sweeps(d, planned)
    assert not pv.approved and pv.reasons and pv.reasons[0].startswith("the move to sweep 1")
    assert not pv.paths[0].approved and pv.paths[0].label == "to sweep 1"
    assert [p.label for p in pv.paths if p.approved] == ["sweep 1", "sweep 2"]


def test_the_retreat_preview_is_the_retreat_that_runs():
    """From near the chest (where the gate refuses every transfer): the straight move back along
    the probe axis to where the transfer gate accepts the TCP, approved against the scanned
    surface; nothing to draw once the probe is clear."""
    from echogui.core.planning import NOMINAL_T_C_L
    from echogui.devices.acquisition import AcquisitionParams
    from echogui.workflow.preview import preview_retreat
    from echogui.workflow.sweeps import plan_sweeps

    d = _Devices()
    planned = plan_sweeps(d, NOMINAL_T_C_L, clearance_m=0.15, speed_m_s=0.05)
    T = np.asarray(planned.paths[0].T_start, float).copy()
    T[2, 3] -= 0.13
    d.robot = _Robot(kin.ik_closest(T, np.asarray(planned.approved[0].q_from), kin.tcp_transform()))
    # the scanned skin 3 cm under the probe
    rng = np.random.default_rng(0)
    xy = T[:2, 3] + rng.uniform(-0.15, 0.15, (4000, 2))
    surface = np.c_[xy, np.full(len(xy), T[2, 3] - 0.03)]
    pv = preview_retreat(d, surface)
    assert pv.approved and len(pv.motions) == 1 and [p.label for p in pv.paths] == ["retreat"]
    m = pv.motions[0]
    assert np.allclose(pv.paths[0].q_path[0], d.robot.q, atol=1e-6)
    back = m.T_to[:3, 3] - T[:3, 3]
    assert np.allclose(back / np.linalg.norm(back), -T[:3, 2], atol=1e-6)  # along the probe axis, out
    assert d.envelope.check_pose(m.T_to).ok and 0 < np.linalg.norm(back) <= AcquisitionParams().max_retreat_m
    d.robot = _Robot(m.q_to)
    assert preview_retreat(d, surface).paths == []  # clear: no retreat


class _World:
    board_T_B = DEFAULT_LAYOUT.board_T_B


class _Stored:
    from echogui.core.planning import NOMINAL_T_C_L as T_C_L


def test_the_calibration_tour_preview_is_the_tour_the_capture_plans():
    """Before a calibration: every transfer of the fast plan's tour from where the robot is, each
    approved by the gate, one continuous path of the arm through the planned poses; the quick
    check's 4 poses likewise."""
    from echogui.workflow.calibrate import planned_check_poses, planned_poses, preview_calibration

    d = _Devices()
    d.world = _World()
    pv = preview_calibration(d)
    st = d.robot.state()
    poses, _plan = planned_poses(d, st.T_B_C, q_now=st.q)
    assert pv.approved and not pv.reasons and pv.poses == len(poses) >= 7
    assert np.allclose(pv.paths[0].q_path[0], d.robot.q, atol=1e-6)
    for a, b in zip(pv.paths, pv.paths[1:]):
        assert np.allclose(a.q_path[-1], b.q_path[0], atol=1e-4)
    tour = motion.plan_calibration_tour(d.envelope, st.T_B_C, st.q, poses)
    assert len(pv.motions) == sum(len(ms) for ms in tour)
    ends = [kin.fk(p.q_path[-1], kin.tcp_transform()) for p in pv.paths]
    for T in poses:  # every planned pose is where a motion of the preview ends
        assert min(np.linalg.norm(E[:3, 3] - T[:3, 3]) for E in ends) < 1e-4
    assert pv.paths[-1].label == f"to pose {len(poses)}"
    assert "Calibration tour" in pv.summary("Calibration tour") and "green" in pv.summary("x")
    check = preview_calibration(d, stored=_Stored())
    assert check.approved and check.poses == len(planned_check_poses(d, _Stored(), st.T_B_C)) == 4
    assert check.paths[-1].label == "to check pose 4"


def test_a_tour_pose_outside_the_envelope_is_drawn_red_with_the_reason():
    from echogui.workflow.preview import preview_tour

    d = _Devices()
    st = d.robot.state()
    good = np.array(st.T_B_C, float)
    good[:3, 3] += [0.05, -0.05, -0.05]
    bad = good.copy()
    bad[2, 3] = DEFAULT_LAYOUT.T_B_bed[2, 3] - 0.3  # under the bed
    bad[:3, 3] += [-0.5, 0.0, 0.0]
    pv = preview_tour(d, st.T_B_C, st.q, np.stack([good, bad]))
    assert not pv.approved and pv.reasons and pv.reasons[0].startswith("pose 2")
    assert [p.approved for p in pv.paths][-1] is False and any(p.approved for p in pv.paths)
    assert "REFUSED" in pv.summary("Calibration tour")


def test_the_run_reuses_the_previewed_tour_only_while_nothing_changed():
    """calibrate / check_stored run the tour the operator saw (not planned again) when the robot
    stands where the preview started and the choices are the same; else they plan afresh."""
    import dataclasses

    from echogui.devices.acquisition import AcquisitionParams
    from echogui.workflow.calibrate import _reused, preview_calibration

    d = _Devices()
    d.world = _World()
    pv = preview_calibration(d)
    r = _reused(pv, d, None, AcquisitionParams())
    assert r is not None and len(r["tour"]) == len(r["poses"]) == pv.poses and r["cal_plan"] is not None
    assert _reused(pv, d, 20, AcquisitionParams()) is None  # the fixed 20-pose set was asked for
    assert _reused(pv, d, None, dataclasses.replace(AcquisitionParams(), move_speed_m_s=0.1)) is None
    check = preview_calibration(d, stored=_Stored())
    assert _reused(check, d, "check", AcquisitionParams(), _Stored.T_C_L) is not None
    assert _reused(check, d, "check", AcquisitionParams(), _Stored.T_C_L + 0.01) is None  # another calibration
    q = np.asarray(d.robot.q, float).copy()
    q[0] += 0.05
    d.robot = _Robot(q)  # the robot moved since
    assert _reused(pv, d, None, AcquisitionParams()) is None
