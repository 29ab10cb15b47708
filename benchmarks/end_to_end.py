"""The whole acquisition on the simulated world, through the real protocols: calibration
capture + solve, the two sweeps, reconstruction; timings and the errors against the world's
ground truth.

    .venv/bin/python benchmarks/end_to_end.py [--phantom male_thin] [--seed 1] [--plan fast|fixed]
        [--move-speed 0.25] [--sweep-speed 0.05] [--poses 20] [--session-dir DIR]

`--plan fast` (the default, the app's): core.calibration_planning.calibration_plan with the schedule that
stops when the solved sigma meets its target (core.calibration_schedule); `--plan fixed`: the
`--poses` D-optimal set at `--revolutions` each (the protocol before issue 14).

The world (`python -m echogui.devices.sim`) runs as its own process on a loopback address;
the app side is `URRobot` (ur_rtde) and `RPLidarC1` (pyserial on the world's pty), every
motion approved by the safety gate. Prints per stage wall time, the extrinsic error of the
calibrated T_C_L against the world's true mount (target <= 1 mm / 0.2 deg), and the raw
cloud's distance to the phantom mesh where the world placed it (in-body points: median
target <= ~3 mm, the C1's noise).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core import calibration_planning, planning
from echogui.core.calibration import CalibrationParams, calibrate
from echogui.core.calibration_schedule import CalibrationSchedule
from echogui.core.reconstruction import ReconstructionParams, reconstruct
from echogui.core.session import Session
from echogui.devices.acquisition import AcquisitionParams
from echogui.devices.capture import calibrate_capture, sweep_capture
from echogui.devices.lidar.c1 import RPLidarC1
from echogui.devices.profile import DeviceProfile, start_world
from echogui.devices.robot.ur import URRobot
from echogui.devices.safety import SafetyConfig, SafetyEnvelope
from echogui.devices.sim.mount import TRUE_T_C_L
from echogui.devices.sim.scene import build_scene


def extrinsic_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg)."""
    dt = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    dr = float(np.degrees(Rotation.from_matrix(T_est[:3, :3].T @ T_true[:3, :3]).magnitude()))
    return dt, dr


