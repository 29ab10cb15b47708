"""Calibration accuracy, uncertainty coverage, residual level and speed on synthetic captures.

    .venv/bin/python benchmarks/calibration.py [--captures 20] [--scenario both|present|clutter]
    .venv/bin/python benchmarks/calibration.py --app-plan fast|fixed [--captures 20]
    .venv/bin/python benchmarks/calibration.py --driver-check   # the samples the C1 driver would keep

Two scenarios, 20 seeded captures each, printed one after the other and then side by side:

*present*: a 600 x 900 mm board, 20 planned poses (tilts +-30 deg about two axes, yaw,
heights 0.25-0.5 m), 10 revolutions per pose, the C1 noise model of rplidar-c1.md, the
analytic ray cast of `core.calibration.synth` (board and a floor far below). Even captures
use the nominal mount, odd ones a random extrinsic (any rotation, 2-15 cm offset); the
solver never gets a guess. Targets: translation/rotation error, 3-sigma coverage per axis
(>= 19/20), overall RMS within 15 % of what the noise model predicts at the geometry used,
solve time (initialisation + robust fit + covariance, median <= 0.5 s).

*clutter* (issue 11): the simulated work cell of `devices.sim` (Open3D ray casting, the C1
model with mixed pixels at depth edges): the board leans 10 deg on a side table larger than
it, so the table top and the floor share the sector; 20 poses taught by hand
(`capture.taught_calibration_poses`: LiDAR 0.25-0.60 m above the board, tool roll/pitch
within +-25 deg, yaw +-45 deg, >= 60 % of the sector's returns on the board), 5 revolutions
a pose, a true mount misaligned by up to 3 deg / 6 mm from the nominal. Each capture is also
solved by the *oracle*: the same estimator on exactly the board's returns (the simulator's
per-sample truth: the board's front face, no mixed pixels, no outliers), the best any sample
selection can do; and by the RANSAC lines alone (`select_rounds=0`, the method before).
Targets: median <= 0.6 mm / 0.05 deg, worst <= 1.0 mm / 0.1 deg, true error inside 3 sigma
in >= 19/20, median within 1.2x the oracle's.

Measured 2026-12-25 (2 cores, shared machine, `benchmarks/calibration.py`, the defaults):
- clutter, 5 revolutions: ours median 0.97 mm / 0.069 deg, worst 2.37 mm / 0.358 deg,
  19/20 inside 3 sigma; the oracle 0.90 mm / 0.062 deg, worst 2.47 mm / 0.272 deg; the lines
  alone 1.97 mm / 0.147 deg, 13/20 inside 3 sigma. Ours / oracle (medians) 1.07 / 1.11; ours
  sits 0.34 mm / 0.052 deg (median) from the oracle fit, the lines alone 2.2x the oracle.
  The absolute targets are below what the oracle reaches on this pose design: with
  roll/pitch within +-25 deg the translation along the probe is the weak direction (1-sigma
  ~0.9 mm at 5 revolutions), so no selection of these returns can give a 0.6 mm median; the
  issue's own oracle figures (0.66, 0.81 mm) agree.
- present: median 0.40 mm / 0.044 deg before and after the selection; calibrate() CPU
  median 0.47 s (0.28 s with the lines alone, 0.56 s when the rounds always ran three).

`--driver-check` (2026-12-25): each pose's samples through the C1 driver's plausibility check
first (as standard nodes; what it drops is removed): present 0.408 mm / 0.0445 deg median, 19/20
(without: 0.402 / 0.0443), 0.20 % of the samples dropped; clutter 0.991 mm / 0.0636 deg, 20/20
(without: 0.972 / 0.0692, 19/20), 0.40 % dropped (the noise model's outliers, most of it).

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--captures", type=int, default=20)
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--scenario", choices=("both", "present", "clutter"), default="both")
    # 10 revolutions (1 s) per pose: at 5 the true 1-sigma is ~0.5 mm on two axes, so the
    # median-error target of 0.5 mm needs the longer dwell (measured: 0.56 mm at 5, 0.40 at 10).
    ap.add_argument("--revolutions", type=int, default=10)
    ap.add_argument("--clutter-revolutions", type=float, default=5.0,
                    help="revolutions per pose in the clutter scenario (issue 11: 5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine", choices=("range", "plane"), default="range")
    ap.add_argument("--covariance", choices=("sandwich", "gauss-newton"), default="sandwich")
    ap.add_argument("--fixed-geometry", type=int, default=0, metavar="N",
                    help="instead: N noise draws on one pose set, comparing 'plane' and 'range' "
                         "(bias and spread per axis, in units of the estimator's own spread)")
    ap.add_argument("--app-plan", choices=("fast", "fixed"), default=None)
    ap.add_argument("--driver-check", action="store_true",
                    help="calibrate on the samples the C1 driver emits: each pose's samples as standard nodes "
                         "through its plausibility check (devices.lidar.plausibility), the dropped ones removed")
    args = ap.parse_args()
    if args.fixed_geometry:
        return fixed_geometry(args)
    if args.app_plan:
        return app_plan(args)
    params = CalibrationParams(refine=args.refine, covariance=args.covariance)
    summaries = {}
    if args.scenario in ("both", "present"):
        summaries["present"] = present(args, params)
    if args.scenario in ("both", "clutter"):
        summaries["clutter"] = clutter(args, params)
    print()
    print("side by side (median / max over the captures; targets: present no regression from "
          "0.40 mm / 0.044 deg; clutter median <= 0.6 mm / 0.05 deg, max <= 1.0 mm / 0.1 deg, "
          ">= 19/20 inside 3 sigma, median <= 1.2 x oracle)")
    print(f"{'scenario':<22} {'dt med mm':>9} {'dt max':>7} {'dR med deg':>10} {'dR max':>7} {'in 3s':>6}")
    for name, sm in summaries.items():
        for label, r in sm.items():
            inside = "" if r.get("inside") is None else f"{r['inside']}/{r['n']}"
            print(f"{name + ' ' + label:<22} {np.median(r['dt']):9.3f} {np.max(r['dt']):7.3f} "
                  f"{np.median(r['dR']):10.4f} {np.max(r['dR']):7.4f} {inside:>6}")


def driver_check(cap: dict, truth: dict | None = None) -> tuple[dict, dict | None, int]:
    """The capture as the C1 driver would have emitted it: each pose's samples encoded as
    standard nodes and passed through the driver's plausibility check; (capture, truth with its
    per-sample arrays cut alike, samples dropped)."""
    from echogui.devices.lidar import protocol as P
    from echogui.devices.lidar.plausibility import SampleCheck

    keep = np.ones(cap["range_m"].size, bool)
    q = cap.get("quality", np.full(keep.size, 40, np.uint8))
    for k in np.unique(cap["pose_index"]):
        idx = np.flatnonzero(cap["pose_index"] == k)
        a = np.asarray(cap["angle_deg"], float)[idx]
        start = np.r_[False, (np.diff(a) < -180) & (a[1:] < 1.0)]
        nodes, _ = P.decode_nodes(P.encode_nodes(a, cap["range_m"][idx], q[idx], start))
        _, ok = SampleCheck().check(nodes, final=True)
        keep[idx] = ok
    n = keep.size
    out = {key: (v[keep] if isinstance(v, np.ndarray) and v.shape[:1] == (n,) and key != "tcp_poses" else v)
           for key, v in cap.items()}
    if truth is not None and "sample_truth" in truth:
        st = {key: (v[keep] if isinstance(v, np.ndarray) and v.shape[:1] == (n,) else v)
              for key, v in truth["sample_truth"].items()}
        truth = {**truth, "sample_truth": st}
    return out, truth, int(n - keep.sum())


def _print_checked(checked: list) -> None:
    if checked:
        d, n = (sum(c[i] for c in checked) for i in (0, 1))
        print(f"driver's plausibility check: dropped {d} of {n} samples ({100 * d / n:.3f} %)")


def _errors(T: np.ndarray, T_true: np.ndarray):
    """(|dt| mm, |dR| deg, dR rotation vector about {C} (rad), dt (m))."""
    dR = Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).as_rotvec()
    dt = T[:3, 3] - T_true[:3, 3]
    return np.linalg.norm(dt) * 1e3, np.degrees(np.linalg.norm(dR)), dR, dt


def _z(res, T_true) -> np.ndarray:
    _, _, dR, dt = _errors(res.T_C_L, T_true)
    return np.concatenate([np.degrees(dR) / res.sigma_rotation_deg, dt / res.sigma_translation_m])


def present(args, params) -> dict:
    print("present scenario: synthetic board and floor, planned poses, "
          f"{args.revolutions} revolutions a pose")
    noise = synth.NoiseModel()
    rows = []
    checked = []
    print(f"{'#':>2} {'mount':>7} {'|dt| mm':>8} {'|dR| deg':>8} {'max|z|':>6} {'rms mm':>7} "
          f"{'exp mm':>7} {'ratio':>6} {'solve s':>7} {'cpu s':>6} {'total s':>7} {'starts':>6}")
    for i in range(args.captures):
        rng = np.random.default_rng([args.seed, i])
        T_true = synth.default_mount_T_C_L() if i % 2 == 0 else synth.random_T_C_L(rng)
        cap = synth.simulate_capture(T_true, n_poses=args.poses, seed=int(rng.integers(2**31)),
                                     noise=noise, revolutions=args.revolutions)
        if args.driver_check:
            cap, _, dropped = driver_check(cap)
            checked.append((dropped, cap["range_m"].size + dropped))
        c0 = time.process_time()
        res = calibrate(cap, params)
        cpu = time.process_time() - c0
        dt_mm, dR_deg, _, _ = _errors(res.T_C_L, T_true)
        z = _z(res, T_true)
        used = np.zeros(cap["range_m"].size, bool)
        used[res.residual_sample] = True
        expected = synth.expected_residual_rms(cap, noise, used)
        solve_s = res.timings["init_s"] + res.timings["solve_s"]
        rows.append(dict(dt=dt_mm, dR=dR_deg, z=z, rms=res.overall_rms_m * 1e3, exp=expected * 1e3,
                         solve=solve_s, cpu=cpu, total=res.timings["total_s"],
                         sig_t=res.sigma_translation_m * 1e3, sig_r=res.sigma_rotation_deg))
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
    _print_checked(checked)
    return {"ours": {"dt": dt, "dR": dR, "inside": inside, "n": n}}


def oracle_fit(capture: dict, truth: dict, params) -> np.ndarray:
    """The estimator on exactly the board's returns (the simulator's per-sample truth) in the
    sector, started at the true extrinsic: -> T_C_L."""
    from echogui.core.calibration import solver as S
    from echogui.core.geometry import make_T, polar_to_lidar_points, sector_mask, valid_return_mask

    st = truth["sample_truth"]
    keep = (sector_mask(capture["angle_deg"], *params.sector_deg)
            & valid_return_mask(capture["range_m"], params.min_range_m, params.max_range_m)
            & st["on_board"] & ~st["mixed"] & ~st["outlier"])
    tcp = capture["tcp_poses"]
    sets = [polar_to_lidar_points(capture["angle_deg"][keep & (capture["pose_index"] == k)],
                                  capture["range_m"][keep & (capture["pose_index"] == k)]) for k in range(len(tcp))]
    prob = S.Problem.build(tcp, sets)
    T0 = np.asarray(truth["T_C_L"], dtype=float)
    sol = S.solve(prob, S.start_from_rotation(T0[:3, :3], prob, T0[:3, 3]), params.f_scale_m, xtol=1e-6)
    if params.refine == "range":
        sol = S.solve(prob, sol.x, params.f_scale_m, mode="range")
    R, t, *_ = S.unpack(sol.x)
    return make_T(R, t)


def clutter(args, params) -> dict:
    from dataclasses import replace

    from echogui.devices.sim import capture as simcap
    from echogui.devices.sim import mount

    print(f"\nclutter scenario: board leaning 10 deg on a side table, table top and floor in view, "
          f"taught poses, {args.clutter_revolutions:g} revolutions a pose")
    print(f"{'#':>2} {'ours mm':>8} {'deg':>7} {'oracle mm':>9} {'deg':>7} {'lines mm':>8} {'deg':>7} "
          f"{'vs orc mm':>9} {'deg':>7} {'max|z|':>6} {'aside %':>7} {'poses':>5} {'cpu s':>6}")
    lines_only = replace(params, select_rounds=0)
    checked = []
    out = {k: {"dt": [], "dR": []} for k in ("ours", "oracle", "lines only")}
    inside = {"ours": 0, "lines only": 0}
    vs = []
    for i in range(args.captures):
        rng = np.random.default_rng([args.seed, 11, i])
        T_true = mount.true_T_C_L(rng.uniform(-3.0, 3.0, 3), rng.uniform(-0.006, 0.006, 3))
        opts = simcap.SimOptions(phantom=None, seed=1000 + i, board_lean_deg=10.0, pose_design="taught",
                                 n_poses=args.poses, revolutions=args.clutter_revolutions, T_C_L_true=T_true)
        cap, truth = simcap.simulate_calibration(opts)
        if args.driver_check:
            cap, truth, dropped = driver_check(cap, truth)
            checked.append((dropped, cap["range_m"].size + dropped))
        c0 = time.process_time()
        res = calibrate(cap, params)
        cpu = time.process_time() - c0
        res0 = calibrate(cap, lines_only)
        T_orc = oracle_fit(cap, truth, params)
        row = {"ours": _errors(res.T_C_L, T_true), "oracle": _errors(T_orc, T_true),
               "lines only": _errors(res0.T_C_L, T_true)}
        for k, e in row.items():
            out[k]["dt"].append(e[0])
            out[k]["dR"].append(e[1])
        z = _z(res, T_true)
        inside["ours"] += int(np.all(np.abs(z) <= 3.0))
        inside["lines only"] += int(np.all(np.abs(_z(res0, T_true)) <= 3.0))
        d_orc = _errors(res.T_C_L, T_orc)
        vs.append(d_orc[:2])
        sel = [s for s in res.sample_selection if s]
        aside = sum(s["other_surfaces"] + s["edge"] for s in sel) / max(sum(s["sector_returns"] for s in sel), 1)
        print(f"{i:>2} {row['ours'][0]:8.3f} {row['ours'][1]:7.4f} {row['oracle'][0]:9.3f} {row['oracle'][1]:7.4f} "
              f"{row['lines only'][0]:8.3f} {row['lines only'][1]:7.4f} {d_orc[0]:9.3f} {d_orc[1]:7.4f} "
              f"{np.max(np.abs(z)):6.2f} {100 * aside:7.1f} {len(res.clutter_poses()):>5} {cpu:6.2f}")
    n = args.captures
    vs = np.array(vs)
    print()
    for k, r in out.items():
        dt, dR = np.array(r["dt"]), np.array(r["dR"])
        extra = f", inside 3 sigma {inside[k]}/{n}" if k in inside else ""
        print(f"{k:<10} translation median {np.median(dt):.3f} mm, max {dt.max():.3f} mm; rotation median "
              f"{np.median(dR):.4f} deg, max {dR.max():.4f} deg{extra}")
    o_t, o_r = np.median(out["oracle"]["dt"]), np.median(out["oracle"]["dR"])
    print(f"ours / oracle (medians): translation {np.median(out['ours']['dt']) / o_t:.2f}, rotation "
          f"{np.median(out['ours']['dR']) / o_r:.2f} (target <= 1.2); lines only "
          f"{np.median(out['lines only']['dt']) / o_t:.2f}, {np.median(out['lines only']['dR']) / o_r:.2f}")
    print(f"ours from the oracle fit: median {np.median(vs[:, 0]):.3f} mm / {np.median(vs[:, 1]):.4f} deg, "
          f"max {vs[:, 0].max():.3f} mm / {vs[:, 1].max():.4f} deg (what the clutter still costs)")
    _print_checked(checked)
    return {k: {"dt": np.array(r["dt"]), "dR": np.array(r["dR"]), "inside": inside.get(k), "n": n}
            for k, r in out.items()}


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
