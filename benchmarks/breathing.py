"""Breathing in the ray caster: the first-order range correction against re-casting the
displaced mesh, and what each costs (devices/sim/breathing.py).

A patient (tune-02, lying still at the bed marks, 10 mm peak-to-peak breathing) is cast at the
top of a breath (rise +5 mm where the weight is 1) by 20,000 rays from 35 cm above the PMI
fanning over the chest (+-25 cm across, +-20 cm along): once on the static mesh with the
correction, once on the displaced mesh re-built for that instant. Then the cost of a 90,000-ray
cast with and without the correction, and of re-building the body's ray-casting scene
(BVH) once, which a re-cast approach would pay every few tens of ms of a capture.

Figures (2026-12-20, shared 2-core machine under load, CPU time):
  body hits compared 13,853: |difference| median 0.000 mm, p95 0.21 mm, p99 1.06 mm; 98 rays
  (0.7 %) beyond 2 mm, at grazing incidence (median cos 0.28) or where the raised surface
  hides another part; the uncorrected static mesh is 4.9 mm off (median).
  cast of 90,000 rays: 25-34 ms without, 35-53 ms with the correction (two runs); re-building
  the body's BVH 12-14 ms each (a 2 x 9 s capture re-built every 50 ms: ~360 re-builds,
  4-5 s, more than a whole capture costs now).

    .venv/bin/python benchmarks/breathing.py
"""

from __future__ import annotations

import time

import numpy as np

from echogui.core.geometry import invert_T, transform_points
from echogui.devices.sim.breathing import Breathing
from echogui.devices.sim.patient import PatientSpec, realize
from echogui.devices.sim.scene import build_scene


def main() -> int:
    spec = PatientSpec(body="tune-02", breathing=Breathing(amplitude_m=0.010, rate_bpm=15, phase_rad=np.pi / 2))
    p = realize(spec)
    scene = build_scene((p.vertices, p.faces), patient_T_B=p.T_B_P, with_room=False)
    scene.motion = p.motion(scene.index("body"))
    t = 0.0   # phase pi/2: the top of the breath
    displaced_P = transform_points(invert_T(p.T_B_P), scene.motion.displaced(transform_points(p.T_B_P, p.vertices), t))
    ref = build_scene((displaced_P, p.faces), patient_T_B=p.T_B_P, with_room=False)
    rng = np.random.default_rng(0)
    n = 20000
    o = np.broadcast_to(p.pmi_B + [0.0, 0.0, 0.35], (n, 3))
    tgt = np.column_stack([p.pmi_B[0] + rng.uniform(-0.25, 0.25, n), p.pmi_B[1] + rng.uniform(-0.2, 0.2, n),
                           np.full(n, p.pmi_B[2] - 0.1)])
    d = tgt - o
    h1 = scene.cast(o, d, times_s=np.full(n, t))
    h0 = ref.cast(o, d)
    h_static = scene.cast(o, d)
    body = scene.index("body")
    both = (h1.geometry == body) & (h0.geometry == body)
    diff = np.abs(h1.distance_m - h0.distance_m)[both]
    big = both & (np.abs(h1.distance_m - h0.distance_m) > 0.002)
    print(f"body hits {both.sum()}: |corrected - re-cast| median {np.median(diff) * 1e3:.3f} mm, "
          f"p95 {np.percentile(diff, 95) * 1e3:.2f} mm, p99 {np.percentile(diff, 99) * 1e3:.2f} mm, "
          f"{big.sum()} beyond 2 mm (median cos incidence {np.median(h0.cos_incidence[big]) if big.any() else np.nan:.2f})")
    print(f"uncorrected static mesh vs re-cast: median "
          f"{np.median(np.abs(h_static.distance_m - h0.distance_m)[both]) * 1e3:.2f} mm")
    m = 90000
    o9 = np.broadcast_to(o[0], (m, 3))
    d9 = np.tile(d, (m // n + 1, 1))[:m]
    scene.cast(o9, d9)
    c0 = time.process_time()
    for _ in range(5):
        scene.cast(o9, d9, times_s=np.zeros(m))
    c1 = time.process_time()
    for _ in range(5):
        scene.cast(o9, d9)
    c2 = time.process_time()
    print(f"cast of {m} rays: {(c2 - c1) / 5 * 1e3:.0f} ms without, {(c1 - c0) / 5 * 1e3:.0f} ms with the correction")
    import open3d as o3d

    v32 = displaced_P.astype(np.float32)
    f32 = p.faces.astype(np.uint32)
    rays = o3d.core.Tensor(np.hstack([o9[:100], d9[:100]]).astype(np.float32))
    c0 = time.process_time()
    for _ in range(20):
        s = o3d.t.geometry.RaycastingScene()
        s.add_triangles(o3d.core.Tensor(v32), o3d.core.Tensor(f32))
        s.cast_rays(rays)      # the BVH is built at the first cast
    print(f"re-building the body's scene: {(time.process_time() - c0) / 20 * 1e3:.1f} ms each")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
