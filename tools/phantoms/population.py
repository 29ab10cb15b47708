"""The widened population: seeded MakeHuman bodies (macros + local targets) in disjoint families.

Each family (`tune`, `validate`, `test`) has its own seed; body i of a family is drawn from
numpy's generator seeded [family seed, i, attempt] and re-drawn (attempt + 1) until it passes
the anatomy checks of the shipped phantoms. Bodies are built exactly as the shipped phantoms
are (`body.build_body`: macros, arms lowered, supine on the bed), plus MakeHuman local targets
(breast, torso, stomach, pectoral, v-shape and a little asymmetry) on top of the macros.

Shipped compactly: per family one `.npz` of int16 vertex differences from the family's mean
body in QUANTUM_M steps (the mean itself stored as int32 quanta), with the faces and the
run-time skinning weights in one shared `rig.npz`; per family one JSON of parameters, joints,
landmarks and the PMI.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mpfb import Assets, Macro

FAMILY_SEEDS = {"tune": 1010, "validate": 2020, "test": 3030, "test2": 5050, "test3": 6060}
# Bodies the estimator's chest shape model is built from (tools/make_shape_model.py): drawn the
# same way with their own seed, never simulated as patients, never in a benchmark family.
MODEL_FAMILY_SEEDS = {"train": 4040}
BODIES_PER_FAMILY = 10
# Balanced sexes: 4 female, 4 male, 2 intermediate per family of 10.
SEX_PLAN = ("female", "male", "intermediate", "female", "male", "female", "male", "intermediate", "female", "male")
GENDER_RANGE = {"female": (0.0, 0.15), "male": (0.85, 1.0), "intermediate": (0.35, 0.65)}
AGE_RANGE = (0.35, 0.9)          # MakeHuman age 0.35 = 18 years, 0.5 = 25, 0.9 = 77
BUILD_RANGE = (0.08, 0.95)       # muscle and weight, stratified over the family (Latin hypercube)
HEIGHT_RANGE = (0.35, 0.62)      # above ~0.65 MakeHuman makes giants
PROPORTIONS_RANGE = (0.3, 0.8)
CUP_RANGE = (0.1, 1.0)
FIRMNESS_RANGE = (0.3, 0.8)
MAX_ATTEMPTS = 20

QUANTUM_M = 2e-5                 # stored vertex coordinates: 20 µm steps


@dataclass(frozen=True)
class LocalTarget:
    """A MakeHuman modifier with a negative and a positive target file: weight w in [-1, 1]
    uses `low` with |w| when w < 0, `high` with w when w > 0 (MakeHuman's modifiers do the same)."""

    low: str
    high: str
    limit: float                 # |w| drawn uniformly up to this
    female_weighted: bool = False   # scaled by (1 - gender): breast shape fades on male bodies

    def targets(self, w: float) -> list[tuple[str, float]]:
        if w < 0:
            return [(self.low, -w)]
        return [(self.high, w)] if w > 0 else []


LOCAL_TARGETS = {
    "breast-dist": LocalTarget("breast/breast-dist-decr", "breast/breast-dist-incr", 0.5, True),
    "breast-point": LocalTarget("breast/breast-point-decr", "breast/breast-point-incr", 0.5, True),
    "breast-trans": LocalTarget("breast/breast-trans-down", "breast/breast-trans-up", 0.4, True),
    "breast-volume-vert": LocalTarget("breast/breast-volume-vert-down", "breast/breast-volume-vert-up", 0.5, True),
    "torso-scale-horiz": LocalTarget("torso/torso-scale-horiz-decr", "torso/torso-scale-horiz-incr", 0.6),
    "torso-scale-depth": LocalTarget("torso/torso-scale-depth-decr", "torso/torso-scale-depth-incr", 0.6),
    "measure-bust-circ": LocalTarget("torso/measure-bust-circ-decr", "torso/measure-bust-circ-incr", 0.6),
    "measure-underbust-circ": LocalTarget("torso/measure-underbust-circ-decr", "torso/measure-underbust-circ-incr", 0.5),
    "measure-waist-circ": LocalTarget("torso/measure-waist-circ-decr", "torso/measure-waist-circ-incr", 0.6),
    "measure-shoulder-dist": LocalTarget("torso/measure-shoulder-dist-decr", "torso/measure-shoulder-dist-incr", 0.5),
    "torso-muscle-pectoral": LocalTarget("torso/torso-muscle-pectoral-decr", "torso/torso-muscle-pectoral-incr", 0.7),
    "torso-vshape": LocalTarget("torso/torso-vshape-decr", "torso/torso-vshape-incr", 0.6),
    "stomach-pregnant": LocalTarget("stomach/stomach-pregnant-decr", "stomach/stomach-pregnant-incr", 0.4),
    "stomach-tone": LocalTarget("stomach/stomach-tone-decr", "stomach/stomach-tone-incr", 0.6),
    "stomach-navel-inout": LocalTarget("stomach/stomach-navel-in", "stomach/stomach-navel-out", 0.5),
    "stomach-navel-updown": LocalTarget("stomach/stomach-navel-down", "stomach/stomach-navel-up", 0.5),
    "asymm-breast": LocalTarget("asym/asymm-breast-1-r", "asym/asymm-breast-1-l", 0.15, True),
    "asymm-trunk": LocalTarget("asym/asymm-trunk-1-r", "asym/asymm-trunk-1-l", 0.15),
}


@dataclass(frozen=True)
class PopulationBody:
    id: str                      # "<family>-<index:02d>"
    family: str
    index: int
    attempt: int                 # how many draws failed the anatomy checks before this one
    sex: str
    macro: Macro
    modifiers: dict              # local modifier name -> weight in [-1, 1] (after female weighting)

    def extra_targets(self) -> list[tuple[str, float]]:
        out = []
        for name in LOCAL_TARGETS:
            w = self.modifiers.get(name, 0.0)
            out += LOCAL_TARGETS[name].targets(w)
        return out


def _strata(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """One value per stratum of [lo, hi] in a random order: a family spans every build."""
    edges = lo + (hi - lo) * (np.arange(n) + rng.random(n)) / n
    return edges[rng.permutation(n)]


def _seed(family: str) -> int:
    return FAMILY_SEEDS[family] if family in FAMILY_SEEDS else MODEL_FAMILY_SEEDS[family]


def draw_family(family: str, n: int = BODIES_PER_FAMILY) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Per body: (index, its (muscle, weight) stratum values) - drawn once per family."""
    rng = np.random.default_rng([_seed(family), 999])
    muscle = _strata(rng, n, *BUILD_RANGE)
    weight = _strata(rng, n, *BUILD_RANGE)
    return [(i, muscle[i], weight[i]) for i in range(n)]


def draw_body(family: str, index: int, muscle: float, weight: float, attempt: int) -> PopulationBody:
    rng = np.random.default_rng([_seed(family), index, attempt])
    sex = SEX_PLAN[index % len(SEX_PLAN)]
    gender = float(rng.uniform(*GENDER_RANGE[sex]))
    # A re-draw keeps the body's place in the family's build spread, a little jittered.
    jitter = 0.0 if attempt == 0 else 0.05
    macro = Macro(gender=round(gender, 4), age=round(float(rng.uniform(*AGE_RANGE)), 4),
                  muscle=round(float(np.clip(muscle + rng.uniform(-jitter, jitter), 0.0, 1.0)), 4),
                  weight=round(float(np.clip(weight + rng.uniform(-jitter, jitter), 0.0, 1.0)), 4),
                  height=round(float(rng.uniform(*HEIGHT_RANGE)), 4),
                  proportions=round(float(rng.uniform(*PROPORTIONS_RANGE)), 4),
                  cupsize=round(float(rng.uniform(*CUP_RANGE)), 4),
                  firmness=round(float(rng.uniform(*FIRMNESS_RANGE)), 4))
    mods = {}
    for name, t in LOCAL_TARGETS.items():
        w = float(rng.uniform(-t.limit, t.limit))
        if t.female_weighted:
            w *= 1.0 - gender
        mods[name] = round(w, 4)
    return PopulationBody(f"{family}-{index:02d}", family, index, attempt, sex, macro, mods)


# --- run-time skinning weights -------------------------------------------------------------
# What devices/sim/posture.py needs to re-pose any shipped or population body from its lowered
# pose: per-vertex weights of the arm segments (as body.py uses them; the hand, a part of the
# forearm's, bends at the wrist) and of the neck chain.
NECK_BONES = ("neck01", "neck02", "neck03")
WEIGHT_QUANTUM = 1.0 / 255.0     # stored as uint8


def head_bones(rig: dict) -> list[str]:
    """'head' and every bone below it in the rig (jaw, eyes, tongue, face muscles)."""
    out = []
    for bone in sorted(rig):
        b = bone
        while b:
            if b == "head":
                out.append(bone)
                break
            b = rig[b].get("parent")
    return out


def rig_weights(assets: Assets, n: int) -> dict[str, np.ndarray]:
    """Channels (n,) in [0, 1], each normalised by the vertex's total weight as body.py does."""
    import json

    from .body import FOREARM, SHOULDER_BLEND, UPPER_ARM, _bone_weights, _total_weights

    total = _total_weights(assets, n)
    safe = np.where(total > 0, total, 1.0)
    rig = json.loads(assets.read("rigs/standard/rig.default.json"))
    ch = {}
    for side in ("L", "R"):
        lr = side.lower()
        ch[f"upper_{lr}"] = _bone_weights(assets, n, UPPER_ARM, side) / safe
        ch[f"forearm_{lr}"] = _bone_weights(assets, n, FOREARM, side) / safe
        ch[f"shoulder_{lr}"] = _bone_weights(assets, n, SHOULDER_BLEND, side) / safe
        ch[f"hand_{lr}"] = _bone_weights(assets, n, FOREARM[2:], side) / safe   # wrist and hand: part of forearm_
    for bone in NECK_BONES:
        ch[bone] = _bone_weights(assets, n, (bone,), "") / safe
    ch["head"] = _bone_weights(assets, n, tuple(head_bones(rig)), "") / safe
    return {k: np.clip(v, 0.0, 1.0) for k, v in ch.items()}


def neck_chain_fractions(assets: Assets) -> np.ndarray:
    """Where the heads of neck02 and neck03 sit on the joint-neck -> joint-head segment, from the
    rig's default positions (their own heads are vertex means that use helper vertices)."""
    import json

    rig = json.loads(assets.read("rigs/standard/rig.default.json"))
    p0 = np.array(rig["neck01"]["head"]["default_position"])
    p1 = np.array(rig["head"]["head"]["default_position"])
    seg = p1 - p0
    return np.array([float((np.array(rig[b]["head"]["default_position"]) - p0) @ seg / (seg @ seg))
                     for b in ("neck02", "neck03")])