def body_distances(points: np.ndarray, phantom: str, patient_T_B: np.ndarray) -> tuple[np.ndarray, int]:
    """Distances of the points nearest the body (rather than bed, board, room) to the body
    mesh placed where the world placed it; and how many points that is."""
    import open3d as o3d

    scene = build_scene(phantom, with_bed=True, with_board=True, patient_T_B=patient_T_B)
    rc = o3d.t.geometry.RaycastingScene()
    ids = {}
    for m in scene.meshes:
        gid = rc.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                               o3d.core.Tensor(np.asarray(m.faces, np.uint32)))
        ids[gid] = m.name
    q = o3d.core.Tensor(np.asarray(points, np.float32))
    closest = rc.compute_closest_points(q)
    gid = closest["geometry_ids"].numpy()
    on_body = np.array([ids.get(int(g)) == "body" for g in gid], bool)
    d = np.linalg.norm(closest["points"].numpy().astype(float) - points, axis=1)
    return d[on_body], int(on_body.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phantom", default="male_thin")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--plan", choices=("fast", "fixed"), default="fast")
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--revolutions", type=int, default=AcquisitionParams.revolutions_per_pose,
                    help="LiDAR revolutions recorded per calibration pose")
    ap.add_argument("--move-speed", type=float, default=0.25, help="transfer speed, m/s (gate limit 0.25)")
    ap.add_argument("--sweep-speed", type=float, default=0.05, help="sweep speed, m/s (planned default 0.05)")
    ap.add_argument("--robot-host", default="127.0.93.1")
    ap.add_argument("--session-dir", default=None)
    ap.add_argument("--stale-after-s", type=float, default=1.0,
                    help="robot state silence taken as a lost robot (the driver's default 0.4 s trips "
                         "falsely when other jobs load a 2-core machine)")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON line too")
    args = ap.parse_args()

    params = AcquisitionParams(move_speed_m_s=args.move_speed, move_acc_m_s2=1.2, joint_speed_rad_s=1.05,
                               joint_acc_rad_s2=1.4, settle_s=0.2, revolutions_per_pose=args.revolutions)
    times: dict[str, float] = {}
    t = time.perf_counter()
    world = start_world(DeviceProfile(robot_host=args.robot_host, phantom=args.phantom, seed=args.seed), timeout_s=60)
    robot = URRobot(world.robot_host, stale_after_s=args.stale_after_s)
    lidar = RPLidarC1(world.lidar_port)
    try:
        robot.connect(20.0)
        lidar.open()
        times["world start + connect"] = time.perf_counter() - t
        envelope = SafetyEnvelope(SafetyConfig(**planning.DEFAULT_LAYOUT.safety_hints()))
        session = Session.create(args.session_dir or tempfile.mkdtemp(prefix="echogui-e2e-"), "benchmark")

        t = time.perf_counter()
        schedule = None
        if args.plan == "fast":
            st = robot.state()
            plan = calibration_planning.calibration_plan(world.board_T_B, st.T_B_C, q_start=st.q)
            poses = plan.poses
            schedule = CalibrationSchedule(plan, np.asarray(world.board_T_B, float))
        else:
            poses = calibration_planning.calibration_poses(world.board_T_B, n=args.poses, seed=0)
        capture = calibrate_capture(robot, lidar, envelope, poses, session, None, None, params, schedule=schedule)
        times["calibration capture"] = time.perf_counter() - t
        t = time.perf_counter()
        result = calibrate(capture, CalibrationParams())
        session.save_calibration(result)
        times["calibration solve"] = time.perf_counter() - t
        dt, dr = extrinsic_error(result.T_C_L, TRUE_T_C_L)
        dt0, dr0 = extrinsic_error(planning.NOMINAL_T_C_L, TRUE_T_C_L)

        t = time.perf_counter()
        paths = planning.sweep_paths(planning.chest_region(planning.DEFAULT_LAYOUT), result.T_C_L,
                                     speed_m_s=args.sweep_speed)
        sweeps, complete = sweep_capture(robot, lidar, envelope, paths, session, None, None, None, params)
        times["sweeps"] = time.perf_counter() - t
        t = time.perf_counter()
        cloud = reconstruct(session.load_sweeps(), result.T_C_L, ReconstructionParams())
        session.save_raw_cloud(cloud)
        times["reconstruct"] = time.perf_counter() - t

        d, n_body = body_distances(cloud.points, args.phantom, np.asarray(world.info["patient_T_B"], float))
        lstats = lidar.stats()
    finally:
        lidar.close()
        robot.disconnect()
        world.stop()

    plan_text = (f"fast plan, {len(capture['tcp_poses'])} poses recorded" if args.plan == "fast"
                 else f"{args.poses} poses x {args.revolutions} revolutions")
    print(f"phantom {args.phantom}, seed {args.seed}, {plan_text}, "
          f"transfers {args.move_speed} m/s, sweeps {args.sweep_speed} m/s")
    for k, v in times.items():
        print(f"  {k:24s} {v:7.2f} s")
    print(f"  {'total':24s} {sum(times.values()):7.2f} s")
    print(f"extrinsic error: {dt * 1e3:.3f} mm, {dr:.3f} deg   (nominal mount: {dt0 * 1e3:.1f} mm, {dr0:.2f} deg; "
          f"target <= 1 mm, 0.2 deg)  RMS {result.overall_rms_m * 1e3:.2f} mm, "
          f"sigma t {np.max(result.sigma_translation_m) * 1e3:.2f} mm, {result.n_poses_used} poses used")
    print(f"raw cloud: {len(cloud)} points, {n_body} on the body; distance to the phantom mesh: median "
          f"{np.median(d) * 1e3:.2f} mm, 95 % {np.percentile(d, 95) * 1e3:.2f} mm (target median <= 3 mm)")
    print(f"capture: {len(capture['pose_index'])} calibration samples, {len(sweeps['lidar_t'])} sweep samples, "
          f"complete {complete}; LiDAR resyncs {lstats.resyncs}, dropped bytes {lstats.dropped_bytes}")
    print(f"session: {session.path}")
    if args.json:
        print(json.dumps({"times_s": times, "extrinsic_error_mm": dt * 1e3, "extrinsic_error_deg": dr,
                          "surface_median_mm": float(np.median(d) * 1e3),
                          "surface_p95_mm": float(np.percentile(d, 95) * 1e3), "n_body_points": n_body,
                          "params": dataclasses.asdict(params) | {"calibration": None}}))


if __name__ == "__main__":
    main()
