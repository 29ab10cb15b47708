"""The `echogui` command line: sub-commands of ../shared/docs/contract.md; none starts the GUI.

Each sub-command lives in its own module of this package exposing `HELP` (one line),
`add_arguments(parser)` and `run(args) -> int`. Modules import heavy libraries (open3d,
Qt) inside `run`, so `echogui --help` and each command start fast.
"""

from __future__ import annotations

import argparse
import sys

from echogui import __version__
from echogui.cli import (calibrate, estimate, evaluate_surface, evaluate_trials, exam, preprocess, reconstruct,
                         session, sim, simulate)
from echogui.core.errors import InputError, NotConvergedError

COMMANDS = {
    "calibrate": calibrate,
    "reconstruct": reconstruct,
    "preprocess": preprocess,
    "estimate": estimate,
    "evaluate-surface": evaluate_surface,
    "evaluate-trials": evaluate_trials,
    "session": session,
    "sim": sim,
    "simulate": simulate,
    "exam": exam,
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="echogui",
        description="Initial probe pose for robotic echocardiography from a robot-mounted 2D LiDAR. "
        "Without a sub-command, starts the operator application.",
    )
    parser.add_argument("--version", action="version", version=f"echogui {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in COMMANDS.items():
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if args.command is None:
        from echogui.gui.app import main as gui_main

        return gui_main(rest)
    if rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    try:
        return int(args._run(args) or 0)
    except InputError as exc:
        print(f"echogui {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_status
    except NotConvergedError as exc:
        print(f"echogui {args.command}: not converged: {exc}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        print(f"echogui {args.command}: interrupted", file=sys.stderr)
        return 130
