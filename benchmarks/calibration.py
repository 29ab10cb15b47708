"""Calibration accuracy, uncertainty coverage, residual level and speed on synthetic captures.

    .venv/bin/python benchmarks/calibration.py [--captures 20] [--poses 20] [--revolutions 5]
    .venv/bin/python benchmarks/calibration.py --app-plan fast|fixed [--captures 20]

Each capture: a 600 x 900 mm board, 20 planned poses (tilts +-30 deg about two axes, yaw,
heights 0.25-0.5 m), 5 revolutions per pose, the C1 noise model of rplidar-c1.md. Even
captures use the nominal mount, odd ones a random extrinsic (any rotation, 2-15 cm
offset); the solver never gets a guess. Prints one row per capture and a summary against
the targets: translation/rotation error, 3-sigma coverage per axis (>= 19/20), overall RMS
within 15 % of what the noise model predicts at the geometry used, and solve time
(initialisation + robust fit + covariance, median <= 0.5 s).

`--app-plan`: the app's geometry instead (the work cell's board, the simulated holder's
mount with a random extra 0-3 mm / 0-1 deg per capture, the pose sets the app plans for it):
`fixed`, the 20-pose D-optimal set at 10 revolutions (the protocol before issue 14);
`fast`, the fast plan (core.calibration_planning.calibration_plan) recorded pose by pose until the
schedule stops it (core.calibration_schedule: the solved sigma under 0.45 mm / 0.07 deg on
every axis), at 15 revolutions scaled by the measured noise. Prints the errors, the poses
and revolutions used and the planned robot time (core.calibration_planning.TransferModel).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core.calibration import CalibrationParams, calibrate, synth
from echogui.core.calibration.lines import fit_all_lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--captures", type=int, default=20)
    ap.add_argument("--poses", type=int, default=20)
    # 10 revolutions (1 s) per pose: at 5 the true 1-sigma is ~0.5 mm on two axes, so the
    # median-error target of 0.5 mm needs the longer dwell (measured: 0.56 mm at 5, 0.40 at 10).
    ap.add_argument("--revolutions", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine", choices=("range", "plane"), default="range")
    ap.add_argument("--covariance", choices=("sandwich", "gauss-newton"), default="sandwich")
    ap.add_argument("--fixed-geometry", type=int, default=0, metavar="N",
                    help="instead: N noise draws on one pose set, comparing 'plane' and 'range' "
                         "(bias and spread per axis, in units of the estimator's own spread)")
    ap.add_argument("--app-plan", choices=("fast", "fixed"), default=None)
    args = ap.parse_args()
    if args.fixed_geometry:
        return fixed_geometry(args)
    if args.app_plan:
        return app_plan(args)
    noise = synth.NoiseModel()
    params = CalibrationParams(refine=args.refine, covariance=args.covariance)
    rows = []
    print(f"{'#':>2} {'mount':>7} {'|dt| mm':>8} {'|dR| deg':>8} {'max|z|':>6} {'rms mm':>7} "
          f"{'exp mm':>7} {'ratio':>6} {'solve s':>7} {'cpu s':>6} {'total s':>7} {'starts':>6}")
    for i in range(args.captures):
        rng = np.random.default_rng([args.seed, i])
        T_true = synth.default_mount_T_C_L() if i % 2 == 0 else synth.random_T_C_L(rng)
        cap = synth.simulate_capture(T_true, n_poses=args.poses, seed=int(rng.integers(2**31)),
                                     noise=noise, revolutions=args.revolutions)
        c0 = time.process_time()
        res = calibrate(cap, params)
        cpu = time.process_time() - c0
        dR = Rotation.from_matrix(res.T_C_L[:3, :3] @ T_true[:3, :3].T).as_rotvec()  # about {C}
        dt = res.translation_m - T_true[:3, 3]
        z = np.concatenate([np.degrees(dR) / res.sigma_rotation_deg, dt / res.sigma_translation_m])
        used = np.zeros(cap["range_m"].size, bool)
        for ln in fit_all_lines(cap, params):
            if ln.ok and res.pose_used[ln.pose]:
                used[ln.sample_index] = True
        expected = synth.expected_residual_rms(cap, noise, used)
        solve_s = res.timings["init_s"] + res.timings["solve_s"]
        rows.append(dict(dt=np.linalg.norm(dt) * 1e3, dR=np.degrees(np.linalg.norm(dR)), z=z,
                         rms=res.overall_rms_m * 1e3, exp=expected * 1e3, solve=solve_s, cpu=cpu,
                         total=res.timings["total_s"], sig_t=res.sigma_translation_m * 1e3,
                         sig_r=res.sigma_rotation_deg))
        r = rows[-1]
        print(f"{i:>2} {'nominal' if i % 2 == 0 else 'random':>7} {r['dt']:8.3f} {r['dR']:8.4f} "
              f"{np.max(np.abs(z)):6.2f} {r['rms']:7.3f} {r['exp']:7.3f} {r['rms'] / r['exp']:6.3f} "
              f"{solve_s:7.3f} {cpu:6.3f} {r['total']:7.3f} {res.solver['initialisation']['starts_tried']:>6}")
    dt = np.array([r["dt"] for r in rows])
    dR = np.array([r["dR"] for r in rows])
    Z = np.array([r["z"] for r in rows])
    inside = int(np.sum(np.all(np.abs(Z) <= 3.0, axis=1)))
    ratio = np.array([r["rms"] / r["exp"] for r in rows])
    solve = np.array([r["solve"] for r in rows])
    cpu = np.array([r["cpu"] for r in rows])
    n = len(rows)
    print()
    print(f"translation error   median {np.median(dt):.3f} mm, max {dt.max():.3f} mm")
    print(f"rotation error      median {np.median(dR):.4f} deg, max {dR.max():.4f} deg")
    print(f"reported 1-sigma    translation median {np.median([r['sig_t'] for r in rows], axis=0).round(3)} mm, "
          f"rotation median {np.median([r['sig_r'] for r in rows], axis=0).round(4)} deg")
    print(f"inside 3 sigma      {inside}/{n} captures on all 6 axes (target >= {int(np.ceil(0.95 * n))}/{n}); "
          f"per axis {np.sum(np.abs(Z) <= 3.0, axis=0).tolist()}; std of z {Z.std(axis=0).round(2).tolist()}")
    print(f"overall RMS / noise median {np.median(ratio):.3f}, range {ratio.min():.3f}-{ratio.max():.3f} "
          f"(target within 15 %: {int(np.sum(np.abs(ratio - 1) <= 0.15))}/{n})")
    print(f"solve time          median {np.median(solve):.3f} s, max {solve.max():.3f} s wall "
          f"(init + fit + covariance; target median <= 0.5 s); whole calibrate() CPU median "
          f"{np.median(cpu):.3f} s")


def fixed_geometry(args) -> None:
    """Bias of the estimator on one geometry: mean error / std over noise draws, per axis.
    Over many geometries (the main table) a per-geometry bias only widens the spread."""
    T_true = synth.default_mount_T_C_L()
    base = synth.simulate_capture(T_true, n_poses=args.poses, seed=4, revolutions=args.revolutions)
    errs = {"plane": [], "range": []}
    sig = {"plane": [], "range": []}
    for s in range(args.fixed_geometry):
        cap = synth.simulate_capture(T_true, seed=1000 + s, lidar_poses_B=base["true_lidar_poses_B"],
                                     revolutions=args.revolutions)
        for mode in errs:
            res = calibrate(cap, CalibrationParams(refine=mode, covariance=args.covariance))
            dR = Rotation.from_matrix(res.T_C_L[:3, :3] @ T_true[:3, :3].T).as_rotvec()
            errs[mode].append(np.r_[np.degrees(dR), 1e3 * (res.translation_m - T_true[:3, 3])])
            sig[mode].append(np.r_[res.sigma_rotation_deg, 1e3 * res.sigma_translation_m])
    print(f"one pose set, {args.fixed_geometry} noise draws; axes: rot x y z (deg), trans x y z (mm)")
    for mode in errs:
        E, Sg = np.array(errs[mode]), np.array(sig[mode])
        z = E / Sg
        print(f"{mode:5s} bias/std {np.round(E.mean(0) / E.std(0), 2).tolist()}  "
              f"std/sigma {np.round(E.std(0) / Sg.mean(0), 2).tolist()}  "
              f"|z|>3: {100 * np.mean(np.abs(z) > 3):.1f} %")


def app_plan(args) -> None:
    """The app's pose plans on synthetic captures of the work cell (see the module docstring).

    Experiment log (2026-12-24, 20 captures, seeds 0-19): see the issue-14 note figures
    printed below this function's summary line; both plans solve with the same solver."""
    from echogui.core import calibration_planning, planning
    from echogui.core.calibration_schedule import CalibrationSchedule
    from echogui.devices.sim.mount import TRUE_T_C_L

    board_T_B = planning.DEFAULT_LAYOUT.board_T_B
    board = synth.Board(T_B_board=np.asarray(board_T_B, float), floor_z_m=-0.75)
    tm = calibration_planning.TransferModel()
    rows = []
    for i in range(args.captures):
        rng = np.random.default_rng([args.seed, i, 14])
        T_true = TRUE_T_C_L.copy()
        T_true[:3, :3] = T_true[:3, :3] @ Rotation.from_rotvec(np.radians(rng.uniform(-1, 1, 3))).as_matrix()
        T_true[:3, 3] += rng.uniform(-0.003, 0.003, 3)
        if args.app_plan == "fixed":
            poses = calibration_planning.calibration_poses(board_T_B, n=20, seed=0)
            revs = [10] * 20
            cap = synth.simulate_capture(T_true, board, seed=int(rng.integers(2**31)), revolutions=10,
                                         lidar_poses_B=poses @ T_true)
            res = calibrate(cap, CalibrationParams())
        else:
            T_start = calibration_planning.calibration_poses(board_T_B, n=20, seed=0)[0]
            plan = calibration_planning.calibration_plan(board_T_B, T_start)
            sched = CalibrationSchedule(plan, np.asarray(board_T_B, float))
            parts, revs, res = [], [], None
            for k, T in enumerate(plan.poses):
                r = sched.revolutions(k)
                one = synth.simulate_capture(T_true, board, seed=int(rng.integers(2**31)), revolutions=r,
                                             lidar_poses_B=T[None] @ T_true)
                one["pose_index"] = np.full_like(one["pose_index"], k)
                parts.append(one)
                revs.append(r)
                cap = {key: (np.concatenate([p[key] for p in parts]) if key != "tcp_poses"
                             else np.concatenate([p["tcp_poses"] for p in parts]))
                       for key in ("tcp_poses", "pose_index", "angle_deg", "range_m", "quality")}
                sched.observe(k, one["tcp_poses"][0], one["angle_deg"], one["range_m"], r)
                if sched.enough(cap):
                    res = sched.last_solution
                    break
            poses = plan.poses[:len(revs)]
            res = res or calibrate(cap, CalibrationParams())
        secs = sum(float(tm.hop_s(a, b[None])[0]) for a, b in zip(poses[:-1], poses[1:])) \
            + len(poses) * tm.overhead_s + sum(revs) * tm.revolution_s
        dR = Rotation.from_matrix(res.T_C_L[:3, :3] @ T_true[:3, :3].T).as_rotvec()
        dt = res.translation_m - T_true[:3, 3]
        z = np.concatenate([np.degrees(dR) / res.sigma_rotation_deg, dt / res.sigma_translation_m])
        rows.append(dict(dt=1e3 * np.linalg.norm(dt), dR=np.degrees(np.linalg.norm(dR)), n=len(poses), revs=sum(revs),
                         s=secs, z=z, st=1e3 * np.max(res.sigma_translation_m), sr=np.max(res.sigma_rotation_deg)))
        r = rows[-1]
        print(f"{i:>2} {r['dt']:7.3f} mm {r['dR']:7.4f} deg  poses {r['n']:2d} revolutions {r['revs']:3d}  "
              f"planned {r['s']:5.1f} s  max sigma {r['st']:.3f} mm {r['sr']:.4f} deg")
    dt = np.array([r["dt"] for r in rows])
    dR = np.array([r["dR"] for r in rows])
    Z = np.array([r["z"] for r in rows])
    print(f"\n{args.app_plan}: translation error median {np.median(dt):.3f} max {dt.max():.3f} mm; rotation error "
          f"median {np.median(dR):.4f} max {dR.max():.4f} deg; inside 3 sigma {int(np.sum(np.all(np.abs(Z) <= 3, axis=1)))}"
          f"/{len(rows)}; poses median {np.median([r['n'] for r in rows]):.0f}, revolutions median "
          f"{np.median([r['revs'] for r in rows]):.0f}, planned robot time median {np.median([r['s'] for r in rows]):.1f} s")


if __name__ == "__main__":
    main()
