"""Captures through the real protocols: the calibration tour saved pose by pose, sweeps recorded
only while sweeping and saved as they go, each from the end reached sooner, and the device
faults (LiDAR unplugged, garbage on the serial line, protective stop, robot lost) each ending
in one clear message with what was captured kept on disk."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from echogui.core import calibration_planning, planning
from echogui.core.errors import DegenerateCalibrationError
from echogui.core.reconstruction import ReconstructionParams, reconstruct
from echogui.core.session import Session
from echogui.devices import acquisition as acq
from echogui.devices import capture, motion
from echogui.devices.capture import plan_sweep_start
from echogui.devices.motion import planned_duration
from echogui.devices.robot import kinematics as kin
from echogui.devices.robot.errors import RobotDisconnected
from echogui.devices.safety import SafetyEnvelope

from acquisition_helpers import LAYOUT, chained, distance_to_segment, manifest, short_sweeps, still

# One xdist worker for the live-world tests (see tests/gui/test_flow.py).
pytestmark = [pytest.mark.usefixtures("no_leaked_threads"), pytest.mark.xdist_group("live_world")]

T_FT = kin.tcp_transform()


@pytest.fixture
def gate(cell_config):
    """The work cell's gate without a world (planning only)."""
    return SafetyEnvelope(cell_config())


def test_each_sweep_starts_at_the_end_the_robot_reaches_sooner(gate):
    """From the board the straight move reaches the head end of the first sweep (4.9 s)
    where the feet end takes a detour across the base (8.1 s); the second sweep then starts
    where the first ended. Either way it is the planned line."""
    params = acq.AcquisitionParams()
    poses = calibration_planning.calibration_poses(LAYOUT.board_T_B, n=20, seed=0)
    tour = motion.plan_calibration_tour(gate, kin.DEFAULT_START_TCP, kin.default_start_q(T_FT),
                                     poses[calibration_planning.calibration_tour(poses, kin.DEFAULT_START_TCP)], params)
    last = tour[-1][-1]
    st = type("State", (), {"T_B_C": np.asarray(last.T_to), "q": np.asarray(last.q_to)})()
    p1, p2 = planning.sweep_paths(planning.chest_region(LAYOUT), planning.NOMINAL_T_C_L)
    ms, first, end = plan_sweep_start(gate, st, p1, params)
    chained(gate, ms, st.T_B_C, first)
    forward = motion.plan_transfer(gate, st.T_B_C, st.q, p1.T_start, params)
    backward = motion.plan_transfer(gate, st.T_B_C, st.q, p1.T_end, params)
    quicker = min((forward, p1.T_start), (backward, p1.T_end), key=lambda o: sum(planned_duration(m) for m in o[0]))
    np.testing.assert_array_equal(first, quicker[1])
    assert {first.tobytes(), end.tobytes()} == {p1.T_start.tobytes(), p1.T_end.tobytes()}
    # the second sweep: from the end of the first, its own nearer end, a short move
    st2 = type("State", (), {"T_B_C": end, "q": kin.ik_closest(end, np.asarray(ms[-1].q_to), T_FT)})()
    ms2, first2, _ = plan_sweep_start(gate, st2, p2, params)
    assert abs((first2[:3, 3] - end[:3, 3]) @ planning.chest_region(LAYOUT).head_axis) < 1e-6  # same end
    assert np.linalg.norm(first2[:3, 3] - end[:3, 3]) < 0.10  # beside it, the sweeps' lateral spacing
    assert sum(planned_duration(m) for m in ms2) < 1.5
    # without the option, the planned direction
    _ms, first3, end3 = plan_sweep_start(gate, st2, p2, acq.AcquisitionParams(sweep_from_either_end=False))
    np.testing.assert_array_equal(first3, p2.T_start)
    np.testing.assert_array_equal(end3, p2.T_end)


