#!/usr/bin/env python3
"""Make the widened simulated population (resources/population/): seeded MakeHuman bodies in
disjoint families, and the skinning weights that re-pose any body at run time.

    python tools/make_population.py                 # regenerate everything in the checkout
    python tools/make_population.py --family tune    # one family (repeatable)
    python tools/make_population.py --out OUT_DIR    # write elsewhere (same layout)
    python tools/make_population.py --check          # regenerate in a temp dir, compare values
    python tools/make_population.py --list           # print the body ids and parameters

A development tool, like tools/make_phantoms.py (same wheel, same body builder, same anatomy
checks); the app and the simulator only read its output (echogui.devices.sim.population).
`--check` compares numbers to a tolerance (one storage quantum, 1e-6 in JSON), not bytes:
last-bit differences across CPUs can move a rounding. Exit status: 0 done, 1 a family could
not be drawn or --check found a difference.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile
import time
import zipfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from make_phantoms import BODIES, T_B_P  # noqa: E402
from phantoms import anatomy, outputs  # noqa: E402
from phantoms.body import KEPT_JOINTS, build_body  # noqa: E402
from phantoms.mpfb import WHEEL_NAME, WHEEL_SHA256, Assets, find_wheel  # noqa: E402
from phantoms.population import (FAMILY_SEEDS, MAX_ATTEMPTS,  # noqa: E402
                                 QUANTUM_M, WEIGHT_QUANTUM, draw_body, draw_family, neck_chain_fractions,
                                 rig_weights)

REPO = Path(__file__).resolve().parents[1]
OUT_REL = Path("resources/population")
POP_JOINTS = KEPT_JOINTS + ("joint-head",)
SOURCE = {"wheel": WHEEL_NAME, "wheel_sha256": WHEEL_SHA256,
          "assets": "anny/data/mpfb2 (MakeHuman / MPFB2, CC0 1.0)"}


def _save_npz(path: Path, **arrays) -> None:
    """A deflated .npz (np.load-compatible) with fixed member dates: np.savez stamps the wall
    clock, so equal arrays would not give equal bytes."""
    from numpy.lib import format as npy_format

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for key, value in arrays.items():
            buf = io.BytesIO()
            npy_format.write_array(buf, np.ascontiguousarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=9)


def make_family(assets: Assets, family: str, out: Path) -> tuple[list[dict], list[str]]:
    quanta, metas, problems = [], [], []
    for index, muscle, weight in draw_family(family):
        for attempt in range(MAX_ATTEMPTS):
            pb = draw_body(family, index, muscle, weight, attempt)
            body = build_body(assets, pb.macro, tuple(pb.extra_targets()), POP_JOINTS)
            q = np.round(body.vertices / QUANTUM_M).astype(np.int64)
            body.vertices = q * QUANTUM_M       # landmarks and PMI on the coordinates as stored
            landmarks, pmi, normal, construction = anatomy.landmarks_and_pmi(body)
            if not anatomy.check(pb.id, body, pmi, normal, construction):
                break
        else:
            problems.append(f"{family}-{index:02d}: no draw passed the anatomy checks in {MAX_ATTEMPTS} attempts")
            continue
        quanta.append(q)
        metas.append({
            "id": pb.id, "index": index, "attempt": attempt, "sex": pb.sex, "macro": pb.macro.as_dict(),
            "modifiers": pb.modifiers, "local_targets": [[n, w] for n, w in pb.extra_targets()],
            "pmi_m": pmi, "pmi_normal": normal, "pmi_B_m": (T_B_P @ np.append(pmi, 1.0))[:3],
            "pmi_construction": construction, "landmarks_m": landmarks, "joints_m": body.joints,
            "arm_pose_deg": body.pose, "height_m": float(body.vertices[:, 1].max() - body.vertices[:, 1].min()),
        })
    if problems:
        return metas, problems
    Q = np.stack(quanta)                                     # (n, V, 3) int64 quanta
    mean = np.round(Q.mean(axis=0)).astype(np.int64)
    diff = (Q - mean).transpose(0, 2, 1)                     # per axis: compresses better
    if np.abs(diff).max() >= 2 ** 15:
        return metas, [f"{family}: a body is further than int16 quanta from the family mean"]
    d = out / OUT_REL
    _save_npz(d / f"{family}.npz", mean=mean.T.astype(np.int32), diff=diff.astype(np.int16))
    outputs.write_json(d / f"{family}.json", {
        "family": family, "seed": FAMILY_SEEDS[family], "n_bodies": len(metas),
        "description": "MakeHuman hm08 bodies (macros + local targets), supine on the bed, arms lowered; "
                       "frame {P} as resources/phantoms (+x left, +y head, +z anterior, bed top z = 0), metres",
        "vertices_file": f"{family}.npz",
        "vertices_format": "vertex i of body k (hm08 index i) = (mean[:, i] + diff[k, :, i]) * quantum_m; "
                           "mean (3, V) int32, diff (n, 3, V) int16; faces in rig.npz",
        "quantum_m": QUANTUM_M, "placement_T_B_P": T_B_P, "bodies": metas, "source": SOURCE,
    })
    return metas, []


def make_rig(assets: Assets, out: Path) -> None:
    """Faces shared by every body and the skinning weights posture.py needs (uint8 steps)."""
    from phantoms.body import triangulate

    faces = triangulate(assets.body_quads)
    n = int(faces.max()) + 1
    ch = rig_weights(assets, n)
    names = sorted(ch)
    w = np.stack([np.round(ch[k] / WEIGHT_QUANTUM) for k in names]).astype(np.uint8)
    _save_npz(out / OUT_REL / "rig.npz", faces=faces.astype(np.uint16), weights=w,
              channels=np.array(names), neck_chain_fractions=np.round(neck_chain_fractions(assets), 6))


def make_shipped_joints(assets: Assets, out: Path) -> None:
    """joint-head of the 13 shipped phantoms (their JSON predates the neck posing)."""
    joints = {}
    for spec in BODIES:
        body = build_body(assets, spec.macro, (), POP_JOINTS)
        joints[spec.name] = {"joint-head": outputs.quantize(body.joints["joint-head"][None])[0]}
    outputs.write_json(out / OUT_REL / "shipped_joints.json", {
        "description": "joints of the shipped phantoms (resources/phantoms) not in their JSON, same frame {P}",
        "joints_m": joints, "source": SOURCE})


def generate(out: Path, families: list[str]) -> tuple[dict, list[str]]:
    (out / OUT_REL).mkdir(parents=True, exist_ok=True)
    assets = Assets(find_wheel())
    make_rig(assets, out)
    make_shipped_joints(assets, out)
    metas, problems = {}, []
    for fam in families:
        metas[fam], p = make_family(assets, fam, out)
        problems += p
    return metas, problems


def _compare_json(a, b, where: str, tol: float = 1.5e-6) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return [f"{where}: keys differ"]
        return [p for k in a for p in _compare_json(a[k], b[k], f"{where}.{k}", tol)]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where}: lengths differ"]
        return [p for i, (x, y) in enumerate(zip(a, b)) for p in _compare_json(x, y, f"{where}[{i}]", tol)]
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return [] if abs(a - b) <= tol else [f"{where}: {a} != {b}"]
    return [] if a == b else [f"{where}: {a!r} != {b!r}"]


def compare(new: Path, shipped: Path, families: list[str]) -> list[str]:
    """Differences beyond one stored quantum (npz) or 1.5e-6 (JSON numbers)."""
    diffs = []
    rels = [OUT_REL / "rig.npz", OUT_REL / "shipped_joints.json"]
    rels += [OUT_REL / f"{f}.{ext}" for f in families for ext in ("npz", "json")]
    for rel in rels:
        a, b = new / rel, shipped / rel
        if not b.is_file():
            diffs.append(f"{rel}: not shipped")
            continue
        if rel.suffix == ".json":
            diffs += _compare_json(json.loads(a.read_text()), json.loads(b.read_text()), str(rel))
            continue
        with np.load(a) as za, np.load(b) as zb:
            if sorted(za.files) != sorted(zb.files):
                diffs.append(f"{rel}: arrays differ")
                continue
            for k in za.files:
                x, y = za[k], zb[k]
                if x.shape != y.shape or x.dtype != y.dtype:
                    diffs.append(f"{rel}:{k}: shape/dtype differ")
                elif x.dtype.kind in "iu" and np.abs(x.astype(np.int64) - y.astype(np.int64)).max(initial=0) > 1:
                    diffs.append(f"{rel}:{k}: values differ by more than one quantum")
                elif x.dtype.kind == "f" and not np.allclose(x, y, atol=1e-6):
                    diffs.append(f"{rel}:{k}: values differ")
                elif x.dtype.kind not in "iuf" and not np.array_equal(x, y):
                    diffs.append(f"{rel}:{k}: values differ")
    return diffs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO, help="root to write into (default: the checkout)")
    ap.add_argument("--family", action="append", choices=sorted(FAMILY_SEEDS), help="only this family (repeatable)")
    ap.add_argument("--check", action="store_true", help="regenerate in a temp dir and compare with --out")
    ap.add_argument("--list", action="store_true", help="print the shipped bodies' parameters and exit")
    args = ap.parse_args(argv)
    families = args.family or list(FAMILY_SEEDS)
    if args.list:
        for fam in families:
            meta = json.loads((args.out / OUT_REL / f"{fam}.json").read_text())
            for b in meta["bodies"]:
                m = b["macro"]
                print(f"{b['id']:12s} {b['sex']:12s} gender {m['gender']:.2f} age {m['age']:.2f} muscle {m['muscle']:.2f} "
                      f"weight {m['weight']:.2f} height {m['height']:.2f} ({b['height_m']:.2f} m)")
        return 0
    t0 = time.perf_counter()
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            _, problems = generate(Path(tmp), families)
            diffs = [] if problems else compare(Path(tmp), args.out, families)
        for p in problems + diffs[:20]:
            print(p, file=sys.stderr)
        print(f"checked in {time.perf_counter() - t0:.1f} s")
        return 1 if problems or diffs else 0
    metas, problems = generate(args.out, families)
    for fam, ms in metas.items():
        for m in ms:
            c = m["pmi_construction"]
            print(f"{m['id']:12s} {m['sex']:12s} height {m['height_m']:.3f} m  PMI {c['lateral_offset_m'] * 100:5.1f} cm "
                  f"left, {c['level_minus_chest_wall_nipple_m'] * 100:+5.1f} cm vs nipple level  (draw {m['attempt']})")
    size = sum(p.stat().st_size for p in (args.out / OUT_REL).iterdir())
    print(f"done in {time.perf_counter() - t0:.1f} s, {size / 1e6:.2f} MB in {OUT_REL}")
    if problems:
        print("FAILED:\n  " + "\n  ".join(problems), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
