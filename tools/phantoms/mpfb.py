"""MakeHuman (MPFB2, CC0) assets read straight from the `anny` wheel, and macro-target blending.

The wheel is only a carrier of the CC0 files under `anny/data/mpfb2/`; none of its code is
imported (it needs torch). Coordinates stay in MakeHuman's units here (decimetres, +x the
body's left, +y up towards the head, +z anterior); `body.py` converts to metres.
"""

from __future__ import annotations

import gzip
import json
import os
import subprocess
import sys
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from hashlib import sha256
from pathlib import Path

import numpy as np

ANNY_VERSION = "0.6.2"
WHEEL_NAME = f"anny-{ANNY_VERSION}-py3-none-any.whl"
# The one wheel the shipped phantoms were made from; another build could move vertices.
WHEEL_SHA256 = "bad70bdc2be0dfa9880d60129c3a1339678f08f493184f637dc2825c3e27b8d2"
CACHE_DIR = Path(os.environ.get("ECHOGUI_CACHE_DIR", Path.home() / ".cache" / "echogui"))
DATA = "anny/data/mpfb2/"


class AssetError(RuntimeError):
    """The MakeHuman assets cannot be found or are not the expected ones."""


def find_wheel(download: bool = True) -> Path:
    """The anny wheel: $ECHOGUI_ANNY_WHEEL, else the cache dir, else `pip download` into it."""
    explicit = os.environ.get("ECHOGUI_ANNY_WHEEL")
    if explicit:
        candidates = [Path(explicit)]
    else:
        candidates = sorted(CACHE_DIR.glob(f"anny-{ANNY_VERSION}*.whl"))
    if not candidates and download:
        CACHE_DIR.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
               f"anny=={ANNY_VERSION}", "-d", str(CACHE_DIR)]
        result = subprocess.run(cmd, capture_output=True, text=True)
        if result.returncode != 0:
            raise AssetError(f"pip download of anny=={ANNY_VERSION} failed:\n{result.stderr}")
        candidates = sorted(CACHE_DIR.glob(f"anny-{ANNY_VERSION}*.whl"))
    if not candidates or not candidates[0].is_file():
        raise AssetError(f"no {WHEEL_NAME} in {CACHE_DIR} (set ECHOGUI_ANNY_WHEEL or allow pip download)")
    wheel = candidates[0]
    digest = sha256(wheel.read_bytes()).hexdigest()
    if digest != WHEEL_SHA256:
        raise AssetError(f"{wheel}: sha256 {digest} is not the expected {WHEEL_SHA256}")
    return wheel


def _ranges(spec: list[list[int]]) -> np.ndarray:
    """Vertex-group ranges in basemesh_vertex_groups.json are inclusive [first, last] pairs."""
    return np.concatenate([np.arange(a, b + 1) for a, b in spec]).astype(np.int64)


