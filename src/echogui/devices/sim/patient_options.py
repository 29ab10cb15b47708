"""The widened-patient options shared by `echogui simulate`, `echogui sim` and the world
process (`python -m echogui.devices.sim`); import-light like `options.py`.

A patient spec (devices/sim/patient.PatientSpec) comes from one of: `--population
FAMILY:SUBJECT[:TRIAL]` (a drawn benchmark trial), `--patient-seed N` (a draw for the body
given by --phantom), `--patient-json SPEC` (a file or inline JSON), or a population body named
by --phantom; the explicit options (arms, neck, sink, breathing, shift, yaw; for sweeps the
aim, end shifts, offsets, tilts, speed, clearance) then override parts of it.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

from echogui.core.errors import InputError

POSTURE_FAMILIES = ("sides", "abducted", "abdomen", "mixed_neck")   # = devices.sim.trials.POSTURE_FAMILIES
ARM_HELP = ("bed:ABDUCTION_DEG[:ELBOW_DEG[:head|body]] (hand on the bed; elbow 0-60 typical) or "
            "abdomen:ABDUCTION_DEG[:ACROSS_M:BELOW_M] (hand resting on the abdomen, the wrist ACROSS_M from "
            "the midline on the arm's own side, BELOW_M below the xiphoid)")


def add_patient_arguments(p, sweeps: bool) -> None:
    g = p.add_argument_group("widened patient (devices/sim/patient.py; population bodies: tune-00 ... test-09)")
    g.add_argument("--population", metavar="FAMILY:SUBJECT[:TRIAL]",
                   help="the patient of a drawn population trial (tune, validate or test)"
                        + ("; also its operator-aimed sweeps and sensor seed unless given" if sweeps else ""))
    g.add_argument("--patient-seed", type=int, metavar="N",
                   help="draw posture, placement, build and breathing for the --phantom body from seed N")
    g.add_argument("--posture-family", choices=POSTURE_FAMILIES, help="with --patient-seed: the posture family")
    g.add_argument("--patient-json", metavar="SPEC",
                   help="a patient spec: a JSON file (a PatientSpec, or a capture's truth / a trial with "
                        "'patient_spec') or inline JSON text")
    g.add_argument("--left-arm", metavar="ARM", help=ARM_HELP)
    g.add_argument("--right-arm", metavar="ARM", help="as --left-arm")
    g.add_argument("--neck-flexion-deg", type=float, metavar="DEG", help="0-30 (the head on a pillow)")
    g.add_argument("--sink-m", type=float, metavar="M", help="how far the body sinks into the mattress, 0-0.05")
    g.add_argument("--breathing-mm", type=float, metavar="MM", help="peak-to-peak chest rise, 0-20 (0: still)")
    g.add_argument("--breathing-bpm", type=float, metavar="RATE", help="breaths a minute, 4-40")
    if sweeps:
        g.add_argument("--sweep-aim", choices=("planner", "patient"),
                       help="planner: at the bed marks (default); patient: from the patient's own midline and chest")
        g.add_argument("--sweep-shifts-m", type=float, nargs=4, metavar=("S0", "E0", "S1", "E1"),
                       help="start and end of each sweep moved along the head axis, within +-0.10")
        g.add_argument("--lateral-offsets-m", type=float, nargs=2, metavar=("L0", "L1"),
                       help="each sweep's sector centre from the midline, -0.05..0.20")


def _number(value, name: str, lo: float, hi: float) -> float:
    if value is None:
        return None
    if not (math.isfinite(value) and lo <= value <= hi):
        raise InputError(f"{name} must be in {lo:g}..{hi:g}, got {value:g}")
    return float(value)


def parse_arm(text: str, flag: str):
    from echogui.devices.sim.posture import ArmPose

    parts = text.split(":")
    try:
        hand = parts[0]
        nums = [float(x) for x in parts[1:] if x not in ("head", "body")]
        if not all(math.isfinite(x) for x in nums):
            raise ValueError("not finite")
        if hand == "bed" and 2 <= len(parts) <= 4:
            forearm = parts[3] if len(parts) == 4 else "head"
            return ArmPose(abduction_deg=nums[0], elbow_flexion_deg=nums[1] if len(nums) > 1 else 0.0,
                           forearm=forearm, hand="bed")
        if hand == "abdomen" and len(parts) in (2, 4):
            target = (nums[1], nums[2]) if len(nums) == 3 else (0.0, 0.10)
            if not (-0.10 <= target[0] <= 0.15 and 0.03 <= target[1] <= 0.25):
                raise ValueError(f"the wrist target must be -0.10..0.15 across and 0.03..0.25 below, got {target}")
            return ArmPose(abduction_deg=nums[0], hand="abdomen", hand_target_m=target)
        raise ValueError("expected " + ARM_HELP)
    except ValueError as exc:
        raise InputError(f"{flag} {text!r}: {exc}") from None


def _read_spec(text: str):
    from echogui.devices.sim.patient import PatientSpec
    from echogui.devices.sim.sweep_aim import SweepSpec

    where = "--patient-json"
    if text.lstrip().startswith("{"):
        raw = text
    else:
        path = Path(text)
        if not path.is_file():
            raise InputError("no such patient spec file", path)
        raw, where = path.read_text(encoding="utf-8"), str(path)
    try:
        d = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise InputError(f"{where}: not valid JSON ({exc})") from None
    if not isinstance(d, dict):
        raise InputError(f"{where}: a patient spec must be a JSON object")
    sweep = d.get("sweep_spec")
    d = d.get("patient_spec", d)
    try:
        return PatientSpec.from_json(d), (SweepSpec.from_json(sweep) if isinstance(sweep, dict) else None)
    except ValueError as exc:
        raise InputError(f"{where}: {exc}") from None


def patient_from_args(args, phantom: str | None, sweeps: bool):
    """(PatientSpec | None, SweepSpec | None, the drawn trial's seed | None); InputError on bad values."""
    from echogui.devices.sim.patient import PatientSpec
    from echogui.devices.sim.population import FAMILIES, is_population_body

    sources = [n for n in ("population", "patient_seed", "patient_json") if getattr(args, n) is not None]
    if len(sources) > 1:
        raise InputError("give at most one of --population, --patient-seed, --patient-json")
    if args.posture_family is not None and args.patient_seed is None:
        raise InputError("--posture-family goes with --patient-seed")
    spec = sweep = seed = None
    try:
        if args.population is not None:
            from echogui.devices.sim.trials import draw_trial

            parts = args.population.split(":")
            if len(parts) not in (2, 3) or parts[0] not in FAMILIES or not all(x.isdigit() for x in parts[1:]):
                raise InputError(f"--population must be FAMILY:SUBJECT[:TRIAL] with FAMILY one of "
                                 f"{', '.join(FAMILIES)}, got {args.population!r}")
            trial = draw_trial(parts[0], int(parts[1]), int(parts[2]) if len(parts) == 3 else 0)
            spec, sweep, seed = trial.patient_spec, trial.sweep_spec, trial.seed
        elif args.patient_seed is not None:
            from echogui.devices.sim.trials import draw_for_body

            if phantom in (None, "none", "standin"):
                raise InputError("--patient-seed needs --phantom NAME (a shipped phantom or a population body)")
            trial = draw_for_body(phantom, args.patient_seed, args.posture_family)
            spec, sweep = trial.patient_spec, trial.sweep_spec
        elif args.patient_json is not None:
            spec, sweep = _read_spec(args.patient_json)
    except ValueError as exc:   # a trial index out of range, no valid draw
        raise InputError(str(exc)) from None
    overrides = [args.left_arm, args.right_arm, args.neck_flexion_deg, args.sink_m, args.breathing_mm,
                 args.breathing_bpm]
    if spec is None and phantom is not None and (is_population_body(phantom) or any(o is not None for o in overrides)):
        if phantom in ("none", "standin"):
            raise InputError(f"the patient options need a MakeHuman body, not {phantom!r}")
        spec = PatientSpec(body=phantom, origin="command line")
    if spec is None:
        return None, (_sweep_from_args(args, None) if sweeps else None), None
    try:
        spec = _override(spec, args)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    return spec, (_sweep_from_args(args, sweep) if sweeps else None), seed


def _override(spec, args):
    from echogui.devices.sim.breathing import Breathing
    from echogui.devices.sim.patient import Placement

    posture = spec.posture
    if args.left_arm is not None:
        posture = replace(posture, left=parse_arm(args.left_arm, "--left-arm"), family="custom")
    if args.right_arm is not None:
        posture = replace(posture, right=parse_arm(args.right_arm, "--right-arm"), family="custom")
    neck = _number(args.neck_flexion_deg, "--neck-flexion-deg", 0.0, 30.0)
    if neck is not None:
        posture = replace(posture, neck_flexion_deg=neck)
    pl = spec.placement
    shift = getattr(args, "patient_shift_m", None)
    if shift is not None:
        pl = replace(pl, shift_m=(_number(shift[0], "--patient-shift-m DX", -0.15, 0.15),
                                  _number(shift[1], "--patient-shift-m DY", -0.30, 0.30)))
    yaw = _number(getattr(args, "patient_yaw_deg", None), "--patient-yaw-deg", -30.0, 30.0)
    if yaw is not None:
        pl = replace(pl, yaw_deg=yaw)
    sink = _number(args.sink_m, "--sink-m", 0.0, 0.05)
    if sink is not None:
        pl = replace(pl, sink_m=sink)
    br = spec.breathing
    amp = _number(args.breathing_mm, "--breathing-mm", 0.0, 20.0)
    rate = _number(args.breathing_bpm, "--breathing-bpm", 4.0, 40.0)
    if amp is not None or rate is not None:
        br = Breathing(amplitude_m=br.amplitude_m if amp is None else amp / 1000.0,
                       rate_bpm=br.rate_bpm if rate is None else rate, phase_rad=br.phase_rad,
                       abdominal_share=br.abdominal_share)
    return replace(spec, posture=posture, placement=pl, breathing=br)


def _sweep_from_args(args, sweep):
    """The drawn sweeps with the explicit sweep options over them; None if neither is given."""
    from echogui.devices.sim.sweep_aim import SweepSpec

    given = {k: getattr(args, k, None) for k in ("sweep_aim", "sweep_shifts_m", "lateral_offsets_m", "tilts_deg",
                                                 "speed_m_s", "clearance_m")}
    if sweep is None and given["sweep_aim"] is None and given["sweep_shifts_m"] is None \
            and given["lateral_offsets_m"] is None:
        return None
    base = sweep or SweepSpec()
    kw = {}
    if given["sweep_aim"] is not None:
        kw["aim"] = given["sweep_aim"]
    if given["sweep_shifts_m"] is not None:
        s = given["sweep_shifts_m"]
        kw["end_shifts_m"] = ((s[0], s[1]), (s[2], s[3]))
    for k, name in (("lateral_offsets_m", "lateral_offsets_m"), ("tilts_deg", "tilts_deg"),
                    ("speed_m_s", "speed_m_s"), ("clearance_m", "clearance_m")):
        if given[k] is not None:
            kw[name] = tuple(given[k]) if isinstance(given[k], (list, tuple)) else given[k]
    try:
        return replace(base, **kw)
    except ValueError as exc:
        raise InputError(str(exc)) from None
