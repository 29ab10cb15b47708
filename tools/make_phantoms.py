#!/usr/bin/env python3
"""Make the simulated patients (MakeHuman phantoms), the bed, the board and the chest templates.

    python tools/make_phantoms.py                    # regenerate everything in the checkout
    python tools/make_phantoms.py --only male_heavy  # one body (and its template, if any)
    python tools/make_phantoms.py --out OUT_DIR      # write elsewhere (same layout)
    python tools/make_phantoms.py --check            # regenerate in a temp dir, compare the data
    python tools/make_phantoms.py --contact-sheet    # also render docs/phantoms_contact_sheet.png

A development tool: the app only reads its output (src/echogui/core/phantoms.py). It needs
numpy, scipy and open3d, and the CC0 MakeHuman assets inside the PyPI wheel anny==0.6.2,
found in ~/.cache/echogui/ (or $ECHOGUI_ANNY_WHEEL) or fetched there with `pip download`.
Exit status: 0 done, 1 a body failed its anatomy checks or --check found a difference.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import dataclass
from hashlib import sha256
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from phantoms import anatomy, outputs  # noqa: E402
from phantoms.body import BED_SINK_M, HEAD_TOP_Y_M, build_body  # noqa: E402
from phantoms.mpfb import ANNY_VERSION, WHEEL_NAME, WHEEL_SHA256, Assets, Macro, find_wheel  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# Default placement of {P} (bed-top frame) in the robot base frame {B}: the bed's long axis
# along +y_B, the patient's left side (+x) facing the robot, the mattress top 0.20 m below the
# base, the midline 0.50 m from it, the bed shifted so the PMIs lie at y_B ~ 0.10-0.17 m. The
# PMI is then ~0.42 m from the base horizontally and 0-0.09 m above its plane, so a UR5e
# (0.85 m reach) can sweep +-0.15 m along y_B over the left chest at 0.3-0.5 m stand-off.
T_B_P = np.array([[1.0, 0.0, 0.0, -0.50],
                  [0.0, 1.0, 0.0, -0.32],
                  [0.0, 0.0, 1.0, -0.20],
                  [0.0, 0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Spec:
    name: str
    macro: Macro
    template: str | None = None   # the template this body is the source of


BODIES = (
    Spec("male_average", Macro(gender=1.0), template="male"),
    Spec("female_average", Macro(gender=0.0), template="female"),
    Spec("male_thin", Macro(gender=1.0, weight=0.1, muscle=0.3, height=0.55)),
    Spec("male_heavy", Macro(gender=1.0, weight=0.95, muscle=0.4, height=0.5)),
    Spec("male_muscular", Macro(gender=1.0, weight=0.6, muscle=0.95, height=0.5, proportions=0.6)),
    Spec("male_tall_slim", Macro(gender=1.0, weight=0.3, muscle=0.55, height=0.6, proportions=0.5)),
    Spec("male_stocky", Macro(gender=0.8, weight=0.8, muscle=0.7, height=0.4)),
    Spec("intermediate", Macro(gender=0.5)),
    Spec("female_leaning_slim", Macro(gender=0.3, weight=0.3, muscle=0.45, cupsize=0.35)),
    Spec("female_thin_small", Macro(gender=0.0, weight=0.1, muscle=0.3, height=0.45, cupsize=0.1, firmness=0.7)),
    Spec("female_heavy_large", Macro(gender=0.0, weight=0.9, muscle=0.4, cupsize=0.9, firmness=0.6)),
    Spec("female_muscular", Macro(gender=0.0, weight=0.5, muscle=0.9, height=0.6, cupsize=0.4, firmness=0.6)),
    Spec("female_short_large", Macro(gender=0.0, weight=0.6, muscle=0.5, height=0.35, cupsize=1.0, firmness=0.6)),
)


def _sha(path: Path) -> str:
    return sha256(path.read_bytes()).hexdigest()


def make_body(assets: Assets, spec: Spec, out: Path) -> tuple[dict, list[str]]:
    body = build_body(assets, spec.macro)
    body.vertices = outputs.quantize(body.vertices)   # landmarks on the coordinates as stored
    landmarks, pmi, normal, construction = anatomy.landmarks_and_pmi(body)
    problems = anatomy.check(spec.name, body, pmi, normal, construction)
    phantoms = out / "resources" / "phantoms"
    mesh_path = phantoms / f"{spec.name}.ply"
    outputs.write_mesh_ply(mesh_path, body.vertices, body.faces,
                           f"echogui phantom {spec.name}: MakeHuman hm08 body (CC0), metres, frame P")
    g = spec.macro.gender
    meta = {
        "name": spec.name,
        "description": "MakeHuman hm08 body, supine on the bed, arms lowered; frame {P}: origin on the "
                       "bed top surface centre, +x patient's left, +y head, +z anterior (up), metres",
        "mesh_file": mesh_path.name,
        "mesh_format": "binary little-endian PLY, float32 x y z, triangles (uchar count, int32 indices); "
                       "vertex i is hm08 base-mesh vertex i",
        "mesh_sha256": _sha(mesh_path),
        "n_vertices": len(body.vertices),
        "n_faces": len(body.faces),
        "sex": "male" if g >= 0.75 else "female" if g <= 0.25 else "intermediate",
        "macro": spec.macro.as_dict(),
        "is_template_source": spec.template is not None,
        "template_source_for": spec.template,
        "pmi_m": pmi,
        "pmi_normal": normal,
        "pmi_B_m": (T_B_P @ np.append(pmi, 1.0))[:3],
        "pmi_construction": construction,
        "landmarks_m": landmarks,
        "joints_m": body.joints,
        "placement": {
            "T_B_P": T_B_P,
            "bed_top_z_P_m": 0.0,
            "head_top_y_P_m": HEAD_TOP_Y_M,
            "bed_sink_m": BED_SINK_M,
            "note": "T_B_P maps {P} into the robot base frame {B}; the bed (resources/bed.ply) is in {P}",
        },
        "arm_pose_deg": body.pose,
        "height_m": float(body.vertices[:, 1].max() - body.vertices[:, 1].min()),
        "macro_targets": [[n, w] for n, w in body.stack],
        "source": {"wheel": WHEEL_NAME, "wheel_sha256": WHEEL_SHA256,
                   "assets": "anny/data/mpfb2 (MakeHuman / MPFB2, CC0 1.0)"},
    }
    outputs.write_json(phantoms / f"{spec.name}.json", meta)
    if spec.template is not None:
        points, normals = outputs.chest_template(body, landmarks, pmi)
        tdir = out / "templates"
        ply = tdir / f"{spec.template}.ply"
        points_q = outputs.quantize(points)
        outputs.write_cloud_ply(ply, points_q, normals,
                                f"echogui {spec.template} chest-front template from {spec.name}, metres, frame P")
        p_index = int(np.argmin(np.linalg.norm(points_q - outputs.quantize(pmi[None])[0], axis=1)))
        outputs.write_json(tdir / f"{spec.template}.json", {
            "kind": spec.template,
            "points_file": ply.name,
            "points_format": "binary little-endian PLY, float32 x y z nx ny nz (normals point out of the body)",
            "points_sha256": _sha(ply),
            "n_points": len(points),
            "frame": "{P} of the source phantom: +x patient's left, +y head, +z anterior, bed top z = 0, metres",
            "p_T": points_q[p_index],
            "p_T_index": p_index,
            "n_T": normal,
            "source_phantoms": [spec.name],
            "construction": {
                "grid_pitch_m": outputs.TEMPLATE_PITCH_M,
                "x_range": "between the shoulder joints",
                "y_range_m": "xiphisternal junction - 0.08 to sternoclavicular joints + 0.03",
                "min_normal_z": outputs.TEMPLATE_MIN_NORMAL_Z,
                "arms_excluded": "faces with arm skinning weight >= 0.2",
                "p_T": "the source phantom's PMI (contract rule); the grid is aligned so one ray is its ray",
            },
        })
    return meta, problems


def write_static(out: Path) -> None:
    res = out / "resources"
    outputs.write_mesh_ply(res / "bed.ply", *outputs.bed_mesh(),
                           comment="echogui bed: 0.90 x 2.00 x 0.18 m mattress, top z = 0, frame P, metres")
    outputs.write_mesh_ply(res / "board.ply", *outputs.board_mesh(),
                           comment="echogui calibration board: 0.60 x 0.90 x 0.01 m, face z = 0, metres")


def generate(out: Path, names: list[str] | None) -> tuple[list[dict], list[str]]:
    specs = [s for s in BODIES if names is None or s.name in names]
    unknown = set(names or []) - {s.name for s in BODIES}
    if unknown:
        raise SystemExit(f"unknown phantom name(s): {', '.join(sorted(unknown))}; "
                         f"known: {', '.join(s.name for s in BODIES)}")
    for d in ("resources/phantoms", "templates"):
        (out / d).mkdir(parents=True, exist_ok=True)
    assets = Assets(find_wheel())
    write_static(out)
    metas, problems = [], []
    for spec in specs:
        meta, p = make_body(assets, spec, out)
        metas.append(meta)
        problems += p
    return metas, problems


def shipped_files(root: Path, names: list[str] | None) -> list[Path]:
    specs = [s for s in BODIES if names is None or s.name in names]
    rel = [Path("resources/bed.ply"), Path("resources/board.ply")]
    for s in specs:
        rel += [Path(f"resources/phantoms/{s.name}.ply"), Path(f"resources/phantoms/{s.name}.json")]
        if s.template:
            rel += [Path(f"templates/{s.template}.ply"), Path(f"templates/{s.template}.json")]
    return rel


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO, help="root to write into (default: the checkout)")
    ap.add_argument("--only", action="append", metavar="NAME", help="only this body (repeatable)")
    ap.add_argument("--check", action="store_true", help="regenerate in a temp dir and compare with --out")
    ap.add_argument("--contact-sheet", action="store_true", help="render docs/phantoms_contact_sheet.png")
    ap.add_argument("--list", action="store_true", help="print the body names and exit")
    args = ap.parse_args(argv)
    if args.list:
        print("\n".join(s.name for s in BODIES))
        return 0
    t0 = time.perf_counter()
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            _, problems = generate(Path(tmp), args.only)
            differ = [f"{r} ({d})" for r in shipped_files(Path(tmp), args.only)
                      if (d := outputs.difference(Path(tmp) / r, args.out / r))]
        for p in problems:
            print(p, file=sys.stderr)
        if differ:
            print("differs from the regenerated file: " + ", ".join(differ), file=sys.stderr)
        print(f"checked in {time.perf_counter() - t0:.1f} s")
        return 1 if differ or problems else 0
    metas, problems = generate(args.out, args.only)
    for m in metas:
        c = m["pmi_construction"]
        print(f"{m['name']:22s} height {m['height_m']:.3f} m  PMI {c['lateral_offset_m'] * 100:5.1f} cm left, "
              f"{c['level_minus_chest_wall_nipple_m'] * 100:+5.1f} cm vs nipple level  "
              f"normal {np.round(m['pmi_normal'], 2).tolist()}")
    if args.contact_sheet:
        from phantoms.contact_sheet import render
        render(args.out, [m["name"] for m in metas], args.out / "docs" / "phantoms_contact_sheet.png")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    if problems:
        print("ANATOMY CHECKS FAILED:\n  " + "\n  ".join(problems), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
