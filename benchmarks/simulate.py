"""How long an offline simulated capture takes to generate.

    .venv/bin/python benchmarks/simulate.py [--phantom male_stocky] [--repeats 5]
    .venv/bin/python benchmarks/simulate.py --population-trials 40   # widened trials of 'tune'

Target: one sweep capture (two sweeps, about 25,000 LiDAR samples over the full revolution)
generated in <= 2 s, excluding the one-off Open3D import. Prints, per configuration, the
median wall time of `simulate_sweeps` (phantom load, scene build, trajectory, ray casting,
noise model, ground-truth surface) and of writing the files, plus the same for a
calibration capture (20 poses x 5 revolutions). Open3D's ray caster uses every core.
With --population-trials N: the first N widened trials of the tune family (subjects 0.., 8
trials each; devices/sim/trials.py): the time to draw and realise the patient (posture
search, PMI, bedding) and to simulate its operator-aimed capture (20-60 mm/s, breathing),
wall and CPU, median and worst; the widened target is <= 2 s for the two together.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--phantom", default="male_stocky")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--population-trials", type=int, default=0)
    a = ap.parse_args()
    if a.population_trials:
        return population(a.population_trials)

    t = time.perf_counter()
    import open3d  # noqa: F401  one-off cost, reported apart

    from echogui.devices.sim import capture as cap
    print(f"import open3d + echogui.devices.sim: {time.perf_counter() - t:.2f} s (once per process)")
    print(f"cores: {os.cpu_count()}")

    base = cap.SimOptions(phantom=a.phantom, seed=0)
    configs = [
        # a fast sweep pair: ~2.4 s per sweep -> about 25,000 samples in all
        ("sweeps, 0.25 m/s (target config)", "sweeps", replace(base, speed_m_s=0.25, sweep_acc_m_s2=0.5)),
        ("sweeps, 0.05 m/s (default)", "sweeps", base),
        ("calibration, 20 poses x 5 rev", "calibration", base),
    ]
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "c.npz"
        for label, kind, opts in configs:
            fn = cap.simulate_sweeps if kind == "sweeps" else cap.simulate_calibration
            fn(opts)  # warm-up: first ray cast builds the BVH caches, first phantom read
            gen, wr = [], []
            n = 0
            for _ in range(a.repeats):
                t = time.perf_counter()
                arrays, truth = fn(opts)
                gen.append(time.perf_counter() - t)
                t = time.perf_counter()
                cap.write_capture(out, arrays, truth)
                wr.append(time.perf_counter() - t)
                n = len(arrays["angle_deg"])
            g = statistics.median(gen)
            verdict = ""
            if kind == "sweeps" and "target" in label:
                verdict = "  OK (<= 2 s)" if g <= 2.0 else "  SLOW (> 2 s)"
            print(f"{label:36s} {n:7d} samples  generate {g:.3f} s  write {statistics.median(wr):.3f} s"
                  f"  ({n / g / 1000:.0f} k samples/s){verdict}")


def population(n: int) -> None:
    from echogui.devices.sim.capture import simulate_sweeps
    from echogui.devices.sim.trials import draw_trial

    simulate_sweeps(draw_trial("tune", 0, 0).sim_options())   # warm-up: imports, first reads
    rows = []
    for i in range(n):
        c0, w0 = time.process_time(), time.perf_counter()
        tr = draw_trial("tune", i // 8, i % 8)
        c1, w1 = time.process_time(), time.perf_counter()
        arrays, _ = simulate_sweeps(tr.sim_options())
        rows.append((w1 - w0, c1 - c0, time.perf_counter() - w1, time.process_time() - c1,
                     len(arrays["angle_deg"]), tr.attempts))
    for k, label in ((0, "draw + realise, wall"), (1, "draw + realise, CPU"), (2, "simulate, wall"),
                     (3, "simulate, CPU")):
        x = [r[k] for r in rows]
        print(f"{label:22s} median {statistics.median(x):.2f} s  worst {max(x):.2f} s")
    tot = [r[0] + r[2] for r in rows]
    print(f"{'together, wall':22s} median {statistics.median(tot):.2f} s  worst {max(tot):.2f} s  "
          f"({sum(t > 2.0 for t in tot)} of {n} over 2 s); samples median {statistics.median(r[4] for r in rows):.0f}, "
          f"draws needing a re-draw {sum(r[5] > 1 for r in rows)}")


if __name__ == "__main__":
    main()
