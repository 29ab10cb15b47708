"""echogui preprocess RAW.ply -o CLEAN.ply"""

from __future__ import annotations

HELP = ("the preprocessing of a raw cloud (bed/floor/arms/outliers removed, the points moved onto the "
        "fitted chest surface)")


def add_arguments(p):
    from echogui.cli._common import axis_argument

    p.add_argument("raw", metavar="RAW.ply")
    p.add_argument("-o", "--output", required=True, metavar="CLEAN.ply")
    axis_argument(p, "--head-axis", "+y", "patient's head direction in {B}")
    axis_argument(p, "--anterior-axis", "+z", "out of the patient's chest in {B}")
    p.add_argument("--stages-dir", metavar="DIR", help="also write every stage's points as DIR/<n>_<stage>.ply")


def run(args) -> int:
    import sys
    from pathlib import Path

    from echogui.cli._common import output_folder, output_path
    from echogui.cli.estimate import defer_open3d_plotly

    defer_open3d_plotly()
    from echogui.core.estimate import check_axes
    from echogui.core.io import read_cloud_ply, write_cloud_ply
    from echogui.core.preprocessing import PreprocessParams, preprocess
    from echogui.workflow.report import surface_text

    out = output_path(args.output, args.raw)
    check_axes(args.head_axis, args.anterior_axis)
    points, _ = read_cloud_ply(args.raw, "raw cloud")
    res = preprocess(points, PreprocessParams(), args.head_axis, args.anterior_axis, source=args.raw)
    write_cloud_ply(out, res.points, normals=res.normals)
    if args.stages_dir:
        names = [f"{i}_{s.name}.ply" for i, s in enumerate(res.stages)]
        d = output_folder(args.stages_dir, names, args.raw, out)
        d.mkdir(parents=True, exist_ok=True)
        for name, s in zip(names, res.stages):
            write_cloud_ply(output_path(str(d / name), args.raw, out), s.points)
    counts = " -> ".join(f"{s.name} {s.count} ({s.elapsed_s:.2f} s)" for s in res.stages)
    total = sum(s.elapsed_s for s in res.stages)
    cpu = sum(s.cpu_s for s in res.stages)
    print(f"{counts}; {total:.2f} s ({cpu:.2f} s CPU) -> {out}", file=sys.stderr)
    surface = surface_text(res.stages[-1])
    if surface:
        print(surface, file=sys.stderr)
    return 0
