"""echogui evaluate-trials TRIALS.csv [-o REPORT_DIR]"""

from __future__ import annotations

HELP = "tangential error e_∥ per trial, per-subject mean ± SD, within-subject SD, ICC(1,1), strip plot"


def add_arguments(p):
    p.add_argument("trials", metavar="TRIALS.csv")
    p.add_argument("-o", "--output", metavar="REPORT_DIR", help="folder for CSV, JSON and PNG (default: print)")


def run(args) -> int:
    import json
    import sys

    import numpy as np

    from echogui.cli._common import output_folder
    from echogui.core.errors import InputError
    from echogui.core.evaluation_trials import OUTPUT_FILES, read_trials_csv, trials_report, write_trials_outputs
    from echogui.core.io import to_jsonable

    if args.output:
        output_folder(args.output, OUTPUT_FILES, args.trials)
    report = trials_report(read_trials_csv(args.trials))
    if not np.isfinite(report["overall"]["mean_m"]):
        raise InputError("the tangential errors are not finite numbers", args.trials)
    if args.output:
        files = write_trials_outputs(report, args.output)
        for s, v in report["per_subject"].items():
            print(f"{s}: {v['mean_m'] * 1e3:.2f} ± {v['sd_m'] * 1e3:.2f} mm (n={v['n']})", file=sys.stderr)
        print(f"overall {report['overall']['mean_m'] * 1e3:.2f} mm, within-subject SD "
              f"{report['within_subject_sd_m'] * 1e3:.2f} mm, {report['icc_form']} {report['icc']:.3f} -> "
              f"{files['report_json'].parent}", file=sys.stderr)
    else:
        print(json.dumps(to_jsonable(report), indent=2))
    return 0
