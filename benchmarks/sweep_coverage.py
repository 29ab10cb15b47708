"""Sweeps planned over the layout's envelope, over the chest a first look found, and over the
chest a previous examination found, against the patient's true chest and p_S's error.

    python benchmarks/sweep_coverage.py [--phantoms 6] [--shift-along-m 0,0.15,-0.15] [--trials 1]
    python benchmarks/sweep_coverage.py --population tune --subjects 0,1,2 --trials 2
    python benchmarks/sweep_coverage.py --calibrate-first-look --population tune --subjects 0,1,2,3,4,5,6,7,8,9 --trials 4

Subjects: the shipped phantoms that are not template sources (leave-one-out: never their own
atlas), at the bed marks or moved along the bed by each `--shift-along-m`; or trials of a
population family (devices/sim/trials.py: placed +-15 cm along the bed, +-8 cm across, yawed,
postured). For each subject and trial, three examinations of the same patient share one
noise seed, each a simulated two-sweep capture at the bedside speed, reconstructed with the
true extrinsics, preprocessed, 'ours':
- envelope: the sweeps over the layout's chest envelope (what a first examination does
  without a first look);
- first look: the pass of core.first_look simulated first (its own seed), the chest found on
  it (core.first_look.chest_from_look; the envelope when it finds nothing plausible, counted),
  the sweeps over that chest;
- previous: a first examination over the envelope (its own seed, method 'multiatlas') gives
  the chest its best atlas' landmarks span (planning.chest_from_body, as
  workflow.sweeps.chest_from_session does for an atlas method; for 'ours' the app takes the
  levels from the fitted chest model's region instead, not measured here).
Prints per trial and as medians: the swept length (both sweeps), e_par of p_S, and whether the
true chest (8 cm below the xiphisternal junction to 3 cm above the higher sternoclavicular
joint, the atlases' crop) lies within the sweeps' scan-plane range; and the first look's robot
time as planned by the gate's motions: the pass, the transfer to it from the robot's start pose
and from its end to the first sweep, against the transfer straight to the first sweep.
`--calibrate-first-look` runs only the pass and prints how the trunk's head end and the true
landmarks relate (core.first_look's constants came from it).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from echogui.core import first_look as fl, planning
from echogui.core.errors import InputError
from echogui.core.evaluation import tangential_error
from echogui.core.geometry import invert_T, transform_points
from echogui.core.phantoms import list_phantoms, load_phantom, load_template, phantom_landmarks
from echogui.core.estimate import ESTIMATE_PREPROCESS
from echogui.core.preprocessing import preprocess
from echogui.core.probe_pose import probe_pose
from echogui.core.reconstruction import reconstruct
from echogui.core.registration import RegistrationParams, register
from echogui.devices.sim.capture import SimOptions, simulate_sweeps
from echogui.devices.sim.population import FAMILIES

LAYOUT = planning.DEFAULT_LAYOUT


def subjects(args):
    """(label, SimOptions without seed or paths, atlas to leave out) for every subject and trial."""
    if args.population:
        from echogui.devices.sim.trials import draw_trial

        for s in [int(x) for x in args.subjects.split(",")]:
            for k in range(args.trials):
                tr = draw_trial(args.population, s, k)
                yield f"{args.population}:{s}:{k} {tr.posture_family}", tr.sim_options(), ()
        return
    names = [p for p in list_phantoms() if not load_phantom(p).is_template_source][: args.phantoms]
    for shift in [float(x) for x in args.shift_along_m.split(",")]:
        for name in names:
            for k in range(args.trials):
                yield f"{name} {100 * shift:+.0f}cm", SimOptions(phantom=name, patient_shift_m=(0.0, shift)), (name,)


def with_(opts: SimOptions, **kw) -> SimOptions:
    import dataclasses

    return dataclasses.replace(opts, **kw)


def sweeps_over(region, speed):
    return planning.sweep_paths(region, planning.NOMINAL_T_C_L, clearance_m=0.10, speed_m_s=speed)


def examine(opts, seed, paths, templates, exclude, method="ours"):
    arr, truth = simulate_sweeps(with_(opts, seed=seed, paths=paths))
    raw = reconstruct(arr, np.asarray(truth["T_C_L"]))
    # the estimate's own preprocessing and bed plane, as `echogui estimate` (core.estimate)
    pre = preprocess(np.asarray(raw.points), ESTIMATE_PREPROCESS)
    reg = register(pre.points, pre.normals, "auto", RegistrationParams(method=method, atlas_exclude=exclude),
                   templates=templates, bed_plane=pre.bed_plane)
    pp = probe_pose(pre.points, reg.template_point_B)
    e = float(tangential_error(pp.point_m, pp.normal, np.asarray(truth["pmi_B"])))
    return e, reg, pre, truth


def true_levels(truth) -> tuple[float, float]:
    """(higher sternoclavicular joint, xiphisternal junction) along the bed, {bed} y."""
    T_bed_P = invert_T(LAYOUT.T_B_bed) @ np.asarray(truth["patient_T_B"], float)
    lm = truth.get("landmarks_P") or phantom_landmarks(truth["phantom"])

    def y(k):
        return float(transform_points(T_bed_P, np.asarray(lm[k], float)[None])[0][1])

    return max(y("sternoclavicular_joint_left"), y("sternoclavicular_joint_right")), y("xiphisternal_junction")


def covered(paths, truth) -> bool:
    """The true chest (8 cm below the xiphoid .. 3 cm above the clavicles) within every
    sweep's scan-plane range along the bed (the LiDAR's position over the sweep)."""
    sc, xs = true_levels(truth)
    lo, hi = xs - planning.CHEST_BELOW_XIPHOID_M, sc + planning.CHEST_ABOVE_CLAVICLE_M
    y0 = float(LAYOUT.T_B_bed[1, 3])
    for p in paths:
        ys = [float((np.asarray(T) @ planning.NOMINAL_T_C_L)[1, 3]) - y0 for T in (p.T_start, p.T_end)]
        if min(ys) > lo + 0.005 or max(ys) < hi - 0.005:
            return False
    return True


def look(opts, seed):
    """The first look's pass on this patient: (region or None, info or the reason, truth, points)."""
    path = fl.look_path(LAYOUT)
    arr, truth = simulate_sweeps(with_(opts, seed=seed, paths=[path], sweep_acc_m_s2=fl.LOOK_ACC_M_S2))
    pts = np.asarray(reconstruct(arr, np.asarray(truth["T_C_L"])).points)
    try:
        region, info = fl.chest_from_look(pts, LAYOUT, seen_P_m=fl.seen_range_P(pts, LAYOUT))
    except fl.FirstLookError as exc:
        return None, str(exc), truth, pts
    return region, info, truth, pts


