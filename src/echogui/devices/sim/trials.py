"""Drawing widened trials: a patient (body, posture, placement, build, breathing) and the
operator's sweeps, reproducibly from a family and indices or from a seed.

Families of bodies (devices/sim/population.py) and of trial seeds are disjoint: trial k of
subject s of family F is drawn from numpy's generator seeded [TRIAL_SEEDS[F], s, k, attempt],
and re-drawn (attempt + 1) while `patient.realize` rejects it (an arm over the PMI, a PMI out
of range). Every trial belongs to one posture family, fixed by (s, k) alone, so restricting
a benchmark to some posture families only filters trials, it never changes one:

- `sides`      both hands on the bed, arms along the sides (abduction 0-15 deg above the
               lowered pose, elbow 0-30 deg), neck flexed 0-10 deg;
- `abducted`   at least one arm abducted 30-90 deg (the robot-side arm is limited to what
               stays on the mattress), elbows 0-60 deg, hands on the bed, neck 0-10 deg;
- `abdomen`    one or both hands resting on the abdomen 8-18 cm below the xiphoid, the other
               arm along the side, neck 0-10 deg (the elbow flexes as far as the reach needs,
               typically 100-120 deg; the 0-60 deg range is for hands on the bed);
- `mixed_neck` one arm abducted 30-90 deg and the other hand on the abdomen, with the neck
               flexed 10-20 deg on a higher pillow: a combination and a neck range no other
               family has, so it can be held out of tuning entirely (HELD_OUT_POSTURE_FAMILY).

Placement: +-8 cm across, +-15 cm along the bed (the crown kept on the mattress), yaw
+-12 deg, sinking 0-3 cm. Build: 3-6 Gaussian bumps on the front of the torso, sigma 4-10
cm, 3-20 mm in or out. Breathing: 2-10 mm peak to peak, 10-20 breaths/min. Sweeps aimed at
the patient: start and end +-5 cm, lateral offsets the planner's +-4 cm, tilts 0..+20 and
-20..0 deg, 20-60 mm/s, clearance 0.10-0.30 m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from echogui.core import planning
from echogui.devices.sim.breathing import Breathing
from echogui.devices.sim.patient import Build, Patient, PatientError, PatientSpec, Placement, realize, vertex_normals
from echogui.devices.sim.population import FAMILIES, family_bodies, load_body, load_rig
from echogui.devices.sim.posture import ArmPose, Posture
from echogui.devices.sim.sweep_aim import SweepSpec

POSTURE_FAMILIES = ("sides", "abducted", "abdomen", "mixed_neck")
HELD_OUT_POSTURE_FAMILY = "mixed_neck"
TRIAL_SEEDS = {"tune": 71_001, "validate": 72_002, "test": 73_003, "test2": 75_005, "test3": 76_006, "seed": 79_009}
MAX_ATTEMPTS = 30

SHIFT_ACROSS_M = 0.08
SHIFT_ALONG_M = 0.15
YAW_DEG = 12.0
SINK_M = (0.0, 0.03)
BUMPS = (3, 6)
BUMP_SIGMA_M = (0.04, 0.10)
BUMP_AMPLITUDE_M = (0.003, 0.02)
BREATH_AMPLITUDE_M = (0.002, 0.010)
BREATH_RATE_BPM = (10.0, 20.0)
SWEEP_END_SHIFT_M = 0.05
SWEEP_LATERAL_M = 0.04
SWEEP_TILT_DEG = 20.0
SWEEP_SPEED_M_S = (0.02, 0.06)
SWEEP_CLEARANCE_M = (0.10, 0.30)


@dataclass
class Trial:
    patient_spec: PatientSpec
    sweep_spec: SweepSpec
    seed: int                      # the capture's sensor seed
    posture_family: str
    family: str | None = None
    subject: int | None = None
    trial: int | None = None
    attempts: int = 1
    patient: Patient | None = field(default=None, repr=False)   # the realisation that validated it

    def sim_options(self, **overrides):
        """SimOptions for devices/sim/capture.py (simulate_sweeps / simulate_calibration)."""
        from echogui.devices.sim.capture import SimOptions

        return SimOptions(**{"phantom": None, "seed": self.seed, "patient": self.patient_spec,
                             "sweep": self.sweep_spec, **overrides})

    def to_json(self) -> dict:
        return {"family": self.family, "subject": self.subject, "trial": self.trial, "seed": self.seed,
                "posture_family": self.posture_family, "attempts": self.attempts,
                "patient_spec": self.patient_spec.to_json(), "sweep_spec": self.sweep_spec.to_json()}


def posture_family_of(subject: int, trial: int) -> str:
    return POSTURE_FAMILIES[(subject + trial) % len(POSTURE_FAMILIES)]


def _u(rng, lo, hi) -> float:
    return round(float(rng.uniform(lo, hi)), 4)


def _bed_arm(rng, abd=(0.0, 15.0), flex=(0.0, 30.0)) -> ArmPose:
    return ArmPose(abduction_deg=_u(rng, *abd), elbow_flexion_deg=_u(rng, *flex),
                   forearm=str(rng.choice(["head", "body"])), hand="bed")


def _abducted_arm(rng) -> ArmPose:
    return ArmPose(abduction_deg=_u(rng, 30.0, 90.0), elbow_flexion_deg=_u(rng, 0.0, 60.0),
                   forearm=str(rng.choice(["head", "body"])), hand="bed")


def _abdomen_arm(rng) -> ArmPose:
    return ArmPose(abduction_deg=_u(rng, 5.0, 25.0), hand="abdomen",
                   hand_target_m=(_u(rng, -0.05, 0.08), _u(rng, 0.08, 0.18)))


def draw_posture(rng: np.random.Generator, family: str) -> Posture:
    if family not in POSTURE_FAMILIES:
        raise ValueError(f"posture family must be one of {POSTURE_FAMILIES}, not {family!r}")
    neck = _u(rng, 0.0, 10.0)
    if family == "sides":
        left, right = _bed_arm(rng), _bed_arm(rng)
    elif family == "abducted":
        which = rng.choice(["left", "right", "both"])
        left = _abducted_arm(rng) if which in ("left", "both") else _bed_arm(rng)
        right = _abducted_arm(rng) if which in ("right", "both") else _bed_arm(rng)
    elif family == "abdomen":
        which = rng.choice(["left", "right", "both"], p=[0.3, 0.3, 0.4])
        left = _abdomen_arm(rng) if which in ("left", "both") else _bed_arm(rng)
        right = _abdomen_arm(rng) if which in ("right", "both") else _bed_arm(rng)
        if which == "both":   # keep the two wrists apart: one hand above the other
            lx, ly = left.hand_target_m
            right = ArmPose(right.abduction_deg, hand="abdomen",
                            hand_target_m=(right.hand_target_m[0], ly + 0.06 if ly < 0.13 else ly - 0.06))
    else:
        neck = _u(rng, 10.0, 20.0)
        if rng.random() < 0.5:
            left, right = _abducted_arm(rng), _abdomen_arm(rng)
        else:
            left, right = _abdomen_arm(rng), _abducted_arm(rng)
    return Posture(left=left, right=right, neck_flexion_deg=neck, family=family)


def draw_build(rng: np.random.Generator, body_name: str) -> Build:
    """Bumps centred on the front of the torso, between the hips and the clavicles."""
    body = load_body(body_name)
    rig = load_rig()
    v = body.vertices
    n = vertex_normals(v, body.faces)
    still = rig.arms + rig.weights["shoulder_l"] + rig.weights["shoulder_r"] + rig.neck_head
    y_lo = body.joints["joint-pelvis"][1]
    y_hi = body.joints["joint-l-clavicle"][1] + 0.03
    cand = np.flatnonzero((still < 0.02) & (n[:, 2] > 0.2) & (v[:, 1] > y_lo) & (v[:, 1] < y_hi))
    k = int(rng.integers(BUMPS[0], BUMPS[1] + 1))
    bumps = []
    for _ in range(k):
        a = _u(rng, *BUMP_AMPLITUDE_M) * (1.0 if rng.random() < 0.5 else -1.0)
        bumps.append((int(rng.choice(cand)), _u(rng, *BUMP_SIGMA_M), a))
    return Build(bumps=tuple(bumps))


def draw_sweeps(rng: np.random.Generator) -> SweepSpec:
    e = SWEEP_END_SHIFT_M
    lat = SWEEP_LATERAL_M
    return SweepSpec(aim="patient",
                     end_shifts_m=tuple((_u(rng, -e, e), _u(rng, -e, e)) for _ in range(2)),
                     lateral_offsets_m=(_u(rng, 0.07 - lat, 0.07 + lat), _u(rng, 0.10 - lat, 0.10 + lat)),
                     tilts_deg=(_u(rng, 0.0, SWEEP_TILT_DEG), _u(rng, -SWEEP_TILT_DEG, 0.0)),
                     speed_m_s=_u(rng, *SWEEP_SPEED_M_S), clearance_m=_u(rng, *SWEEP_CLEARANCE_M))


def draw_spec(rng: np.random.Generator, body: str, posture_family: str, origin: str = "") -> tuple[PatientSpec, SweepSpec]:
    posture = draw_posture(rng, posture_family)
    placement = Placement(shift_m=(_u(rng, -SHIFT_ACROSS_M, SHIFT_ACROSS_M), _u(rng, -SHIFT_ALONG_M, SHIFT_ALONG_M)),
                          yaw_deg=_u(rng, -YAW_DEG, YAW_DEG), sink_m=_u(rng, *SINK_M))
    build = draw_build(rng, body)
    breathing = Breathing(amplitude_m=_u(rng, *BREATH_AMPLITUDE_M), rate_bpm=_u(rng, *BREATH_RATE_BPM),
                          phase_rad=_u(rng, 0.0, 2 * np.pi), abdominal_share=_u(rng, 0.2, 0.8))
    spec = PatientSpec(body=body, posture=posture, placement=placement, build=build, breathing=breathing,
                       origin=origin)
    return spec, draw_sweeps(rng)


def _validated(seed_words: list, body: str, posture_family: str, origin: str,
               layout: planning.WorkcellLayout) -> tuple[PatientSpec, SweepSpec, Patient, int]:
    last = None
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([*seed_words, attempt])
        spec, sweeps = draw_spec(rng, body, posture_family, origin)
        try:
            return spec, sweeps, realize(spec, layout), attempt + 1
        except PatientError as exc:   # an arm over the PMI, a pose that cannot clear the torso
            last = exc
    raise PatientError(f"{origin}: no valid draw in {MAX_ATTEMPTS} attempts (last: {last})")


def draw_trial(family: str, subject: int, trial: int,
               layout: planning.WorkcellLayout = planning.DEFAULT_LAYOUT) -> Trial:
    """Trial `trial` of body `subject` of a population family ('tune', 'validate', 'test')."""
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, not {family!r}")
    bodies = family_bodies(family)
    if not 0 <= subject < len(bodies):
        raise ValueError(f"family {family} has subjects 0..{len(bodies) - 1}, not {subject}")
    if trial < 0:
        raise ValueError(f"trial must be >= 0, got {trial}")
    pf = posture_family_of(subject, trial)
    base = TRIAL_SEEDS[family]
    spec, sweeps, patient, attempts = _validated([base, subject, trial], bodies[subject], pf,
                                                 f"{family}:{subject}:{trial}", layout)
    return Trial(spec, sweeps, seed=base * 1000 + subject * 100 + trial, posture_family=pf, family=family,
                 subject=subject, trial=trial, attempts=attempts, patient=patient)


def draw_for_body(body: str, seed: int, posture_family: str | None = None,
                  layout: planning.WorkcellLayout = planning.DEFAULT_LAYOUT) -> Trial:
    """A widened trial of any body (a shipped phantom or a population id) from a seed; the
    posture family is drawn too unless given."""
    load_body(body)   # an unknown name fails here, before any drawing
    pf = posture_family or POSTURE_FAMILIES[int(np.random.default_rng([TRIAL_SEEDS["seed"], seed]).integers(4))]
    spec, sweeps, patient, attempts = _validated([TRIAL_SEEDS["seed"], seed], body, pf, f"seed:{seed}:{body}", layout)
    return Trial(spec, sweeps, seed=int(seed), posture_family=pf, attempts=attempts, patient=patient)
