"""The end-to-end proof through the real protocols: the simulated world (a separate process
speaking RTDE to ur_rtde and the C1 protocol on a pty to our pyserial driver) is calibrated
with 20 planned poses, solved, swept twice and reconstructed, and the results are held
against the world's ground truth: the true mount and the phantom mesh where the world laid
it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from echogui.core import calibration_planning, planning
from echogui.core.calibration import CalibrationParams, calibrate
from echogui.core.reconstruction import ReconstructionParams, reconstruct
from echogui.core.session import Session
from echogui.devices.capture import calibrate_capture, sweep_capture
from echogui.devices.sim.mount import TRUE_T_C_L
from echogui.devices.sim.scene import build_scene

# One xdist worker for the live-world tests (see tests/gui/test_flow.py).
pytestmark = [pytest.mark.usefixtures("no_leaked_threads"), pytest.mark.xdist_group("live_world")]


def extrinsic_error(T_est, T_true):
    """(translation error m, rotation error deg)."""
    return (float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])),
            float(np.degrees(Rotation.from_matrix(T_est[:3, :3].T @ T_true[:3, :3]).magnitude())))


def body_distances(points, phantom, patient_T_B):
    """Distance to the body mesh of the points closest to the body (rather than the bed,
    the board or the room), the phantom placed where the world placed it."""
    import open3d as o3d

    scene = build_scene(phantom, with_bed=True, with_board=True, patient_T_B=patient_T_B)
    rc = o3d.t.geometry.RaycastingScene()
    names = {}
    for m in scene.meshes:
        names[rc.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                               o3d.core.Tensor(np.asarray(m.faces, np.uint32)))] = m.name
    closest = rc.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
    on_body = np.array([names.get(int(g)) == "body" for g in closest["geometry_ids"].numpy()], bool)
    d = np.linalg.norm(closest["points"].numpy().astype(float) - points, axis=1)
    return d[on_body]


@pytest.mark.slow
@pytest.mark.parametrize("world", ["male_thin"], indirect=True)
def test_calibrate_sweep_reconstruct_through_the_protocols(world, robot, lidar, envelope, session, fast):
    assert world.info["phantom"] == "male_thin"
    # -- calibration: 20 poses planned around the board where the world's ready line puts it
    poses = calibration_planning.calibration_poses(world.board_T_B, n=20, seed=0)
    progress = []
    # 20 revolutions a pose, as benchmarks/end_to_end.py: the 1 mm bound is the system's, at the
    # recording length meant for it. The bedside default (10) has a 1-sigma of ~0.5 mm along the
    # probe axis, so one calibration in a few lands just past 1 mm there (see AcquisitionParams).
    fast = replace(fast, revolutions_per_pose=20)
    capture = calibrate_capture(robot, lidar, envelope, poses, session, lambda s, f: progress.append(f), None, fast)
    assert progress[-1] == 1.0 and len(capture["tcp_poses"]) == 20
    # tcp_poses are what the robot reported while recording; the sim lands on the plan
    np.testing.assert_allclose(capture["tcp_poses"][:, :3, 3], poses[:, :3, 3], atol=1e-4)
    # whole revolutions per pose at ~10 Hz, 5 kHz: ~500 samples each
    counts = np.bincount(capture["pose_index"], minlength=20)
    n = fast.revolutions_per_pose * 500
    assert counts.min() > 0.9 * n and counts.max() < 1.1 * n
    saved = Session.open(session.path).load_calibration_capture()
    np.testing.assert_array_equal(saved["range_m"], capture["range_m"])

    result = calibrate(saved, CalibrationParams())
    session.save_calibration(result)
    dt, dr = extrinsic_error(result.T_C_L, TRUE_T_C_L)
    dt0, dr0 = extrinsic_error(planning.NOMINAL_T_C_L, TRUE_T_C_L)
    assert dt0 > 0.005 and dr0 > 3.0  # the mount really was off: there was something to find
    assert dt <= 0.001 and dr <= 0.2, f"extrinsic error {dt * 1e3:.2f} mm, {dr:.3f} deg"
    assert result.n_poses_used >= 18

    # -- the two planned sweeps at the planned speed, planned with the calibrated mount
    paths = planning.sweep_paths(planning.chest_region(planning.DEFAULT_LAYOUT), result.T_C_L)
    assert all(p.speed_m_s >= 0.05 for p in paths)
    sweeps, complete = sweep_capture(robot, lidar, envelope, paths, session, None, None, None, fast)
    assert complete and set(np.unique(sweeps["sweep_index"])) == {0, 1}

    # -- reconstruct from what is on disk (captured data is saved before it is used)
    on_disk = Session.open(session.path).load_sweeps()
    cloud = reconstruct(on_disk, result.T_C_L, ReconstructionParams())
    session.save_raw_cloud(cloud)
    assert cloud.counts["outside_robot_time"] < 0.01 * cloud.counts["samples"]
    d = body_distances(cloud.points, "male_thin", np.asarray(world.info["patient_T_B"], float))
    # the sweeps saw the chest, not just the bed: about half the in-sector points (~12k of ~23k)
    assert len(d) > 8000
    assert np.median(d) <= 0.003, f"median distance to the phantom {np.median(d) * 1e3:.2f} mm"
    assert np.percentile(d, 90) <= 0.008
    s = Session.open(session.path)
    assert {"calibration_capture", "calibration", "sweeps", "raw_cloud"} <= set(s.manifest["files"])
    assert s.manifest["files"]["sweeps"]["complete"] is True
