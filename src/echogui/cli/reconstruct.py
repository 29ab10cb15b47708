"""echogui reconstruct SWEEPS.npz --calibration CALIBRATION.json -o RAW.ply"""

from __future__ import annotations

HELP = "map a two-sweep capture into the robot base frame with a calibration (raw cloud PLY)"


def add_arguments(p):
    p.add_argument("sweeps", metavar="SWEEPS.npz")
    p.add_argument("--calibration", required=True, metavar="CALIBRATION.json")
    p.add_argument("-o", "--output", required=True, metavar="RAW.ply")
    from echogui.core.geometry import SECTOR_DEG

    p.add_argument("--sector-deg", nargs=2, type=float, default=SECTOR_DEG, metavar=("LO", "HI"))
    p.add_argument("--latency-s", type=float, default=0.0,
                   help="LiDAR timestamp latency to subtract before the pose lookup")


def run(args) -> int:
    import sys
    import time

    from echogui.cli._common import output_path
    from echogui.core.calibration import load_calibration
    from echogui.core.errors import InputError
    from echogui.core.io import load_sweep_capture
    from echogui.core.reconstruction import ReconstructionParams, reconstruct, write_raw_cloud

    out = output_path(args.output)
    sweeps = load_sweep_capture(args.sweeps)
    calib = load_calibration(args.calibration)
    t0 = time.perf_counter()
    cloud = reconstruct(sweeps, calib.T_C_L, ReconstructionParams(
        sector_deg=tuple(args.sector_deg), latency_s=args.latency_s))
    elapsed = time.perf_counter() - t0
    if len(cloud) == 0:
        raise InputError("no LiDAR return falls in the sector during the robot stream "
                         f"({cloud.counts})", args.sweeps)
    write_raw_cloud(out, cloud)
    c = cloud.counts
    print(f"{c['points']} points from {c['samples']} samples "
          f"(no return {c['no_return']}, outside sector {c['outside_sector']}, "
          f"outside robot time {c['outside_robot_time']}) in {elapsed * 1e3:.1f} ms -> {out}",
          file=sys.stderr)
    return 0