def test_a_degenerate_calibration_plan_is_refused_before_the_robot_moves(robot, lidar, envelope, session, fast):
    poses = calibration_planning.calibration_poses(LAYOUT.board_T_B, n=20, seed=0).copy()
    poses[:, :3, :3] = poses[0, :3, :3]  # translations only: every scan plane parallel
    before = robot.state().T_B_C
    t0 = time.monotonic()
    with pytest.raises(DegenerateCalibrationError, match="share one orientation") as e:
        capture.calibrate_capture(robot, lidar, envelope, poses, session, params=fast)
    assert "To fix" in str(e.value)
    time.sleep(0.1)  # the refusal takes milliseconds: let the state stream cover the window
    _, T = robot.history.window(t0 - 0.05, time.monotonic())
    assert len(T) > 10 and np.abs(T[:, :3, 3] - before[:3, 3]).max() < 1e-6
    assert not lidar.scanning and "calibration_capture" not in manifest(session)["files"]


def test_a_plan_with_a_pose_outside_the_envelope_is_refused_before_moving(robot, lidar, envelope, session, fast):
    poses = calibration_planning.calibration_poses(LAYOUT.board_T_B, n=20, seed=0).copy()
    poses[3, 2, 3] = LAYOUT.T_B_bed[2, 3] - 0.05  # below the mattress top
    before = robot.state().T_B_C
    with pytest.raises(acq.PlanRefused, match="pose 4: .*within 30 mm of the bed"):
        capture.calibrate_capture(robot, lidar, envelope, poses, session, params=fast)
    assert np.linalg.norm(robot.state().T_B_C[:3, 3] - before[:3, 3]) < 1e-6
    paths = short_sweeps()
    low = planning.SweepPath(paths[0].T_start, paths[0].T_end.copy(), 0.05)
    low.T_end[2, 3] = LAYOUT.T_B_bed[2, 3] + 0.15  # ends inside the chest envelope
    with pytest.raises(acq.PlanRefused, match="sweep 1: .*body region"):
        capture.sweep_capture(robot, lidar, envelope, [low, paths[1]], session, params=fast)
    assert np.linalg.norm(robot.state().T_B_C[:3, 3] - before[:3, 3]) < 1e-6
    assert "sweeps" not in manifest(session)["files"]


def test_calibration_is_saved_after_every_pose_and_stop_keeps_what_was_captured(robot, lidar, envelope, session,
                                                                                 fast):
    import dataclasses

    poses = calibration_planning.calibration_poses(LAYOUT.board_T_B, n=20, seed=0)
    stop, stages, on_disk = threading.Event(), [], []

    def progress(stage, fraction):
        stages.append(stage)
        if stage.startswith("moving to pose"):  # what is on disk before each move
            e = manifest(session)["files"].get("calibration_capture")
            on_disk.append(None if e is None else
                           len(Session.open(session.path).load_calibration_capture()["tcp_poses"]))
        if stage == "moving to pose 3/20":
            stop.set()

    with pytest.raises(acq.AcquisitionAborted, match=r"stopped at pose 3/20: stopped by the operator \(2 of 20 poses "
                                                     r"captured, saved\)") as e:
        capture.calibrate_capture(robot, lidar, envelope, poses, session, progress, stop,
                              dataclasses.replace(fast, revolutions_per_pose=2))
    assert e.value.partial and on_disk == [None, 1, 2]
    kept = Session.open(session.path).load_calibration_capture()
    assert kept["tcp_poses"].shape == (2, 4, 4) and set(np.unique(kept["pose_index"])) == {0, 1}
    # the reported poses, which the simulated robot reaches exactly
    np.testing.assert_allclose(kept["tcp_poses"], poses[:2], atol=1e-4)
    assert 900 < np.sum(kept["pose_index"] == 1) < 1100  # two whole revolutions, ~500 samples each
    assert still(robot) < 1e-5 and not lidar.scanning


