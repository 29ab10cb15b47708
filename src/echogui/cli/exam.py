"""`echogui exam [--profile simulated|hardware] -o SESSION_DIR [...]`: a whole examination from the
command line, headless — connect, calibrate (or reuse a calibration), the two sweeps, the
estimate, the move to the pre-contact pose — through the wizard's own steps
(echogui.workflow.exam). SESSION_DIR is the session the app opens offline (File → Open).

Exit status: 0 at the pre-contact pose (or with --no-move, the pose estimated), 3 when the
estimate did not converge (the robot does not move), 2 for bad input, 1 when a step failed
(its reason on stderr; what was captured stays in the session).
"""

from __future__ import annotations

HELP = "run a whole examination headless (calibrate, sweep, estimate, move) into a session folder"


def add_arguments(p):
    from echogui.cli._common import axis_argument

    p.add_argument("-o", "--output", required=True, metavar="SESSION_DIR",
                   help="the session folder to write (must not exist, or be empty)")
    p.add_argument("--profile", choices=("simulated", "hardware"), default="simulated")
    p.add_argument("--serial-port", help="hardware: the C1's serial port (default: auto-detect)")
    p.add_argument("--robot-host", default="192.168.1.10", help="hardware: the UR5e's address")
    p.add_argument("--phantom", help="simulated: the subject on the bed (default: the world's)")
    p.add_argument("--population", metavar="FAMILY:SUBJECT[:TRIAL]",
                   help="simulated: a drawn trial of the widened population on the bed instead of --phantom "
                        "(its posture, placement, build and breathing; e.g. tune:8:1)")
    p.add_argument("--seed", type=int, default=0, help="simulated: the world's seed")
    p.add_argument("--calibration", metavar="CALIBRATION.json", help="reuse this calibration instead of calibrating")
    p.add_argument("--revolutions", type=int, default=0,
                   help="LiDAR revolutions recorded at each calibration pose (0: the app's default)")
    p.add_argument("--clearance-m", type=float, default=0.10, help="sweep clearance d_safe above the chest")
    p.add_argument("--sweep-speed-m-s", type=float, default=None,
                   help="default: the bedside speed, 0.10 (10 mm between scan lines)")
    p.add_argument("--previous", metavar="SESSION_DIR",
                   help="a previous examination of this patient: sweep only the chest it found")
    p.add_argument("--first-look", action="store_true",
                   help="before a first examination: one fast high pass along the bed finds the chest and "
                        "the sweeps cover it (the default sweeps when it finds nothing plausible; --previous "
                        "takes precedence)")
    p.add_argument("--template", choices=("male", "female", "auto"), default="auto")
    axis_argument(p, "--head-axis", "+y", "patient's head direction in {B}")
    axis_argument(p, "--anterior-axis", "+z", "out of the patient's chest in {B}")
    p.add_argument("--standoff-m", type=float, default=0.05, help="pre-contact distance along the normal")
    p.add_argument("--move-speed-m-s", type=float, default=0.05, help="speed of the final approach")
    p.add_argument("--no-move", action="store_true", help="stop after the estimate")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def _check(name: str, value: float, lo: float, hi: float) -> None:
    from echogui.core.errors import InputError

    if not (lo <= value <= hi):
        raise InputError(f"{name} must be within {lo:g}..{hi:g}, got {value:g}")


