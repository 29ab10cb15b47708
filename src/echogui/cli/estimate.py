"""echogui estimate RAW.ply -o POSE.json [--template male|female|auto] [--head-axis +y] [--anterior-axis +z]"""

from __future__ import annotations

HELP = "estimate the initial probe pose from a raw two-sweep cloud (writes POSE.json)"


def add_arguments(p):
    from echogui.cli._common import axis_argument
    from echogui.core import methods

    p.add_argument("raw", metavar="RAW.ply")
    p.add_argument("-o", "--output", required=True, metavar="POSE.json")
    p.add_argument("--template", choices=("male", "female", "auto"), default="auto",
                   help="chest template; auto tries both and keeps the better fit")
    axis_argument(p, "--head-axis", "+y", "patient's head direction in {B}")
    axis_argument(p, "--anterior-axis", "+z", "out of the patient's chest in {B}")
    p.add_argument("--method", choices=tuple(methods.SUMMARIES), default=methods.DEFAULT, help=methods.help_text())
    p.add_argument("--standoff-m", type=float, default=0.05, help="pre-contact distance along the normal")
    p.add_argument("--templates-dir", metavar="DIR", help="read male/female templates from DIR")
    p.add_argument("--quiet", action="store_true")


def defer_open3d_plotly() -> None:
    """Make `import open3d` skip its Plotly/Dash notebook viewer until something uses it.

    open3d/__init__ imports open3d.visualization, which imports draw_plotly, which imports
    dash and plotly: ~0.26 s of CPU (a third of `import open3d`) for a viewer the command
    line never shows. Before open3d is first imported, a stand-in for that one module is
    registered whose three functions load the real module on first call; any other name
    asked of it loads the real module too, so nothing changes but when dash is imported."""
    import importlib
    import sys
    import types

    name = "open3d.visualization.draw_plotly"
    if "open3d" in sys.modules or name in sys.modules:
        return
    stub = types.ModuleType(name)

    def real():
        if sys.modules.get(name) is stub:
            del sys.modules[name]
        return importlib.import_module("open3d.visualization.draw_plotly")

    def deferred(fn_name):
        def call(*a, **kw):
            return getattr(real(), fn_name)(*a, **kw)
        call.__name__ = fn_name
        return call

    for fn_name in ("get_plotly_fig", "draw_plotly", "draw_plotly_server"):
        setattr(stub, fn_name, deferred(fn_name))

    def other(attr):
        if attr.startswith("__"):  # the import machinery probes __path__ etc.: not a use
            raise AttributeError(attr)
        return getattr(real(), attr)

    stub.__getattr__ = other
    sys.modules[name] = stub


def run(args) -> int:
    import sys
    import time
    from dataclasses import replace

    t0 = time.perf_counter()
    defer_open3d_plotly()
    from echogui.cli._common import output_path
    from echogui.core.errors import InputError
    from echogui.core.estimate import EstimateParams, check_axes, estimate, load_templates
    from echogui.core.io import read_cloud_ply, write_json_atomic
    from echogui.core.probe_pose import ProbePoseParams
    from echogui.core.registration import RegistrationParams

    out = output_path(args.output)
    check_axes(args.head_axis, args.anterior_axis)
    if not (0.0 <= args.standoff_m <= 0.5):
        raise InputError(f"--standoff-m must be within 0..0.5 m, got {args.standoff_m}")
    templates = load_templates(args.template, args.templates_dir)
    points, _ = read_cloud_ply(args.raw, "raw cloud")
    params = EstimateParams(registration=replace(RegistrationParams(), method=args.method),
                            probe=ProbePoseParams(standoff_m=args.standoff_m), template=args.template,
                            head_axis=args.head_axis, anterior_axis=args.anterior_axis)
    res = estimate(points, params, templates=templates, source=args.raw)
    pose = dict(res.pose)
    pose["elapsed_s"] = time.perf_counter() - t0  # including reading the inputs
    pose["timings_s"]["process_cpu_s"] = time.process_time()  # this process so far, start-up included
    pose["input"] = str(args.raw)
    write_json_atomic(out, pose)
    p = pose["probe_point_m"]
    if not args.quiet:
        print(f"{'converged' if pose['converged'] else 'NOT converged'}: template {pose['template']} "
              f"scale {pose['scale']:.2f} fitness {pose['fitness']:.3f} rmse {pose['inlier_rmse_m'] * 1e3:.1f} mm, "
              f"p_S = ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m in {pose['elapsed_s']:.2f} s -> {out}",
              file=sys.stderr)
    if not pose["converged"]:
        print(f"echogui estimate: not converged: {pose['reason']}", file=sys.stderr)
        return 3
    return 0
