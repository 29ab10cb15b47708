"""echogui simulate calibration|sweeps --phantom NAME --seed N -o CAPTURE.npz [...]

Offline simulated captures in the contract's formats, with CAPTURE.truth.json (and, for
sweeps, CAPTURE.truth.ply) beside them. See echogui.devices.sim.capture.
"""

from __future__ import annotations

from echogui.devices.sim.patient_options import add_patient_arguments, patient_from_args

HELP = "write a simulated calibration or sweep capture (contract .npz) with its ground truth"


def add_arguments(p):
    p.add_argument("kind", choices=("calibration", "sweeps"))
    p.add_argument("-o", "--output", required=True, metavar="CAPTURE.npz")
    p.add_argument("--phantom", default=None,
                   help="shipped phantom name, 'standin' (built-in ellipsoid body) or 'none' "
                        "(empty bed); default: the world's default subject")
    p.add_argument("--seed", type=int, default=None, help="sensor noise and plans (default 0; a --population trial's own)")
    p.add_argument("--standoff-m", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="calibration: LiDAR-to-board distance range of the planned poses")
    p.add_argument("--poses", type=int, default=20, help="calibration: number of poses")
    p.add_argument("--revolutions", type=float, default=10.0, help="calibration: revolutions per pose")
    p.add_argument("--speed-m-s", type=float, default=None, help="sweeps: TCP speed (default 0.05)")
    p.add_argument("--clearance-m", type=float, default=None,
                   help="sweeps: probe tip above the highest expected chest skin (d_safe, default 0.10)")
    p.add_argument("--tilts-deg", type=float, nargs=2, default=None, metavar=("T0", "T1"),
                   help="sweeps: tool roll about the head axis of each sweep (default 12 -12)")
    p.add_argument("--patient-shift-m", type=float, nargs=2, default=None, metavar=("DX", "DY"),
                   help="patient lying off the bed marks, metres in {B} (default 0 0)")
    p.add_argument("--patient-yaw-deg", type=float, default=None, help="default 0")
    p.add_argument("--board-shift-m", type=float, nargs=2, default=(0.0, 0.0), metavar=("DX", "DY"),
                   help="true board position off where the plan expects it")
    p.add_argument("--board-tilt-deg", type=float, nargs=2, default=(0.0, 0.0), metavar=("RX", "RY"))
    p.add_argument("--latency-s", type=float, default=0.0,
                   help="sweeps: LiDAR time stamps this late relative to the emission")
    p.add_argument("--robot-noise-mm", type=float, default=0.0,
                   help="sigma of the robot's reported TCP position")
    p.add_argument("--no-noise", action="store_true",
                   help="ideal sensor: no range noise, jitter, outliers, dropouts or mixed pixels")
    add_patient_arguments(p, sweeps=True)


def _check(cond: bool, message: str) -> None:
    from echogui.core.errors import InputError

    if not cond:
        raise InputError(message)