def options_from(args):
    """ExamOptions from the parsed arguments; InputError for values out of range."""
    import dataclasses
    from pathlib import Path

    from echogui.core.calibration import load_calibration
    from echogui.core.estimate import check_axes
    from echogui.core.planning import BEDSIDE_SWEEP_SPEED_M_S
    from echogui.devices.acquisition import AcquisitionParams
    from echogui.devices.profile import DeviceProfile
    from echogui.workflow.exam import ExamOptions

    check_axes(args.head_axis, args.anterior_axis)
    _check("--clearance-m", args.clearance_m, 0.03, 0.30)
    _check("--standoff-m", args.standoff_m, 0.0, 0.5)
    sweep_speed = BEDSIDE_SWEEP_SPEED_M_S if args.sweep_speed_m_s is None else args.sweep_speed_m_s
    _check("--sweep-speed-m-s", sweep_speed, 0.005, 0.25)
    _check("--move-speed-m-s", args.move_speed_m_s, 0.005, 0.25)
    _check("--revolutions", args.revolutions, 0, 100)
    if args.phantom is not None and args.profile == "simulated":
        from echogui.devices.sim.scene import available_phantoms

        known = available_phantoms() + ["none"]
        if args.phantom not in known:
            from echogui.core.errors import InputError

            raise InputError(f"no phantom named {args.phantom!r} (known: {', '.join(known)})")
    if args.population is not None:
        from echogui.core.errors import InputError

        if args.phantom is not None:
            raise InputError("give --phantom or --population, not both")
        from echogui.devices.sim.population import FAMILIES, family_bodies

        parts = args.population.split(":")
        if (len(parts) not in (2, 3) or parts[0] not in FAMILIES or not all(x.isdigit() for x in parts[1:])
                or int(parts[1]) >= len(family_bodies(parts[0]))):
            raise InputError(f"--population must be FAMILY:SUBJECT[:TRIAL] of the widened population "
                             f"(e.g. tune:8:1), got {args.population!r}")
    if args.previous and not Path(args.previous, "session.json").is_file():
        from echogui.core.errors import InputError

        raise InputError("--previous: not a session folder (no session.json)", Path(args.previous))
    acquisition = AcquisitionParams()
    if args.revolutions:
        acquisition = dataclasses.replace(acquisition, revolutions_per_pose=args.revolutions)
    hardware = args.profile == "hardware"
    profile = DeviceProfile(kind=args.profile, serial_port=args.serial_port if hardware else None,
                            robot_host=args.robot_host if hardware else None, phantom=args.phantom, seed=args.seed,
                            population=None if hardware else args.population)
    return ExamOptions(profile=profile, acquisition=acquisition,
                       calibration=load_calibration(args.calibration) if args.calibration else None,
                       clearance_m=args.clearance_m, sweep_speed_m_s=sweep_speed, template=args.template,
                       previous_session=Path(args.previous) if args.previous else None,
                       first_look=bool(args.first_look),
                       head_axis=args.head_axis, anterior_axis=args.anterior_axis, standoff_m=args.standoff_m,
                       move_speed_m_s=args.move_speed_m_s, move=not args.no_move)


class _StageLines:
    """One stderr line per new stage (the steps report fractions many times a second)."""

    def __init__(self, quiet: bool):
        self.quiet, self.stage = quiet, None

    def __call__(self, stage: str, fraction: float) -> None:
        import sys

        if not self.quiet and stage != self.stage:
            self.stage = stage
            print(f"echogui exam: {stage}", file=sys.stderr, flush=True)


def run(args) -> int:
    import logging
    import signal
    import sys
    import threading
    from pathlib import Path

    from echogui.core.session import Session
    from echogui.workflow.control import Stopped
    from echogui.workflow.exam import ExamFailed, run_exam
    from echogui.workflow.report import method_text

    options = options_from(args)
    session = Session.create_at(Path(args.output), name="exam", meta={"profile": args.profile, "source": "echogui exam"})
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    # Ctrl-C is STOP: the robot halts and what was captured is kept, as with the app's button
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        report = run_exam(session, options, progress=_StageLines(args.quiet), stop=stop)
    except ExamFailed as exc:
        print(f"echogui exam: failed at {exc}", file=sys.stderr)
        return 1
    except Stopped:
        print(f"echogui exam: stopped (what was captured is in {session.path})", file=sys.stderr)
        return 1
    except Exception as exc:  # a device fault, a refused plan: one line, never a traceback
        from echogui.workflow.child_process import one_line

        logging.getLogger("echogui.cli.exam").debug("exam failed", exc_info=True)
        print(f"echogui exam: failed: {one_line(exc)} (what was captured is in {session.path})", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGINT, previous)
    p = report.pose["probe_point_m"]
    print(f"session {report.session}: calibration RMS {1000 * report.calibration_rms_m:.2f} mm, "
          f"{report.points:,} points, p_S = ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m, "
          f"{'converged' if report.converged else 'NOT converged'}"
          + (", at the pre-contact pose" if report.moved else "")
          + "; " + ", ".join(f"{k} {v:.0f} s" for k, v in report.timings_s.items()))
    if method_text(report.pose):
        print(method_text(report.pose))
    if not report.converged:
        print(f"echogui exam: not converged: {report.pose.get('reason', '')}", file=sys.stderr)
        return 3
    return 0 if report.moved or args.no_move else 1
