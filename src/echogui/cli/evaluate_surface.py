"""echogui evaluate-surface CLOUD.ply GROUND_TRUTH.ply [-o METRICS.json]"""

from __future__ import annotations

HELP = "the paper's surface metrics (FGR+ICP, f_icp, e_icp, c_l, e_rmse, e95; also unaligned) and a Fig. 7 error map"


def add_arguments(p):
    p.add_argument("cloud", metavar="CLOUD.ply")
    p.add_argument("ground_truth", metavar="GROUND_TRUTH.ply", help="points, or a mesh (distances to its surface)")
    p.add_argument("-o", "--output", metavar="METRICS.json", help="default: print the JSON")
    p.add_argument("--figure", metavar="PNG", help="error-coloured cloud (default: beside METRICS.json)")


def _read_truth(path):
    """Mesh PLY (faces) or point PLY -> (points, triangles|None), through the one PLY reader."""
    from echogui.core import ply

    header, _ = ply.read_elements(path, "ground truth")
    face = header.element("face")
    if face is not None and face.count:
        return ply.read_mesh(path, "ground-truth mesh")
    pts, _ = ply.read_cloud(path, "ground-truth cloud", min_points=10)
    return pts, None


def run(args) -> int:
    import json
    import sys
    from pathlib import Path

    from echogui.cli._common import output_path
    from echogui.core.errors import InputError
    from echogui.core.evaluation_surface import error_figure, surface_metrics_detailed
    from echogui.core.io import atomic_path, read_cloud_ply, to_jsonable, write_json_atomic
    from echogui.core.preprocessing import PreprocessParams, check_cloud

    out = output_path(args.output, args.cloud, args.ground_truth) if args.output else None
    cloud, _ = read_cloud_ply(args.cloud, "point cloud", min_points=10)
    check_cloud(cloud, PreprocessParams(min_points=10), source=args.cloud)
    if not Path(args.ground_truth).is_file():
        raise InputError("no such ground-truth file", args.ground_truth)
    gt, tri = _read_truth(args.ground_truth)
    check_cloud(gt, PreprocessParams(min_points=10), source=args.ground_truth)
    metrics, detail = surface_metrics_detailed(cloud, gt, tri)
    metrics["cloud"], metrics["ground_truth_file"] = str(args.cloud), str(args.ground_truth)
    fig = args.figure or (str(Path(out).with_suffix(".png")) if out else None)
    if fig:
        fig = str(output_path(fig, args.cloud, args.ground_truth, out))
        with atomic_path(fig) as tmp:
            error_figure(tmp, detail["aligned"], detail["d_aligned"], gt,
                         title=f"{Path(args.cloud).name} vs ground truth")
        metrics["figure"] = fig
    if out:
        write_json_atomic(out, metrics)
        print(f"f_icp {metrics['f_icp']:.3f}  e_icp {metrics['e_icp_m'] * 1e3:.2f} mm  c_l {metrics['c_l'] * 100:.1f} %  "
              f"e_rmse {metrics['e_rmse_m'] * 1e3:.2f} mm  e95 {metrics['e95_m'] * 1e3:.2f} mm "
              f"(unaligned e_rmse {metrics['unaligned']['e_rmse_m'] * 1e3:.2f} mm) -> {out}", file=sys.stderr)
    else:
        print(json.dumps(to_jsonable(metrics), indent=2))
    return 0