def look_robot_time(env, first_sweep_default, first_sweep_look, params):
    """Planned robot seconds (the gate's motions): (straight to the default first sweep,
    to the pass + the pass + from it to the first look's first sweep, the pass alone)."""
    from echogui.devices.capture import plan_sweep_start
    from echogui.devices.motion import planned_duration
    from echogui.devices.robot.kinematics import DEFAULT_START_TCP, default_start_q
    from echogui.workflow.first_look import look_params

    class At:
        def __init__(self, T, q):
            self.T_B_C, self.q = np.asarray(T, float), np.asarray(q, float)

    start = At(DEFAULT_START_TCP, default_start_q())
    dur = lambda ms: float(sum(planned_duration(m) for m in ms))  # noqa: E731
    direct = dur(plan_sweep_start(env, start, first_sweep_default, params)[0])
    lp = look_params(params)
    path = fl.look_path(LAYOUT)
    to_look, T_first, T_last = plan_sweep_start(env, start, path, lp)
    q_first = to_look[-1].q_to if to_look else start.q
    m = env.approve_linear(T_first, T_last, path.speed_m_s, lp.sweep_acc_m_s2, q_from=q_first)
    after = dur(plan_sweep_start(env, At(m.T_to, m.q_to), first_sweep_look, params)[0])
    return direct, dur(to_look) + planned_duration(m) + after, planned_duration(m)


