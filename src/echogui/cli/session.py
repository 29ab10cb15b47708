"""echogui session open|export|reprocess SESSION_DIR ..."""

from __future__ import annotations

HELP = "inspect, export or reprocess a saved session folder offline"


def add_arguments(p):
    from echogui.cli._common import axis_argument
    from echogui.core import methods

    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    o = sub.add_parser("open", help="validate a session and print its summary")
    o.add_argument("session", metavar="SESSION_DIR")
    e = sub.add_parser("export", help="write the session as one zip archive")
    e.add_argument("session", metavar="SESSION_DIR")
    e.add_argument("-o", "--output", required=True, metavar="ARCHIVE.zip")
    r = sub.add_parser("reprocess", help="rebuild the raw cloud and the pose from the captures")
    r.add_argument("session", metavar="SESSION_DIR")
    r.add_argument("--calibration", metavar="CALIBRATION.json",
                   help="use this calibration instead of the session's (it is copied in)")
    r.add_argument("--template", choices=["male", "female", "auto"], default="auto")
    r.add_argument("--method", choices=tuple(methods.SUMMARIES), default=methods.DEFAULT, help=methods.help_text())
    axis_argument(r, "--head-axis", "+y", "patient head direction in {B}")
    axis_argument(r, "--anterior-axis", "+z", "out-of-chest direction in {B}")


def run(args) -> int:
    return {"open": _open, "export": _export, "reprocess": _reprocess}[args.action](args)


def _open(args) -> int:
    from echogui.core.session import Session

    s = Session.open(args.session, strict=False)
    print(s.summary())
    if s.problems:
        import sys

        print(f"echogui session: error: {args.session}: {len(s.problems)} problem(s): {s.problems[0]}",
              file=sys.stderr)
        return 2
    return 0


def _export(args) -> int:
    import zipfile
    from pathlib import Path

    from echogui.cli._common import output_path
    from echogui.core.io import atomic_path
    from echogui.core.session import Session

    s = Session.open(args.session)
    out = output_path(args.output)
    with atomic_path(out, suffix=".zip") as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as z:
            for f in sorted(Path(s.path).iterdir()):
                if f.is_file() and not f.name.startswith("."):
                    z.write(f, arcname=f"{s.path.name}/{f.name}")
    print(out)
    return 0


def _reprocess(args) -> int:
    import sys

    from echogui.core.calibration import load_calibration
    from echogui.core.errors import InputError
    from echogui.core.reconstruction import reconstruct
    from echogui.core.session import Session

    s = Session.open(args.session)
    if args.calibration:
        calib = load_calibration(args.calibration)
        s.save_calibration(calib)
    elif s.has("calibration"):
        calib = s.load_calibration()
    else:
        calib = None
    if s.has("sweeps") and calib is not None:
        cloud = reconstruct(s.load_sweeps(), calib.T_C_L)
        s.save_raw_cloud(cloud)
        points = cloud.points
    elif s.has("raw_cloud"):
        points = s.load_raw_cloud().points
    else:
        raise InputError("nothing to reprocess: no sweeps with a calibration and no raw cloud", s.path)

    from echogui.core.estimate import EstimateParams, estimate

    params = EstimateParams(template=args.template, head_axis=args.head_axis,
                            anterior_axis=args.anterior_axis, method=args.method)
    result = estimate(points, params)
    s.save_clean_cloud(result.preprocess.points, result.preprocess.normals)
    s.save_pose(result.pose, params={"template": args.template, "method": args.method,
                                     "head_axis": args.head_axis, "anterior_axis": args.anterior_axis})
    s.log_event("reprocessed", method=args.method, template=args.template)
    print(s.summary())
    if not result.pose.get("converged", False):
        print(f"echogui session: not converged: {result.pose.get('reason', '')}", file=sys.stderr)
        return 3
    return 0
