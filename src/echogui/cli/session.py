"""echogui session open|export|reprocess|report SESSION_DIR ..."""

from __future__ import annotations

HELP = "inspect, export, reprocess or report a saved session folder offline"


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
    rp = sub.add_parser("report", help="write the examination report (PDF): identifiers without the patient, "
                                       "calibration, coverage, pose, 3D snapshot, timings")
    rp.add_argument("session", metavar="SESSION_DIR")
    rp.add_argument("-o", "--output", required=True, metavar="REPORT.pdf")
    rp.add_argument("--no-snapshot", action="store_true", help="leave the 3D snapshot out (no OpenGL needed)")


def run(args) -> int:
    return {"open": _open, "export": _export, "reprocess": _reprocess, "report": _report}[args.action](args)


def _report(args) -> int:
    from echogui.cli._common import output_path
    from echogui.core.errors import InputError
    from echogui.report.pdf import write_report

    out = output_path(args.output)
    if out.suffix.lower() != ".pdf":
        raise InputError("the report is a PDF: name the output REPORT.pdf", out)
    print(write_report(args.session, out, snapshot=not args.no_snapshot))
    return 0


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

    from echogui.cli._common import output_path
    from echogui.core.io import atomic_path
    from echogui.core.session import Session

    s = Session.open(args.session)
    files = s.export_files()  # the listed files only: no symlink, nothing from outside the folder
    out = output_path(args.output, *files, inside_forbidden=[s.path])
    with atomic_path(out, suffix=".zip") as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as z:
            for f in files:
                z.write(f, arcname=f"{s.path.name}/{f.name}")
    print(out)
    return 0


def _reprocess(args) -> int:
    """Everything is computed before anything is written, and the writes are one batch: a
    failure at any point leaves the session exactly as it was."""
    import sys

    from echogui.core.calibration import load_calibration
    from echogui.core.errors import InputError
    from echogui.core.estimate import EstimateParams, estimate
    from echogui.core.reconstruction import reconstruct
    from echogui.core.session import Session

    s = Session.open(args.session)
    new_calib = load_calibration(args.calibration) if args.calibration else None
    calib = new_calib if new_calib is not None else s.load_calibration() if s.has("calibration") else None
    cloud = None
    if s.has("sweeps") and calib is not None:
        try:
            cloud = reconstruct(s.load_sweeps(), calib.T_C_L)
        except InputError as exc:
            raise InputError(exc.detail, exc.path or s.file("sweeps")) from None
        if len(cloud) == 0:
            raise InputError("no LiDAR return falls in the sector during the robot stream", s.file("sweeps"))
        points = cloud.points
    elif s.has("raw_cloud"):
        points = s.load_raw_cloud().points
    else:
        raise InputError("nothing to reprocess: no sweeps with a calibration and no raw cloud", s.path)
    params = EstimateParams(template=args.template, head_axis=args.head_axis,
                            anterior_axis=args.anterior_axis, method=args.method)
    result = estimate(points, params, source=s.file("raw_cloud") if cloud is None else s.file("sweeps"))
    with s.batch():
        if new_calib is not None:
            s.save_calibration(new_calib)
        if cloud is not None:
            s.save_raw_cloud(cloud)
        s.save_clean_cloud(result.preprocess.points, result.preprocess.normals)
        s.save_pose(result.pose, params={"template": args.template, "method": args.method,
                                         "head_axis": args.head_axis, "anterior_axis": args.anterior_axis})
        s.log_event("reprocessed", method=args.method, template=args.template)
    print(s.summary())
    if not result.pose.get("converged", False):
        print(f"echogui session: not converged: {result.pose.get('reason', '')}", file=sys.stderr)
        return 3
    return 0
