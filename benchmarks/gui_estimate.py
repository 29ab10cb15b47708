"""Estimate in the operator app, click to pose shown, with the warm estimator the app starts at launch.

    python benchmarks/gui_estimate.py [--runs 7] [--phantom male_thin] [--json OUT.json]

Re-runs itself under xvfb-run when there is no X display. The real window (MainWindow with an
EstimatorService started before it, as `echogui` starts it), a session from the offline
simulator (two sweeps over `--phantom` at the bedside speed, reconstructed with the true
extrinsics) opened in it; once the estimator is warm, the Estimate page's Run button is
clicked `--runs` times, each timed from the click to the pose shown (the page's result handled:
pose saved, the stages in the 3D view, the window's events processed). Prints each run, the
median and the worker's own compute time (core.estimate's total_s), and the load average.
Target (issue 14): median <= 1.0 s. Exit status 1 if missed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_S = 1.0


# the one re-exec under a virtual screen (tools/screenshots.py)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from screenshots import app_settings, reexec_under_xvfb, show_window  # noqa: E402


def simulated_session(parent: Path, phantom: str):
    from echogui.core import planning
    from echogui.core.reconstruction import reconstruct
    from echogui.core.session import Session
    from echogui.devices.sim.capture import SimOptions, simulate_sweeps

    s = Session.create(parent, name="gui-estimate")
    sweeps, truth = simulate_sweeps(SimOptions(phantom=phantom, speed_m_s=planning.BEDSIDE_SWEEP_SPEED_M_S))
    s.save_sweep_capture(sweeps, complete=True)
    s.save_raw_cloud(reconstruct(sweeps, np.asarray(truth["T_C_L"])))
    return s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=7)
    p.add_argument("--phantom", default="male_thin")
    p.add_argument("--json", help="write the numbers here")
    args = p.parse_args(argv)
    reexec_under_xvfb()

    from echogui.workflow.estimator_service import EstimatorService

    estimator = EstimatorService().start()  # as echogui's launch does: before Qt and the window
    tmp = Path(tempfile.mkdtemp(prefix="echogui-bench-"))
    app, settings = app_settings(tmp)
    session = simulated_session(tmp / "sessions", args.phantom)
    w = show_window(settings, estimator=estimator)
    assert w.open_session(session.path)
    c, est = w.controller, w.pages["estimate"]
    if not estimator.wait_ready(120.0):
        print("the estimator did not become ready", file=sys.stderr)
        return 1
    w.wizard.go_to("estimate")
    for _ in range(20):
        app.processEvents()
    times, compute = [], []
    for k in range(args.runs):
        before = c.estimate_result
        t_click = time.monotonic()
        est.run_button.click()
        deadline = t_click + 120.0
        while not (c.estimate_result is not None and c.estimate_result is not before and not est.busy):
            app.processEvents()
            time.sleep(0.001)
            if time.monotonic() > deadline:
                print(f"run {k + 1}: no pose after 120 s ({c.failures})", file=sys.stderr)
                return 1
        app.processEvents()
        dt = time.monotonic() - t_click
        times.append(dt)
        compute.append(float(c.estimate_result.timings.get("total_s", float("nan"))))
        print(f"run {k + 1}: click -> pose shown {dt:.2f} s (compute {compute[-1]:.2f} s, "
              f"converged {c.pose.get('converged')})", flush=True)
        for _ in range(10):
            app.processEvents()
    load = os.getloadavg()[0]
    med = statistics.median(times)
    out = {"runs": args.runs, "phantom": args.phantom, "click_to_pose_s": [round(t, 3) for t in times],
           "median_s": round(med, 3), "median_compute_s": round(statistics.median(compute), 3),
           "loadavg_1min": load, "target_s": TARGET_S, "ok": med <= TARGET_S}
    print(f"median click -> pose shown {med:.2f} s (min {min(times):.2f}, max {max(times):.2f}); worker compute "
          f"median {out['median_compute_s']:.2f} s; load {load:.2f}; target <= {TARGET_S} s: "
          f"{'met' if out['ok'] else 'MISSED'}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    w.close()
    estimator.close()
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