def test_sweeps_record_only_while_sweeping_and_are_saved_as_they_go(robot, lidar, envelope, session, fast):
    paths = short_sweeps()
    saves, done = [], threading.Event()

    def watch():  # what an observer of the session folder sees during the sweeps
        while not done.wait(0.1):
            e = manifest(session)["files"].get("sweeps")
            if e and (not saves or saves[-1] != (e["samples"], e["complete"])):
                saves.append((e["samples"], e["complete"]))

    watcher = threading.Thread(target=watch, name="test-watcher")
    watcher.start()
    live = []
    try:
        arrays, complete = capture.sweep_capture(robot, lidar, envelope, paths, session,
                                             on_samples=lambda b, i: live.append((len(b.t), i)), params=fast)
    finally:
        done.set()
        watcher.join(5.0)
    assert complete
    incremental = [n for n, c in saves if not c]
    assert len(incremental) >= 4 and incremental == sorted(incremental)  # ~1 s apart over ~9 s of sweeping
    assert manifest(session)["files"]["sweeps"]["complete"] is True
    on_disk = Session.open(session.path).load_sweeps()
    for k, v in arrays.items():
        np.testing.assert_array_equal(on_disk[k], v)
    assert sum(n for n, _ in live) == len(arrays["lidar_t"])
    assert set(np.unique(arrays["sweep_index"])) == {0, 1}
    assert np.all(np.diff(arrays["robot_t"]) > 0)
    # Every sample was taken while the robot was on its sweep's line: the reported pose at
    # the sample's time lies on that sweep between its ends (none from transfers).
    from echogui.core.geometry import interpolate_poses

    T, ok = interpolate_poses(arrays["lidar_t"], arrays["robot_t"], arrays["robot_tcp_poses"])
    assert ok.mean() > 0.995
    for i, p in enumerate(paths):
        sel = ok & (arrays["sweep_index"] == i)
        d, s = distance_to_segment(T[sel, :3, 3], p.T_start[:3, 3], p.T_end[:3, 3])
        assert d.max() < 0.0005
        assert s.max() - s.min() > 0.95  # and they cover the whole sweep
        # at 5 kHz: 0.2 m at 5 cm/s + ramps is ~4.5 s of samples
        assert 4.0 * 5000 < sel.sum() < 5.5 * 5000
    # the second sweep started at the end where the first one ended (no travel back over the chest)
    head = planning.chest_region(LAYOUT).head_axis
    last0 = T[ok & (arrays["sweep_index"] == 0)][-1, :3, 3]
    first1 = T[ok & (arrays["sweep_index"] == 1)][0, :3, 3]
    assert abs((first1 - last0) @ head) < 0.01
    cloud = reconstruct(on_disk, planning.NOMINAL_T_C_L, ReconstructionParams())
    assert len(cloud) > 10000


def test_sweeps_run_the_transfers_planned_ahead_when_the_robot_is_where_they_start(robot, lidar, envelope, session,
                                                                                  fast, monkeypatch):
    """Starts planned ahead (a preview's) are run as planned, with no route search in the
    capture; a start that does not begin where the robot is gets planned from there."""
    paths = short_sweeps()
    st = robot.state()
    t1, first1, last1 = plan_sweep_start(envelope, st, paths[0], fast)
    q1 = np.asarray(t1[-1].q_to) if t1 else np.asarray(st.q)
    after1 = type("State", (), {"T_B_C": last1, "q": kin.ik_closest(last1, q1, T_FT)})()
    ahead = [(t1, first1, last1), plan_sweep_start(envelope, after1, paths[1], fast)]
    calls = []
    real = capture.plan_sweep_start

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(capture, "plan_sweep_start", counted)
    arrays, complete = capture.sweep_capture(robot, lidar, envelope, paths, session, params=fast, starts=ahead)
    assert complete and set(np.unique(arrays["sweep_index"])) == {0, 1}
    assert calls == []  # both transfers were the ones planned ahead
    # from where the robot now stands (the second sweep's end) the first planned start is stale
    arrays, complete = capture.sweep_capture(robot, lidar, envelope, paths[:1], session, params=fast,
                                             starts=ahead[:1])
    assert complete and calls == [1]


