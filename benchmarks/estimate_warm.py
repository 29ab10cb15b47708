"""Estimate latency three ways on one simulated two-sweep cloud: the warm estimator the app keeps
(workflow.estimator_service), a fresh child process per estimate (the app's path before, still
its fallback), and the command line `echogui estimate` (a cold process: interpreter, imports,
templates, atlases).

    python benchmarks/estimate_warm.py [--runs 5] [--phantom male_thin]

Prints the median wall time of each and the warm worker's own compute time (core.estimate's
total_s), so the fixed cost the warm process saves is the difference of the first two; the
GUI adds its hand-over (decode, saving pose.json and the clean cloud, the 3D view) on top,
which benchmarks/gui_flow.py measures as "estimate_click_to_pose_s".

Figures: see the docstring of main() (experiment log).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    """Experiment log (2026-12-24, 2 cores shared with three other sessions' test suites):
      load 11-16, male_thin, 5 runs: see the issue-14 note; the figures move with the load.
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--phantom", default="male_thin")
    args = ap.parse_args(argv)

    from echogui.core.io import write_cloud_ply
    from echogui.core.reconstruction import reconstruct
    from echogui.devices.sim.capture import SimOptions, simulate_sweeps
    from echogui.workflow.child_process import run_in_child
    from echogui.workflow.estimate import estimate_params, run_estimate
    from echogui.workflow.estimator_service import EstimatorService

    arrays, truth = simulate_sweeps(SimOptions(phantom=args.phantom, seed=3))
    pts = np.asarray(reconstruct(arrays, np.asarray(truth["T_C_L"])).points)
    choices = {"exclude_subject": args.phantom}
    out: dict = {"points": int(len(pts)), "load_1min_start": round(os.getloadavg()[0], 2)}

    t0 = time.monotonic()
    service = EstimatorService().start()
    ok = service.wait_ready(120.0)
    out["warm_start_s"] = round(time.monotonic() - t0, 2)
    warm, compute = [], []
    try:
        if not ok:
            raise RuntimeError("the estimator did not warm up")
        for _ in range(args.runs):
            t = time.monotonic()
            r = service.estimate(pts, choices)
            warm.append(time.monotonic() - t)
            compute.append(float(r.timings["total_s"]))
    finally:
        service.close()
    child = []
    params = estimate_params(**choices)
    for _ in range(args.runs):
        t = time.monotonic()
        run_in_child(partial(run_estimate, pts, params))
        child.append(time.monotonic() - t)
    cli = []
    with tempfile.TemporaryDirectory() as d:
        raw = Path(d) / "raw.ply"
        write_cloud_ply(raw, pts)
        env = dict(os.environ)
        for _ in range(args.runs):
            t = time.monotonic()
            subprocess.run([sys.executable, "-m", "echogui", "estimate", str(raw), "-o", str(Path(d) / "pose.json"),
                            "--quiet"], check=True, env=env)
            cli.append(time.monotonic() - t)
    med = lambda v: round(statistics.median(v), 2)  # noqa: E731
    out.update({"warm_s": med(warm), "warm_compute_s": med(compute), "child_per_estimate_s": med(child),
                "cli_cold_s": med(cli), "fixed_cost_saved_s": round(statistics.median(child) - statistics.median(warm), 2),
                "load_1min_end": round(os.getloadavg()[0], 2)})
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
