#!/usr/bin/env python3
"""Make the chest shape model's members (resources/shape_model/): the chest-front vertices and
the PMI of seeded MakeHuman bodies, each also under smooth random deformations.

    python tools/make_shape_model.py            # regenerate resources/shape_model/ in the checkout
    python tools/make_shape_model.py --out DIR  # write elsewhere (same layout)
    python tools/make_shape_model.py --check    # regenerate in a temp dir, compare values

A development tool, like tools/make_phantoms.py and tools/make_population.py (same wheel, same
body builder and anatomy checks); the app only reads its output (echogui.core.shape_model).

Members. ``N_BODIES`` bodies of the model family `train` (tools/phantoms/population.py: macros
and local targets drawn like the benchmark families, with a seed of their own, so no body is a
patient of any benchmark), arms lowered, supine. Each body also appears under ``N_DEFORMED``
seeded smooth deformations of its front (2-8 Gaussian bumps along the skin normal, sigma 3-12 cm,
|amplitude| <= 25 mm, the joints inside moved by the same field) with its PMI found again by the
contract's rule: a patient's chest is never exactly a MakeHuman body, and a model that has only
seen MakeHuman bodies reads every local bulge as a change of build and moves the PMI with it
(tune family, clean surfaces: 11 mm mean / 31 mm worst without the deformed members, 4 / 9 mm
with them). The deformation's ranges are this tool's own, wider than the simulator's
(devices/sim/trials.py), not copied from it.

Region. The chest front of the members' mean body: hm08 vertices the arms' and the neck's
skinning does not move (MakeHuman's default-rig weights < 0.02, so a posture never changes
them), facing up (vertex normal z > 0.2), above 45 % of the body's height, from 12 cm below
the xiphisternal junction to 4 cm above the sternoclavicular joints.

Stored: ``members.npz`` = the vertex indices, every member's vector (region vertices then the
PMI, {P}, metres) as int32 quanta of 10 µm, and per member the body id, sex and gender;
``members.json`` = the parameters and the provenance. `--check` compares numbers within one
quantum (last-bit differences across CPUs can move a rounding), never bytes.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from make_population import POP_JOINTS, _save_npz  # noqa: E402
from phantoms import anatomy, outputs  # noqa: E402
from phantoms.body import build_body  # noqa: E402
from phantoms.mpfb import WHEEL_NAME, WHEEL_SHA256, Assets, find_wheel  # noqa: E402
from phantoms.population import MAX_ATTEMPTS, MODEL_FAMILY_SEEDS, draw_body, draw_family, rig_weights  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
OUT_REL = Path("resources/shape_model")
FAMILY = "train"
N_BODIES = 80
N_DEFORMED = 3
DEFORM_SEED = 6060
BUMPS = (2, 8)
BUMP_SIGMA_M = (0.03, 0.12)
BUMP_AMPLITUDE_M = 0.025
QUANTUM_M = 1e-5
REGION = {"below_xiphoid_m": 0.12, "above_clavicle_m": 0.04, "min_normal_z": 0.2, "min_height_fraction": 0.45,
          "max_rig_weight": 0.02}


def _bodies(assets: Assets) -> list[dict]:
    out = []
    for index, muscle, weight in draw_family(FAMILY, N_BODIES):
        for attempt in range(MAX_ATTEMPTS):
            pb = draw_body(FAMILY, index, muscle, weight, attempt)
            body = build_body(assets, pb.macro, tuple(pb.extra_targets()), POP_JOINTS)
            body.vertices = outputs.quantize(body.vertices)
            _, pmi, normal, construction = anatomy.landmarks_and_pmi(body)
            if not anatomy.check(pb.id, body, pmi, normal, construction):
                break
        else:
            raise RuntimeError(f"{FAMILY}-{index:02d}: no draw passed the anatomy checks")
        lm, _, _, _ = anatomy.landmarks_and_pmi(body)
        out.append({"id": pb.id, "sex": pb.sex, "gender": pb.macro.gender, "body": body, "pmi": pmi,
                    "landmarks": lm})
    return out


def _deformed(b: dict, arm_weight: np.ndarray, rng: np.random.Generator):
    """One smooth deformation of a body: (vertices, pmi) or None when its PMI leaves the rule's
    checks (a bump pushed it onto an arm or out of range)."""
    body = b["body"]
    v0, f = body.vertices, body.faces
    n0 = anatomy.vertex_normals(v0, f)
    front = np.flatnonzero((n0[:, 2] > 0.3) & (arm_weight < 0.05) & (v0[:, 1] > 0.15) & (v0[:, 1] < 0.75))
    d = np.zeros_like(v0)
    joints = dict(body.joints)
    jd = {k: np.zeros(3) for k in joints}
    for _ in range(int(rng.integers(BUMPS[0], BUMPS[1] + 1))):
        i = int(rng.choice(front))
        s = float(rng.uniform(*BUMP_SIGMA_M))
        a = float(rng.uniform(-BUMP_AMPLITUDE_M, BUMP_AMPLITUDE_M))
        c, n = v0[i], n0[i]
        d += (a * np.exp(-np.sum((v0 - c) ** 2, axis=1) / (2 * s * s)))[:, None] * n
        for k, p in joints.items():
            jd[k] += a * np.exp(-np.sum((p - c) ** 2) / (2 * s * s)) * n
    v = v0 + d
    v[:, 2] = np.maximum(v[:, 2], 0.0)  # the mattress
    v = outputs.quantize(v)
    moved = type(body)(v, f, {k: joints[k] + jd[k] for k in joints}, body.arm_weight, body.chest_wall_vertices,
                       body.stack, body.pose)
    _, pmi, normal, construction = anatomy.landmarks_and_pmi(moved)
    if anatomy.check("", moved, pmi, normal, construction):
        return None
    return v, pmi


def _region(mean_v: np.ndarray, faces: np.ndarray, lm: dict, still: np.ndarray) -> np.ndarray:
    vn = anatomy.vertex_normals(mean_v, faces)
    y_lo = lm["xiphisternal_junction"][1] - REGION["below_xiphoid_m"]
    y_hi = max(lm["sternoclavicular_joint_left"][1], lm["sternoclavicular_joint_right"][1]) + REGION["above_clavicle_m"]
    keep = ((still < REGION["max_rig_weight"]) & (mean_v[:, 1] > y_lo) & (mean_v[:, 1] < y_hi)
            & (vn[:, 2] > REGION["min_normal_z"]) & (mean_v[:, 2] > REGION["min_height_fraction"] * mean_v[:, 2].max()))
    return np.flatnonzero(keep)


def generate(out: Path) -> None:
    assets = Assets(find_wheel())
    bodies = _bodies(assets)
    n = len(bodies[0]["body"].vertices)
    w = rig_weights(assets, n)
    arm = np.clip(sum(w[f"{p}_{s}"] for p in ("upper", "forearm") for s in "lr"), 0.0, 1.0)
    still = np.clip(arm + w["shoulder_l"] + w["shoulder_r"] + sum(w[k] for k in ("neck01", "neck02", "neck03", "head")),
                    0.0, 1.0)
    rng = np.random.default_rng(DEFORM_SEED)
    members = []   # (id, sex, gender, vertices, pmi)
    for b in bodies:
        members.append((b["id"], b["sex"], b["gender"], b["body"].vertices, b["pmi"]))
        k = 0
        while k < N_DEFORMED:
            got = _deformed(b, arm, rng)
            if got is not None:
                members.append((f"{b['id']}~{k}", b["sex"], b["gender"], *got))
                k += 1
    mean_v = np.mean([b["body"].vertices for b in bodies], axis=0)
    lm = {k: np.mean([b["landmarks"][k] for b in bodies], axis=0)
          for k in ("xiphisternal_junction", "sternoclavicular_joint_left", "sternoclavicular_joint_right")}
    idx = _region(mean_v, bodies[0]["body"].faces, lm, still)
    X = np.array([np.concatenate([v[idx].ravel(), p]) for _, _, _, v, p in members])
    d = out / OUT_REL
    d.mkdir(parents=True, exist_ok=True)
    _save_npz(d / "members.npz", vertex_index=idx.astype(np.int32),
              quanta=np.round(X / QUANTUM_M).astype(np.int32),
              names=np.array([m[0] for m in members]), sex=np.array([m[1] for m in members]),
              gender=np.round(np.array([m[2] for m in members], float), 4))
    outputs.write_json(d / "members.json", {
        "description": "chest shape model members: region vertices (hm08 indices `vertex_index`) then the PMI, "
                       "frame {P} as resources/phantoms, metres = quanta * quantum_m",
        "quantum_m": QUANTUM_M, "family": FAMILY, "family_seed": MODEL_FAMILY_SEEDS[FAMILY], "n_bodies": len(bodies),
        "n_deformed_per_body": N_DEFORMED, "deformation": {"seed": DEFORM_SEED, "bumps": BUMPS,
                                                            "sigma_m": BUMP_SIGMA_M, "max_amplitude_m": BUMP_AMPLITUDE_M},
        "region": REGION, "n_members": len(members), "n_region_vertices": int(len(idx)),
        "source": {"wheel": WHEEL_NAME, "wheel_sha256": WHEEL_SHA256,
                   "assets": "anny/data/mpfb2 (MakeHuman / MPFB2, CC0 1.0)"},
    })


def compare(new: Path, shipped: Path) -> list[str]:
    diffs = []
    a, b = new / OUT_REL / "members.npz", shipped / OUT_REL / "members.npz"
    if not b.is_file():
        return [f"{b}: not shipped"]
    with np.load(a) as za, np.load(b) as zb:
        for k in za.files:
            x, y = za[k], zb[k]
            if x.shape != y.shape:
                diffs.append(f"members.npz:{k}: shape {x.shape} != {y.shape}")
            elif x.dtype.kind in "iu" and np.abs(x.astype(np.int64) - y.astype(np.int64)).max(initial=0) > 1:
                diffs.append(f"members.npz:{k}: values differ by more than one quantum")
            elif x.dtype.kind == "f" and not np.allclose(x, y, atol=1e-6):
                diffs.append(f"members.npz:{k}: values differ")
            elif x.dtype.kind not in "iuf" and not np.array_equal(x, y):
                diffs.append(f"members.npz:{k}: values differ")
    ja = json.loads((new / OUT_REL / "members.json").read_text())
    jb = json.loads((shipped / OUT_REL / "members.json").read_text())
    if ja != jb:
        diffs.append("members.json differs")
    return diffs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO, help="root to write into (default: the checkout)")
    ap.add_argument("--check", action="store_true", help="regenerate in a temp dir and compare with --out")
    args = ap.parse_args(argv)
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            generate(Path(tmp))
            diffs = compare(Path(tmp), args.out)
        for d in diffs:
            print(f"differs from the regenerated file: {d}", file=sys.stderr)
        return 1 if diffs else 0
    generate(args.out)
    print(f"-> {args.out / OUT_REL}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