def _inject_after(world, n_samples: int, line: str, marks: dict):
    """An on_samples callback that sends `line` to the world once n_samples were recorded."""
    count = [0]

    def on_samples(block, i):
        count[0] += len(block.t)
        if count[0] >= n_samples and "sent" not in marks:
            marks["sent"] = time.monotonic()
            marks["reply"] = world.command(line)
            marks["replied"] = time.monotonic()

    return on_samples


def test_stop_mid_sweep_keeps_the_capture_marked_incomplete(world, robot, lidar, envelope, session, fast):
    stop = threading.Event()
    count = [0]

    def on_samples(block, i):
        count[0] += len(block.t)
        if count[0] > 5000:
            stop.set()

    with pytest.raises(acq.AcquisitionAborted, match="stopped by the operator; the .* samples captured so far are "
                                                     "saved, marked incomplete") as e:
        capture.sweep_capture(robot, lidar, envelope, short_sweeps(), session, stop=stop, on_samples=on_samples,
                          params=fast)
    assert e.value.partial
    assert manifest(session)["files"]["sweeps"]["complete"] is False
    assert len(Session.open(session.path).load_sweeps()["lidar_t"]) == count[0]
    assert still(robot) < 1e-5 and not lidar.scanning


@pytest.mark.slow
def test_lidar_unplugged_mid_sweep(world, robot, lidar, envelope, session, fast):
    marks = {}
    with pytest.raises(acq.AcquisitionError, match="during sweep 1/2: .*LiDAR.*; the .* samples captured so far "
                                                   "are saved, marked incomplete") as e:
        capture.sweep_capture(robot, lidar, envelope, short_sweeps(), session,
                          on_samples=_inject_after(world, 5000, "lidar unplug", marks), params=fast)
    assert marks["reply"] == "ok"
    assert e.value.partial and not isinstance(e.value, acq.AcquisitionAborted)
    assert manifest(session)["files"]["sweeps"]["complete"] is False
    kept = Session.open(session.path).load_sweeps()
    assert len(kept["lidar_t"]) >= 5000 and set(np.unique(kept["sweep_index"])) == {0}
    # the robot was stopped on the sweep, not left to run on blind
    assert still(robot) < 1e-5
    p = short_sweeps()[0]
    assert np.linalg.norm(robot.state().T_B_C[:3, 3] - p.T_end[:3, 3]) > 0.02


@pytest.mark.slow
def test_random_bytes_on_the_line_are_resynchronised_and_the_capture_completes(world, robot, lidar, envelope,
                                                                              session, fast):
    marks = {}
    arrays, complete = capture.sweep_capture(robot, lidar, envelope, short_sweeps(), session,
                                         on_samples=_inject_after(world, 5000, "lidar inject_garbage 100000", marks),
                                         params=fast)
    assert marks["reply"] == "ok" and complete
    st = lidar.stats()
    # the garbage was seen, thrown away and counted: a resync, and (nearly) all 10^5 bytes
    # dropped (a random byte passes the node checks now and then, then fails the chain)
    assert st.resyncs >= 1 and st.dropped_bytes >= 95_000
    assert manifest(session)["files"]["sweeps"]["complete"] is True
    # What was kept is still the scene: returns within 2 cm of the bed/body surfaces. The C1
    # model's own outliers and mixed pixels leave ~1.1 % beyond that with or without garbage
    # (measured: 98.9 % within 2 cm both ways); decoded garbage would add far points.
    cloud = reconstruct(arrays, planning.NOMINAL_T_C_L, ReconstructionParams())
    from echogui.devices.sim.mount import TRUE_T_C_L

    cloud_true = reconstruct(arrays, TRUE_T_C_L, ReconstructionParams())
    assert len(cloud) == len(cloud_true) > 10000
    d = _scene_distance(world, cloud_true.points)
    assert np.mean(d < 0.02) > 0.98


