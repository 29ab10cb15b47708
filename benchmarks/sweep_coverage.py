"""Sweeps planned over the chest a previous examination found, against the layout's envelope.

    python benchmarks/sweep_coverage.py [--phantoms 6] [--speed-m-s 0.10] [--trials 1]

For each phantom that is not a template source (leave-one-out: never its own atlas): a first
examination (simulated two-sweep capture over the layout's chest envelope at the bedside speed,
reconstructed with the true extrinsics, preprocessed, 'ours'), then the chest it found
(workflow.sweeps.chest_from_session's computation: planning.chest_from_body on the best
atlas' landmarks mapped by T_B_template, and the cleaned cloud), then a second examination
of the same patient (new noise) twice: sweeps over the envelope, and sweeps over the found
chest (the envelope's ends moved to the found ones, as end shifts; a raised chest top as that
much more clearance). Prints the sweep lengths,
the sweeping time (length / speed per sweep, ramps aside) and the tangential error e_par of
p_S for both, and the medians. The second examination's pair shares the noise seed.

Figures (2026-12-25): see core.planning.CHEST_BELOW_XIPHOID_M (measured with this, --phantoms 11
and --below-xiphoid-m 0.08 / 0.12 / 0.15).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from echogui.core import planning
from echogui.core.evaluation import tangential_error
from echogui.core.phantoms import list_phantoms, load_phantom, load_template, phantom_landmarks
from echogui.core.preprocessing import PreprocessParams, preprocess
from echogui.core.probe_pose import probe_pose
from echogui.core.reconstruction import reconstruct
from echogui.core.registration import RegistrationParams, register
from echogui.devices.sim.capture import SimOptions, simulate_sweeps
from echogui.devices.sim.sweep_aim import SweepSpec


def examine(name, seed, speed, templates, end_shifts=None, raised_m=0.0):
    spec = SweepSpec(speed_m_s=speed, clearance_m=0.10 + raised_m) if end_shifts is None else \
        SweepSpec(speed_m_s=speed, end_shifts_m=end_shifts, clearance_m=0.10 + raised_m)
    arr, truth = simulate_sweeps(SimOptions(phantom=name, seed=seed, sweep=spec))
    raw = reconstruct(arr, np.asarray(truth["T_C_L"]))
    pre = preprocess(np.asarray(raw.points), PreprocessParams())
    reg = register(pre.points, pre.normals, "auto", RegistrationParams(method="ours", atlas_exclude=(name,)),
                   templates=templates)
    pp = probe_pose(pre.points, reg.template_point_B)
    e = float(tangential_error(pp.point_m, pp.normal, np.asarray(truth["pmi_B"])))
    lengths = [float(np.linalg.norm(np.asarray(p["T_end"])[:3, 3] - np.asarray(p["T_start"])[:3, 3]))
               for p in truth["sweep_paths"]]
    return e, reg, pre, lengths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phantoms", type=int, default=6)
    ap.add_argument("--speed-m-s", type=float, default=planning.BEDSIDE_SWEEP_SPEED_M_S)
    ap.add_argument("--trials", type=int, default=1)
    ap.add_argument("--below-xiphoid-m", type=float, default=planning.CHEST_BELOW_XIPHOID_M)
    ap.add_argument("--above-clavicle-m", type=float, default=planning.CHEST_ABOVE_CLAVICLE_M)
    args = ap.parse_args()
    templates = {k: load_template(k) for k in ("male", "female")}
    names = [p for p in list_phantoms() if not load_phantom(p).is_template_source][: args.phantoms]
    nominal = planning.chest_region(planning.DEFAULT_LAYOUT)
    rows = []
    t_start = time.perf_counter()
    for i, name in enumerate(names):
        for t in range(args.trials):
            e1, reg, pre, _ = examine(name, 1000 * i + 10 * t + 1, args.speed_m_s, templates)
            atlas = reg.info.get("best_atlas")
            T = np.asarray(reg.T_B_template, float)
            lm = {k: T[:3, :3] @ v + T[:3, 3] for k, v in phantom_landmarks(atlas).items()}
            found, info = planning.chest_from_body(nominal, lm, pre.points, below_xiphoid_m=args.below_xiphoid_m,
                                                   above_clavicle_m=args.above_clavicle_m)
            lo0, hi0 = -0.5 * nominal.length_m, 0.5 * nominal.length_m
            lo, hi = info["ends_m"]
            shifts = ((lo - lo0, hi - hi0),) * 2
            seed = 1000 * i + 10 * t + 2
            e_env, _, _, len_env = examine(name, seed, args.speed_m_s, templates)
            e_found, _, _, len_found = examine(name, seed, args.speed_m_s, templates, end_shifts=shifts,
                                               raised_m=info["top_raised_m"])
            rows.append(dict(name=name, e1=e1, e_env=e_env, e_found=e_found, len_env=sum(len_env),
                             len_found=sum(len_found), raised=info["top_raised_m"], atlas=atlas))
            r = rows[-1]
            print(f"{name:20s} first {1000 * e1:5.1f} mm | envelope {1000 * r['len_env']:4.0f} mm swept, e_par "
                  f"{1000 * e_env:5.1f} mm | found chest ({atlas}) {1000 * r['len_found']:4.0f} mm swept, e_par "
                  f"{1000 * e_found:5.1f} mm, top raised {1000 * r['raised']:.0f} mm", flush=True)
    env = np.array([r["e_env"] for r in rows])
    fnd = np.array([r["e_found"] for r in rows])
    le = np.array([r["len_env"] for r in rows])
    lf = np.array([r["len_found"] for r in rows])
    print(f"\nchest from {1000 * args.below_xiphoid_m:.0f} mm below the xiphoid to {1000 * args.above_clavicle_m:.0f} mm "
          f"above the clavicles:")
    print(f"{len(rows)} patients at {1000 * args.speed_m_s:.0f} mm/s: e_par median envelope {1000 * np.median(env):.1f} "
          f"(max {1000 * env.max():.1f}) mm, found chest {1000 * np.median(fnd):.1f} (max {1000 * fnd.max():.1f}) mm; "
          f"swept length median {1000 * np.median(le):.0f} -> {1000 * np.median(lf):.0f} mm (both sweeps), sweeping "
          f"{np.median(le) / args.speed_m_s:.1f} -> {np.median(lf) / args.speed_m_s:.1f} s; "
          f"{time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