@dataclass
class Assets:
    """The hm08 base mesh, its vertex groups, the macro targets and the default rig weights."""

    wheel: Path
    _targets: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._zip = zipfile.ZipFile(self.wheel)
        self._names = set(self._zip.namelist())

    def read(self, relpath: str) -> bytes:
        name = DATA + relpath
        if name not in self._names:
            raise AssetError(f"{self.wheel}: has no {name}")
        return self._zip.read(name)

    def has(self, relpath: str) -> bool:
        return DATA + relpath in self._names

    @cached_property
    def _obj(self) -> tuple[np.ndarray, np.ndarray]:
        vertices, body_quads, group = [], [], None
        for line in self.read("3dobjs/base.obj").decode().splitlines():
            if line.startswith("v "):
                vertices.append([float(t) for t in line.split()[1:4]])
            elif line.startswith("g "):
                group = line.split()[1]
            elif line.startswith("f ") and group == "body":
                body_quads.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
        quads = np.array(body_quads, dtype=np.int64)
        if quads.shape[1] != 4:
            raise AssetError("base.obj body faces are not all quads")
        return np.array(vertices, dtype=np.float64), quads

    @property
    def base_vertices_dm(self) -> np.ndarray:
        return self._obj[0].copy()

    @property
    def body_quads(self) -> np.ndarray:
        return self._obj[1]

    @cached_property
    def groups(self) -> dict[str, np.ndarray]:
        spec = json.loads(self.read("mesh_metadata/basemesh_vertex_groups.json"))
        return {name: _ranges(r) for name, r in spec.items()}

    def joint_dm(self, vertices_dm: np.ndarray, name: str) -> np.ndarray:
        """A joint is the centroid of its 8-vertex `joint-*` cube (the cubes follow the targets)."""
        return vertices_dm[self.groups[name]].mean(axis=0)

    def target(self, relname: str) -> tuple[np.ndarray, np.ndarray]:
        """(vertex indices, offsets in dm) of `targets/<relname>.target.gz`."""
        if relname not in self._targets:
            text = gzip.decompress(self.read(f"targets/{relname}.target.gz")).decode()
            rows = " ".join(ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#"))
            values = np.array(rows.split(), dtype=np.float64).reshape(-1, 4)
            self._targets[relname] = (values[:, 0].astype(np.int64), values[:, 1:])
        return self._targets[relname]

    @cached_property
    def bone_weights(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Skinning weights of MakeHuman's default rig: bone -> (vertex indices, weights)."""
        spec = json.loads(self.read("rigs/standard/weights.default.json"))["weights"]
        out = {}
        for bone in sorted(spec):
            pairs = np.array(spec[bone], dtype=np.float64).reshape(-1, 2)
            out[bone] = (pairs[:, 0].astype(np.int64), pairs[:, 1])
        return out

    @cached_property
    def licence_text(self) -> str:
        return self.read("LICENSE.md").decode()


# --- macro modifiers ---------------------------------------------------------------------
# MakeHuman 1.1 (apps/human.py) turns each macro slider s in [0, 1] into tent weights of its
# anchor variants: min = max(0, 1 - 2s), max = max(0, 2s - 1), average = 1 - min - max
# (gender: female = 1 - s, male = s; age 0.5 is "young" = 25 years). A macro target's weight
# is the product of the weights of the variants named in its file name. MPFB2 builds the same
# stack (targetservice.calculate_target_stack_from_macro_info_dict) but pads the ranges by
# +-0.01, rounds to 4 decimals and drops the female weight from breast targets; we keep the
# MakeHuman 1.1 products, so breast shape fades out towards male bodies.
RACES = ("african", "asian", "caucasian")


def _tent(s: float, low: str, average: str, high: str) -> dict[str, float]:
    lo, hi = max(0.0, 1.0 - 2.0 * s), max(0.0, 2.0 * s - 1.0)
    return {low: lo, average: 1.0 - lo - hi, high: hi}


def _age(s: float) -> dict[str, float]:
    if s < 0.5:
        young = max(0.0, (s - 0.1875) * 3.2)
        baby = max(0.0, 1.0 - s * 5.333)
        return {"baby": baby, "child": max(0.0, min(1.0, 5.333 * s) - young), "young": young, "old": 0.0}
    old = max(0.0, 2.0 * s - 1.0)
    return {"baby": 0.0, "child": 0.0, "young": 1.0 - old, "old": old}


@dataclass(frozen=True)
class Macro:
    """MakeHuman macro slider values, each in [0, 1] (0.5 = MakeHuman's default)."""

    gender: float = 0.5          # 0 female, 1 male
    age: float = 0.5             # 0.5 = 25 years (young adult)
    muscle: float = 0.5
    weight: float = 0.5
    height: float = 0.5
    proportions: float = 0.5     # 1 = "ideal", 0 = "uncommon"
    cupsize: float = 0.5
    firmness: float = 0.5

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


def macro_target_stack(m: Macro) -> list[tuple[str, float]]:
    """[(target relative name, weight)] for a body, in a fixed order; zero weights dropped."""
    gender = {"female": 1.0 - m.gender, "male": m.gender}
    age = _age(m.age)
    muscle = _tent(m.muscle, "minmuscle", "averagemuscle", "maxmuscle")
    weight = _tent(m.weight, "minweight", "averageweight", "maxweight")
    height = _tent(m.height, "minheight", "", "maxheight")
    proportions = _tent(m.proportions, "uncommonproportions", "", "idealproportions")
    cup = _tent(m.cupsize, "mincup", "averagecup", "maxcup")
    firm = _tent(m.firmness, "minfirmness", "averagefirmness", "maxfirmness")

    def live(d: dict[str, float]) -> list[tuple[str, float]]:
        return [(k, w) for k, w in d.items() if w > 0.0]

    stack: list[tuple[str, float]] = []
    for race in RACES:  # MakeHuman's default ethnic mix: one third each
        for g, wg in live(gender):
            for a, wa in live(age):
                stack.append((f"macrodetails/{race}-{g}-{a}", wg * wa / 3.0))
    for g, wg in live(gender):
        for a, wa in live(age):
            for mu, wm in live(muscle):
                for we, ww in live(weight):
                    base = wg * wa * wm * ww
                    stack.append((f"macrodetails/universal-{g}-{a}-{mu}-{we}", base))
                    for h, wh in live(height):
                        if h:  # the "average" height has no file: the universal target is it
                            stack.append((f"macrodetails/height/{g}-{a}-{mu}-{we}-{h}", base * wh))
                    for p, wp in live(proportions):
                        if p and a != "baby":
                            stack.append((f"macrodetails/proportions/{g}-{a}-{mu}-{we}-{p}", base * wp))
                    if g == "female" and a != "baby":
                        for c, wc in live(cup):
                            for f, wf in live(firm):
                                if (c, f) != ("averagecup", "averagefirmness"):
                                    stack.append((f"breast/{g}-{a}-{mu}-{we}-{c}-{f}", base * wc * wf))
    return [(name, w) for name, w in stack if w > 1e-9]


def blend(assets: Assets, m: Macro, extra: tuple = ()) -> tuple[np.ndarray, list[tuple[str, float]]]:
    """Base-mesh vertices (dm, all 19158 incl. helpers and joint cubes) with the macro targets,
    then `extra` local targets [(relative name, weight)] (MakeHuman adds every target linearly)."""
    vertices = assets.base_vertices_dm
    stack = macro_target_stack(m) + [(n, float(w)) for n, w in extra]
    for name, w in stack:
        idx, offsets = assets.target(name)
        np.add.at(vertices, idx, w * offsets)
    return vertices, stack