def _scene_distance(world, points):
    import open3d as o3d

    from echogui.devices.sim.scene import build_scene

    scene = build_scene(world.info["phantom"], with_bed=True, with_board=True,
                        patient_T_B=np.asarray(world.info["patient_T_B"], float))
    rc = o3d.t.geometry.RaycastingScene()
    for m in scene.meshes:
        rc.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                         o3d.core.Tensor(np.asarray(m.faces, np.uint32)))
    return rc.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


@pytest.mark.slow
def test_protective_stop_mid_sweep_aborts_it_and_recovery_works(world, robot, lidar, envelope, session, tmp_path,
                                                                fast):
    marks = {}
    paths = short_sweeps()
    with pytest.raises(acq.AcquisitionError, match="during sweep 1/2: .*protective stop.*recover the protective "
                                                   "stop.*saved, marked incomplete") as e:
        capture.sweep_capture(robot, lidar, envelope, paths, session,
                          on_samples=_inject_after(world, 5000, "pstop", marks), params=fast)
    assert marks["reply"] == "ok" and e.value.partial
    assert robot.state().protective_stopped and still(robot) < 1e-5
    assert manifest(session)["files"]["sweeps"]["complete"] is False
    robot.recover_protective_stop()
    assert robot.fault() is None
    again = Session.create(tmp_path, "after-recovery")
    arrays, complete = capture.sweep_capture(robot, lidar, envelope, paths[:1], again, params=fast)
    assert complete and len(arrays["lidar_t"]) > 4 * 5000
    # it ran the whole line, from whichever end was reached sooner (sweep_from_either_end)
    at = robot.state().T_B_C[:3, 3]
    assert min(np.linalg.norm(at - T[:3, 3]) for T in (paths[0].T_start, paths[0].T_end)) < 0.002


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["close", "silent"])
def test_robot_lost_mid_sweep_is_detected_within_half_a_second(world, lidar, session, mode, fast, cell_config):
    from echogui.devices.robot.ur import URRobot

    # The driver's own staleness limit (0.4 s), not the relaxed one the other tests use.
    robot = URRobot(world.robot_host)
    robot.connect(20.0)
    try:
        envelope = SafetyEnvelope(cell_config())
        marks, seen, done = {}, {}, threading.Event()

        def watch():  # when the driver reports the loss (what the acquisition reacts to)
            while not done.wait(0.002):
                if "sent" in marks and isinstance(robot.fault(), RobotDisconnected):
                    seen["t"] = time.monotonic()
                    return

        watcher = threading.Thread(target=watch, name="test-watcher")
        watcher.start()
        try:
            with pytest.raises(acq.AcquisitionError, match="during sweep 1/2: .*state stream lost.*connection to "
                                                           "the robot was lost.*saved, marked incomplete") as e:
                capture.sweep_capture(robot, lidar, envelope, short_sweeps(), session,
                                  on_samples=_inject_after(world, 5000, f"drop {mode}", marks), params=fast)
            raised = time.monotonic()
        finally:
            done.set()
            watcher.join(5.0)
        assert "sent" in marks, f"the robot was reported lost before the drop was injected: {e.value}"
        assert marks["reply"] == "ok"
        assert seen["t"] - marks["sent"] <= 0.5, f"reported {seen['t'] - marks['sent']:.3f} s after the drop"
        # and the acquisition stopped, saved and said so right after (the save takes ~0.1 s)
        assert raised - seen["t"] < 0.4
        assert isinstance(robot.fault(), RobotDisconnected) and not robot.is_connected()
        assert e.value.partial
        kept = Session.open(session.path).load_sweeps()
        assert manifest(session)["files"]["sweeps"]["complete"] is False and len(kept["lidar_t"]) >= 5000
    finally:
        # Let the link come back before tearing down: ur_rtde's control client keeps
        # reconnecting in its own thread, and a reset peer under that thread aborts the
        # process (an uncaught C++ exception in ur_rtde 1.6.5), taking the test worker along.
        world.command("clear")
        robot.disconnect()