def calibrate_look(args) -> None:
    d_sc, stern, failed = [], [], 0
    for label, opts, _ex in subjects(args):
        region, info, truth, pts = look(opts, opts.seed or 7)  # a trial's own sensor seed
        sc, xs = true_levels(truth)
        stern.append(sc - xs)
        if region is None:
            failed += 1
            print(f"{label:28s} NOTHING FOUND: {info}", flush=True)
            continue
        d_sc.append(info["trunk_head_end_P_m"] - sc)
        print(f"{label:28s} clavicles {100 * sc:5.1f} cm, xiphoid {100 * xs:5.1f} cm; trunk head end "
              f"{100 * info['trunk_head_end_P_m']:5.1f} cm ({1000 * d_sc[-1]:+4.0f} mm), {len(pts)} points", flush=True)
    for name, v in (("trunk head end - clavicles", np.array(d_sc)), ("clavicles - xiphoid", np.array(stern))):
        if len(v):
            print(f"{name}: median {1000 * np.median(v):.0f} mm, 5th-95th percentile {1000 * np.percentile(v, 5):.0f}.."
                  f"{1000 * np.percentile(v, 95):.0f}, extremes {1000 * v.min():.0f}..{1000 * v.max():.0f} mm")
    print(f"nothing found on {failed} of {failed + len(d_sc)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phantoms", type=int, default=6)
    ap.add_argument("--shift-along-m", default="0", help="comma-separated placements along the bed (+ toward the head)")
    ap.add_argument("--population", choices=FAMILIES)
    ap.add_argument("--subjects", default="0,1,2,3,4")
    ap.add_argument("--speed-m-s", type=float, default=planning.BEDSIDE_SWEEP_SPEED_M_S)
    ap.add_argument("--trials", type=int, default=1)
    ap.add_argument("--below-xiphoid-m", type=float, default=planning.CHEST_BELOW_XIPHOID_M)
    ap.add_argument("--above-clavicle-m", type=float, default=planning.CHEST_ABOVE_CLAVICLE_M)
    ap.add_argument("--calibrate-first-look", action="store_true")
    ap.add_argument("--no-robot-time", action="store_true", help="skip planning the look's motions")
    args = ap.parse_args()
    if args.calibrate_first_look:
        calibrate_look(args)
        return
    from echogui.devices.acquisition import AcquisitionParams
    from echogui.devices.safety import SafetyConfig, SafetyEnvelope

    env = SafetyEnvelope(SafetyConfig(**LAYOUT.safety_hints()))
    templates = {k: load_template(k) for k in ("male", "female")}
    nominal = planning.chest_region(LAYOUT)
    default_paths = sweeps_over(nominal, args.speed_m_s)
    rows, times = [], []
    t_start = time.perf_counter()
    for i, (label, opts, exclude) in enumerate(subjects(args)):
        seed = 1000 * i + 2
        region, info, _t, _p = look(opts, 1000 * i + 3)
        look_paths = default_paths if region is None else sweeps_over(region, args.speed_m_s)
        # the previous examination's chest from an atlas method's best atlas (chest_from_session)
        e1, reg, pre, _ = examine(opts, 1000 * i + 1, default_paths, templates, exclude, method="multiatlas")
        atlas = reg.info.get("best_atlas")
        T = np.asarray(reg.T_B_template, float)
        try:  # as chest_from_session: no atlas landmarks (a template won), the envelope
            lm = {k: T[:3, :3] @ v + T[:3, 3] for k, v in phantom_landmarks(atlas).items()}
            prev_region, _ = planning.chest_from_body(nominal, lm, pre.points, below_xiphoid_m=args.below_xiphoid_m,
                                                      above_clavicle_m=args.above_clavicle_m)
        except (InputError, ValueError):
            prev_region = nominal
        prev_paths = sweeps_over(prev_region, args.speed_m_s)
        r = {"label": label, "found": region is not None}
        for arm, paths in (("envelope", default_paths), ("first look", look_paths), ("previous", prev_paths)):
            try:
                e, _reg, _pre, truth = examine(opts, seed, paths, templates, exclude)
            except InputError as exc:  # the estimate refused the scan (e.g. no bed with a body found)
                print(f"  {label} {arm}: the estimate failed: {exc}", flush=True)
                e, truth = np.nan, simulate_sweeps(with_(opts, seed=seed, paths=paths[:1]))[1]
            r[arm] = (e, sum(p.length_m for p in paths), covered(paths, truth))
        rows.append(r)
        if not args.no_robot_time:
            times.append(look_robot_time(env, default_paths[0], look_paths[0], AcquisitionParams()))
        print(f"{label:28s} " + " | ".join(f"{a} {1000 * r[a][1]:4.0f} mm, e_par {1000 * r[a][0]:5.1f} mm"
                                           f"{'' if r[a][2] else ' CHEST NOT COVERED'}"
                                           for a in ("envelope", "first look", "previous"))
              + ("" if region is not None else f" | first look: nothing found ({info})"), flush=True)
    print(f"\n{len(rows)} examinations at {1000 * args.speed_m_s:.0f} mm/s; first look found a chest on "
          f"{sum(r['found'] for r in rows)}:")
    for arm in ("envelope", "first look", "previous"):
        e = np.array([r[arm][0] for r in rows])
        ln = np.array([r[arm][1] for r in rows])
        cov = sum(r[arm][2] for r in rows)
        failed = int(np.isnan(e).sum())
        print(f"  {arm:10s}: swept median {1000 * np.median(ln):4.0f} mm (both sweeps), e_par median "
              f"{1000 * np.nanmedian(e):.1f} mm, mean {1000 * np.nanmean(e):.1f}, max {1000 * np.nanmax(e):.1f} mm"
              f"{f' ({failed} estimates failed)' if failed else ''}; true chest covered on {cov} of {len(rows)}")
    if times:
        t = np.array(times)
        print(f"  first look's robot time (planned, from the start pose): the pass {np.median(t[:, 2]):.1f} s; "
              f"start -> pass -> first sweep {np.median(t[:, 1]):.1f} s against start -> first sweep "
              f"{np.median(t[:, 0]):.1f} s: +{np.median(t[:, 1] - t[:, 0]):.1f} s median "
              f"(max +{np.max(t[:, 1] - t[:, 0]):.1f} s)")
    print(f"  {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