def run(args) -> int:
    import math
    import time
    from dataclasses import replace

    from echogui.cli._common import output_path
    from echogui.core.errors import InputError
    from echogui.devices.sim import capture as cap
    from echogui.devices.sim.scene import available_phantoms, default_phantom_name
    from echogui.devices.sim.sensor import C1Model

    out = output_path(args.output)
    if not out.name.endswith(".npz"):
        raise InputError("the capture must be written to a .npz file", out)
    from echogui.devices.sim.population import is_population_body

    names = available_phantoms()
    phantom = default_phantom_name() if args.phantom is None else args.phantom
    if phantom not in names and phantom != "none" and not is_population_body(phantom):
        raise InputError(f"no phantom named {phantom!r} (known: {', '.join(names)}, none, "
                         f"or a population body tune-00 ... test-09)")
    patient, sweep, trial_seed = patient_from_args(args, phantom, sweeps=args.kind == "sweeps")
    if patient is not None:
        phantom = patient.body
    elif phantom == "none":
        phantom = None
    seed = args.seed if args.seed is not None else (trial_seed if trial_seed is not None else 0)
    args.speed_m_s = 0.05 if args.speed_m_s is None else args.speed_m_s
    args.clearance_m = 0.10 if args.clearance_m is None else args.clearance_m
    args.tilts_deg = (12.0, -12.0) if args.tilts_deg is None else args.tilts_deg
    args.patient_shift_m = (0.0, 0.0) if args.patient_shift_m is None else args.patient_shift_m
    args.patient_yaw_deg = 0.0 if args.patient_yaw_deg is None else args.patient_yaw_deg
    finite = [args.speed_m_s, args.clearance_m, args.patient_yaw_deg, args.latency_s, args.robot_noise_mm,
              args.revolutions, *args.tilts_deg, *args.patient_shift_m, *args.board_shift_m, *args.board_tilt_deg]
    _check(all(math.isfinite(v) for v in finite), "numeric options must be finite")
    _check(0.001 <= args.speed_m_s <= 0.25, f"--speed-m-s must be in 0.001..0.25, got {args.speed_m_s}")
    _check(0.02 <= args.clearance_m <= 0.40, f"--clearance-m must be in 0.02..0.40, got {args.clearance_m}")
    _check(3 <= args.poses <= 200, f"--poses must be in 3..200, got {args.poses}")
    _check(0.2 <= args.revolutions <= 50, f"--revolutions must be in 0.2..50, got {args.revolutions}")
    _check(args.robot_noise_mm >= 0, "--robot-noise-mm must be >= 0")
    _check(0.0 <= args.latency_s <= 0.5, "--latency-s must be in 0..0.5")
    if args.standoff_m is not None:
        lo, hi = args.standoff_m
        _check(math.isfinite(lo) and math.isfinite(hi) and 0.08 <= lo < hi <= 0.8,
               f"--standoff-m needs 0.08 <= MIN < MAX <= 0.8, got {lo} {hi}")
    model = C1Model()
    if args.no_noise:
        model = replace(model, range_sigma_m=0.0, range_sigma_rel=0.0, angle_jitter_deg=0.0,
                        dropout_p=0.0, outlier_p=0.0, mixed_pixel_p=0.0)
    opts = cap.SimOptions(
        phantom=phantom, seed=seed, model=model, patient=patient, sweep=sweep,
        patient_shift_m=tuple(args.patient_shift_m), patient_yaw_deg=args.patient_yaw_deg,
        board_shift_m=tuple(args.board_shift_m), board_tilt_deg=tuple(args.board_tilt_deg),
        lidar_latency_s=args.latency_s, robot_noise_m=args.robot_noise_mm / 1000.0,
        n_poses=args.poses, standoff_m=None if args.standoff_m is None else tuple(args.standoff_m),
        revolutions=args.revolutions, speed_m_s=args.speed_m_s, clearance_m=args.clearance_m,
        tilts_deg=tuple(args.tilts_deg))
    t0 = time.perf_counter()
    try:
        if args.kind == "calibration":
            arrays, truth = cap.simulate_calibration(opts)
        else:
            arrays, truth = cap.simulate_sweeps(opts)
    except ValueError as exc:  # the planner could not make a pose set / path for these options
        raise InputError(str(exc)) from None
    truth = cap.write_capture(out, arrays, truth)
    n = len(arrays["angle_deg"])
    valid = int((arrays["range_m"] > 0).sum())
    json_path, _ = cap.truth_paths(out)
    what = f"patient {patient.body} ({patient.posture.family})" if patient is not None else f"phantom {phantom or 'none'}"
    print(f"{args.kind}: {n} samples ({valid} returns) from {what}, seed {seed}, "
          f"in {time.perf_counter() - t0:.2f} s -> {out} (+ {json_path.name}"
          f"{', ' + truth['surface_truth_ply'] if 'surface_truth_ply' in truth else ''})")
    return 0
