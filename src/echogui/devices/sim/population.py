"""The bodies a simulated patient can have: the 13 shipped phantoms and the widened population.

Both are read from shipped files only (made by tools/make_phantoms.py and
tools/make_population.py; no MakeHuman wheel at run time). A population body is one of
the families `tune`, `validate`, `test` (resources/population/<family>.npz + .json), named
`<family>-<index:02d>`; it is never an atlas or shape-model member (core.atlas reads
resources/phantoms only). Every body shares the hm08 triangulation and the skinning weights
of resources/population/rig.npz, which is what lets devices/sim/posture.py re-pose any of them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from echogui import paths
from echogui.core.errors import InputError

FAMILIES = ("tune", "validate", "test", "test2", "test3")
WEIGHT_QUANTUM = 1.0 / 255.0


@dataclass(frozen=True)
class BodyModel:
    """One body lying supine at the bed marks, arms lowered, in the phantom frame {P}."""

    name: str
    vertices: np.ndarray              # (V, 3) float64, metres, {P}; vertex i = hm08 vertex i
    faces: np.ndarray                 # (F, 3) int64
    joints: dict[str, np.ndarray]     # joint-cube centroids, {P}
    sex: str
    pmi_m: np.ndarray                 # the static body's PMI by the contract's rule, {P}
    pmi_normal: np.ndarray
    source: str                       # 'shipped' | 'population'
    family: str | None = None
    meta: dict = field(default_factory=dict, repr=False)


@dataclass(frozen=True)
class Rig:
    """Skinning weights of MakeHuman's default rig, per hm08 body vertex, in [0, 1]."""

    faces: np.ndarray                 # (F, 3) int64, the hm08 body triangulation
    weights: dict[str, np.ndarray]    # upper_l/r, forearm_l/r (incl. the hand), hand_l/r (wrist
                                      # and hand, part of forearm), shoulder_l/r, neck01..03, head
    neck_chain_fractions: np.ndarray  # heads of neck02, neck03 on joint-neck -> joint-head

    def arm(self, side: str) -> np.ndarray:
        """Weight of the upper arm and forearm (+ hand) of side 'l' or 'r'."""
        return self.weights[f"upper_{side}"] + self.weights[f"forearm_{side}"]

    @property
    def arms(self) -> np.ndarray:
        return np.clip(self.arm("l") + self.arm("r"), 0.0, 1.0)

    @property
    def neck_head(self) -> np.ndarray:
        return np.clip(sum(self.weights[k] for k in ("neck01", "neck02", "neck03", "head")), 0.0, 1.0)


def _npz(path: Path) -> dict:
    if not path.is_file():
        raise InputError("file not found (regenerate with tools/make_population.py)", path)
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@lru_cache(maxsize=1)
def load_rig() -> Rig:
    z = _npz(paths.POPULATION_DIR / "rig.npz")
    names = [str(c) for c in z["channels"]]
    w = {n: z["weights"][i].astype(np.float64) * WEIGHT_QUANTUM for i, n in enumerate(names)}
    return Rig(z["faces"].astype(np.int64), w, np.asarray(z["neck_chain_fractions"], dtype=float))


@lru_cache(maxsize=4)
def _family(family: str) -> tuple[dict, np.ndarray]:
    if family not in FAMILIES:
        raise InputError(f"no population family {family!r} (known: {', '.join(FAMILIES)})")
    d = paths.POPULATION_DIR
    meta = json.loads((d / f"{family}.json").read_text(encoding="utf-8"))
    z = _npz(d / meta["vertices_file"])
    q = z["mean"].T[None].astype(np.int64) + z["diff"].transpose(0, 2, 1).astype(np.int64)
    return meta, q * float(meta["quantum_m"])


def family_bodies(family: str) -> list[str]:
    """The body ids of a population family, in order."""
    return [b["id"] for b in _family(family)[0]["bodies"]]


def is_population_body(name: str) -> bool:
    return name.split("-")[0] in FAMILIES and "-" in name


def available_bodies() -> list[str]:
    from echogui.core.phantoms import list_phantoms

    return list_phantoms() + [b for f in FAMILIES for b in family_bodies(f)]


def _vectors(d: dict) -> dict[str, np.ndarray]:
    return {k: np.asarray(v, dtype=float) for k, v in d.items()}


@lru_cache(maxsize=8)
def _shipped_extra_joints() -> dict:
    path = paths.POPULATION_DIR / "shipped_joints.json"
    if not path.is_file():
        raise InputError("file not found (regenerate with tools/make_population.py)", path)
    return json.loads(path.read_text(encoding="utf-8"))["joints_m"]


def load_body(name: str) -> BodyModel:
    """A shipped phantom by name, or a population body by id (e.g. 'tune-03')."""
    rig = load_rig()
    if is_population_body(name):
        family = name.split("-")[0]
        meta, verts = _family(family)
        ids = [b["id"] for b in meta["bodies"]]
        if name not in ids:
            raise InputError(f"no population body {name!r} (family {family}: {ids[0]} .. {ids[-1]})")
        k = ids.index(name)
        b = meta["bodies"][k]
        return BodyModel(name, verts[k].copy(), rig.faces, _vectors(b["joints_m"]), b["sex"],
                         np.asarray(b["pmi_m"], float), np.asarray(b["pmi_normal"], float), "population",
                         family, b)
    from echogui.core.phantoms import list_phantoms, load_phantom

    if name not in list_phantoms():
        raise InputError(f"no body named {name!r} (a shipped phantom: {', '.join(list_phantoms())}; "
                         f"or a population body such as tune-00)")
    ph = load_phantom(name)
    joints = _vectors(ph.meta["joints_m"])
    joints.update(_vectors(_shipped_extra_joints()[name]))
    return BodyModel(name, ph.vertices.copy(), ph.faces.astype(np.int64), joints, ph.meta.get("sex", ""),
                     ph.pmi_m, ph.pmi_normal, "shipped", None, ph.meta)
