"""Estimate in the operator app, click to pose shown, with the warm estimator the app starts at launch.

    python benchmarks/gui_estimate.py [--runs 7] [--phantom male_thin] [--operator-s 2] [--json OUT.json]

Re-runs itself under xvfb-run when there is no X display. The real window (MainWindow with an
EstimatorService started before it, as `echogui` starts it); `--runs` new scans, each a
session from the offline simulator (two sweeps over `--phantom` at the bedside speed, seeds
0.., reconstructed with the true extrinsics). Each is opened in the window: the scan arrives,
and the Estimate page sends it to the warm estimator at once, which preprocesses it while the
operator goes to Estimate (`--operator-s` later: from the sweeps' end through the Marker step,
at least that); the Run button is then clicked and timed to the pose shown (the page's result
handled: pose saved, the stages in the 3D view, the window's events processed). Then as many
other scans with that off (`prepare_ahead` False: the click right after the scan arrives, all
of the computation after it). Prints each run, both medians, the worker's own compute time
(core.estimate's total_s) and the load average. Target (issue 14): median <= 1.0 s from the
click, the app's flow (prepared); exit status 1 if missed. The cold median is printed beside.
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


def simulated_session(parent: Path, phantom: str, seed: int = 0):
    from echogui.core import planning
    from echogui.core.reconstruction import reconstruct
    from echogui.core.session import Session
    from echogui.devices.sim.capture import SimOptions, simulate_sweeps

    s = Session.create(parent, name=f"gui-estimate-{seed}")
    sweeps, truth = simulate_sweeps(SimOptions(phantom=phantom, speed_m_s=planning.BEDSIDE_SWEEP_SPEED_M_S, seed=seed))
    s.save_sweep_capture(sweeps, complete=True)
    s.save_raw_cloud(reconstruct(sweeps, np.asarray(truth["T_C_L"])))
    return s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=7)
    p.add_argument("--phantom", default="male_thin")
    p.add_argument("--operator-s", type=float, default=2.0,
                   help="from the scan's arrival to the click (the operator's way to Estimate)")
    p.add_argument("--json", help="write the numbers here")
    args = p.parse_args(argv)
    reexec_under_xvfb()

    from echogui.workflow.estimator_service import EstimatorService

    estimator = EstimatorService().start()  # as echogui's launch does: before Qt and the window
    tmp = Path(tempfile.mkdtemp(prefix="echogui-bench-"))
    app, settings = app_settings(tmp)
    sessions = [simulated_session(tmp / f"sessions{k}", args.phantom, seed=k) for k in range(2 * args.runs)]
    w = show_window(settings, estimator=estimator)
    c, est = w.controller, w.pages["estimate"]
    if not estimator.wait_ready(120.0):
        print("the estimator did not become ready", file=sys.stderr)
        return 1

    def pump(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            app.processEvents()
            time.sleep(0.005)

    times = {"prepared": [], "cold": []}
    compute = {"prepared": [], "cold": []}
    for k, session in enumerate(sessions):
        mode = "prepared" if k < args.runs else "cold"
        est.prepare_ahead = mode == "prepared"
        assert w.open_session(session.path)  # the scan arrives
        w.wizard.go_to("estimate")
        pump(args.operator_s if mode == "prepared" else 0.1)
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
        times[mode].append(dt)
        tm = c.estimate_result.timings
        compute[mode].append(float(tm.get("total_s", float("nan"))))
        print(f"run {k + 1} ({mode}): click -> pose shown {dt:.2f} s (compute after the click "
              f"{compute[mode][-1]:.2f} s, preprocessed ahead {tm.get('preprocess_ahead_s', 0.0):.2f} s; "
              f"converged {c.pose.get('converged')})", flush=True)
        pump(0.2)
    load = os.getloadavg()[0]
    med = statistics.median(times["prepared"])
    out = {"runs": args.runs, "phantom": args.phantom, "operator_s": args.operator_s,
           "click_to_pose_s": {m: [round(t, 3) for t in v] for m, v in times.items()},
           "median_s": round(med, 3), "median_cold_s": round(statistics.median(times["cold"]), 3),
           "median_compute_s": {m: round(statistics.median(v), 3) for m, v in compute.items()},
           "loadavg_1min": load, "target_s": TARGET_S, "ok": med <= TARGET_S}
    print(f"median click -> pose shown {med:.2f} s with the scan prepared ahead (min {min(times['prepared']):.2f}, "
          f"max {max(times['prepared']):.2f}; compute after the click {out['median_compute_s']['prepared']:.2f} s); "
          f"cold {out['median_cold_s']:.2f} s (compute {out['median_compute_s']['cold']:.2f} s); load {load:.2f}; "
          f"target <= {TARGET_S} s: {'met' if out['ok'] else 'MISSED'}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    w.close()
    estimator.close()
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
