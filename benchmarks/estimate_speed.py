"""Wall time of `echogui estimate` on a ~25,000-point two-sweep cloud, start-up included.

    .venv/bin/python benchmarks/estimate_speed.py [--runs 7] [--method ours|multiatlas|paper|atlas] [--template auto]

Simulates one capture (male_muscular, echogui.devices.sim.capture), reconstructs it with the
true extrinsics, writes RAW.ply, then runs the real command line `echogui estimate` as a
fresh process `--runs` times and prints the median wall time and where it goes (interpreter
+ imports, reading, each preprocessing stage, registration, probe pose), from POSE.json's
`timings_s`. Target: median <= 2 s on 2 cores. Wall time depends on machine load (the load
average is printed beside it), so each run's CPU time (user + system of the child, from
getrusage) and each stage's process CPU time are printed too: on an idle machine wall ≈ CPU
less what runs on the second core, and CPU is what the code controls.

The default method ('ours', multi-atlas then the chest shape model) uses the second core twice: the atlas clouds are
built on a background thread while the scan is preprocessed (and read from a cache file,
core/atlas.py `cache_dir()`, after the first run), and the per-atlas fits run on two
threads. The first of the runs may therefore build the cache; the median is unaffected.

Figures (2026-12-16, with the shape model, 9 runs at load 1.5): median wall 1.60 s
(1.55-1.69), median CPU 2.23 s; start-up 0.43 s, preprocessing 0.54 s (Poisson 0.35),
registration 0.29 s (starts 0.12, refinement 0.06, shape model 0.08), probe pose 0.003 s;
`--method multiatlas` 1.52 s in the same minutes. With no atlas cache (built in the run)
1.82-2.10 s (the first run after an install or a phantom change). On this shared VM the same code measured 1.86-1.93 s median in other quarter
hours (multiatlas 1.61 s then): the load average does not show all of the host's load.
Earlier figures (multi-atlas only):

Figures (2026-12-16, 22,865 points, 2 cores shared with other jobs): at load 1.5-2.0,
median wall 1.83 s (1.60-2.21), median CPU 1.91 s; under load 3-5 the median rose to
2.3-3.1 s at the same CPU. Where it goes (wall, load 1.5): start-up 0.47 s (imports:
open3d ~0.5 s and scipy ~0.4 s of CPU), preprocessing 0.68 s (Poisson 0.45, bed 0.11),
registration 0.26 s (45 start ICPs on two threads 0.15, 5 refined atlases 0.10), probe
pose 0.003 s. Before (2.56 s median): the template fit alone took 1.0-1.15 s (~40 ICPs).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--method", default="ours")
    ap.add_argument("--template", default="auto")
    ap.add_argument("--phantom", default="male_muscular")
    args = ap.parse_args(argv)

    from echogui.core.io import write_cloud_ply
    from echogui.core.reconstruction import reconstruct
    from echogui.devices.sim.capture import SimOptions, simulate_sweeps

    tmp = Path(tempfile.mkdtemp(prefix="estimate_speed_"))
    arr, truth = simulate_sweeps(SimOptions(phantom=args.phantom, seed=1))
    raw = reconstruct(arr, np.asarray(truth["T_C_L"]))
    write_cloud_ply(tmp / "RAW.ply", raw.points)
    print(f"cloud: {len(raw.points)} points ({args.phantom}), cores: {os.cpu_count()}", file=sys.stderr)
    exe = [str(Path(sys.executable).with_name("echogui"))]
    if not Path(exe[0]).exists():
        exe = [sys.executable, "-m", "echogui"]
    def child_cpu():
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    t0, c0 = time.perf_counter(), child_cpu()
    subprocess.run([sys.executable, "-c", "import open3d, scipy.spatial, echogui.cli"], check=True)
    t_import, c_import = time.perf_counter() - t0, child_cpu() - c0
    walls, cpus, timings, poses = [], [], [], []
    load_before = os.getloadavg()[0]
    for k in range(args.runs):
        out = tmp / f"POSE{k}.json"
        t0, c0 = time.perf_counter(), child_cpu()
        rc = subprocess.run(exe + ["estimate", str(tmp / "RAW.ply"), "-o", str(out), "--method", args.method,
                                   "--template", args.template, "--quiet"]).returncode
        walls.append(time.perf_counter() - t0)
        cpus.append(child_cpu() - c0)
        pose = json.loads(out.read_text())
        poses.append(pose["probe_point_m"])
        timings.append(dict(pose["timings_s"], elapsed_s=pose["elapsed_s"]))
        print(f"  run {k + 1}: {walls[-1]:.2f} s wall, {cpus[-1]:.2f} s CPU (exit {rc}, converged "
              f"{pose['converged']})", file=sys.stderr)
    med, med_cpu = statistics.median(walls), statistics.median(cpus)
    same = all(p == poses[0] for p in poses)
    print(f"\nechogui estimate --method {args.method} --template {args.template}: median wall {med:.2f} s "
          f"(min {min(walls):.2f}, max {max(walls):.2f}), median CPU {med_cpu:.2f} s (user+sys) over "
          f"{args.runs} runs; load average {load_before:.1f} -> {os.getloadavg()[0]:.1f} on {os.cpu_count()} "
          f"cores; target <= 2 s; same pose every run: {same}")
    inside = statistics.median(t["elapsed_s"] for t in timings)
    print(f"  start-up (interpreter, imports, argument parsing): {med - inside:.2f} s wall "
          f"(a bare 'import open3d, scipy, echogui.cli' took {t_import:.2f} s wall, {c_import:.2f} s CPU)")
    print(f"  {'':32s} {'wall':>8s} {'CPU':>8s}")
    for k in timings[0]:
        if not k.endswith("_s") or k.endswith("_cpu_s") or k in ("total_s", "elapsed_s"):
            continue
        ck = k[:-2] + "_cpu_s"
        cpu = f"{statistics.median(t[ck] for t in timings):8.3f}" if ck in timings[0] else ""
        print(f"  {k:32s} {statistics.median(t[k] for t in timings):8.3f} {cpu}")
    if "process_cpu_s" in timings[0]:
        total_cpu = statistics.median(t["process_cpu_s"] for t in timings)
        in_cpu = statistics.median(t["total_cpu_s"] for t in timings)
        print(f"  {'inside the command (elapsed_s)':32s} {inside:8.3f} {in_cpu:8.3f}")
        print(f"  {'start-up + reading (CPU)':32s} {'':8s} {total_cpu - in_cpu:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
