"""`echogui calibrate CAPTURE.npz -o CALIBRATION.json`: LiDAR-TCP extrinsic from board poses."""

from __future__ import annotations

HELP = "estimate the LiDAR-TCP extrinsic T_C_L from a calibration capture of board poses"


def add_arguments(parser) -> None:
    parser.add_argument("capture", metavar="CAPTURE.npz", help="calibration capture (contract layout)")
    parser.add_argument("-o", "--output", required=True, metavar="CALIBRATION.json",
                        help="where to write the calibration")
    from echogui.core.geometry import SECTOR_DEG

    parser.add_argument("--sector-deg", nargs=2, type=float, default=SECTOR_DEG, metavar=("LO", "HI"),
                        help="LiDAR angles kept for the board, degrees (default 135 225)")
    parser.add_argument("--seed", type=int, default=0, help="RANSAC seed (default 0)")
    parser.add_argument("--refine", choices=("range", "plane"), default="range",
                        help="'range' (default): refine the paper's point-to-plane fit with range "
                             "residuals, which removes an errors-in-variables bias; 'plane': stop "
                             "at the point-to-plane fit")


def run(args) -> int:
    from echogui.cli._common import output_path
    from echogui.core.calibration import CalibrationParams, calibrate, save_calibration
    from echogui.core.errors import InputError
    from echogui.core.io import load_calibration_capture

    out = output_path(args.output)
    params = CalibrationParams(sector_deg=tuple(args.sector_deg), seed=args.seed, refine=args.refine)
    capture = load_calibration_capture(args.capture)
    try:
        result = calibrate(capture, params)
    except InputError as exc:
        if exc.path is None:  # name the capture the problem was found in
            raise type(exc)(exc.detail, args.capture) from None
        raise
    try:
        save_calibration(out, result)
    except OSError as exc:
        raise InputError(f"cannot write the calibration ({exc.strerror or exc})", out) from None
    print(f"calibration written to {out}")
    print(result.summary())
    return 0
