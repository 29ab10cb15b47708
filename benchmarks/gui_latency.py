"""Event-loop latency of the operator app while points stream at 10 Hz and an estimate runs.

    python benchmarks/gui_latency.py [--seconds 30] [--points-per-scan 1500] [--json OUT.json]
                                     [--no-stream] [--no-estimate] [--profile OUT.prof]

Re-runs itself under xvfb-run when there is no X display. What it does, in the real window:
  * a worker (TaskRunner) hands blocks of points to the Sweeps page 10 times a second, the
    same path live sweep points take (TaskRunner.data -> SweepsPage._on_points -> viewport);
  * the Estimate page runs core.estimate on a simulated raw cloud (in a child process);
  * a 10 ms QTimer on the main thread measures how late it fires: that lateness is the
    event-loop latency the operator feels (the STOP button included).
Target: p99 <= 50 ms. Exit status 1 if the target is missed.

Diagnosis: `--profile` writes a cProfile of the main thread over the measured period (time in
`processEvents` itself is Qt's C++ work: painting, window composition); `worst_stalls` in the
output says when the five longest stalls happened, to set against `estimate_ended_at_s`.
The machine's load matters (timers fire late anyway on busy cores): `idle_baseline_p99_ms` is
the same probe with nothing running in the app, `loadavg_1min` the load when it ended.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_P99_MS = 50.0


# the one re-exec under a virtual screen (tools/screenshots.py), with the offline session
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from screenshots import app_settings, offline_session, reexec_under_xvfb, show_window  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=30.0, help="measure at most this long")
    p.add_argument("--points-per-scan", type=int, default=1500)
    p.add_argument("--json", help="write the numbers here")
    p.add_argument("--no-stream", action="store_true", help="diagnosis: no point stream")
    p.add_argument("--no-estimate", action="store_true", help="diagnosis: no estimate")
    p.add_argument("--profile", help="diagnosis: cProfile the main thread while measuring, stats to this file")
    args = p.parse_args(argv)
    reexec_under_xvfb()

    tmp = Path(tempfile.mkdtemp(prefix="echogui-bench-"))
    from PySide6.QtCore import QElapsedTimer, QTimer

    from echogui.gui.workers import TaskRunner

    app, settings = app_settings(tmp)
    w = show_window(settings)
    session = offline_session(tmp / "sessions")
    assert w.open_session(session.path)
    raw = w.controller.raw_points
    for _ in range(20):
        app.processEvents()

    # --- the latency probe ---------------------------------------------------------------
    lateness_ms: list[float] = []
    clock = QElapsedTimer()
    clock.start()
    last = [clock.nsecsElapsed()]
    period_ms = 10

    tick_at_s: list[float] = []

    def tick():
        now = clock.nsecsElapsed()
        lateness_ms.append(max(0.0, (now - last[0]) / 1e6 - period_ms))
        tick_at_s.append(now / 1e9)
        last[0] = now

    probe = QTimer()
    probe.setTimerType(probe.timerType().PreciseTimer)
    probe.setInterval(period_ms)
    probe.timeout.connect(tick)

    # --- 10 Hz point stream through the real live-points path -------------------------------
    sweeps_page = w.pages["sweeps"]
    stream = TaskRunner("bench-stream")
    stream.data.connect(sweeps_page._on_points)
    rng = np.random.default_rng(0)

    def produce(ctx):
        t0 = time.monotonic()
        k = 0
        while not ctx.cancelled and time.monotonic() - t0 < args.seconds:
            idx = rng.integers(0, len(raw), args.points_per_scan)
            ctx.data(raw[idx] + rng.normal(0, 0.002, (args.points_per_scan, 3)))
            k += 1
            time.sleep(max(0.0, t0 + 0.1 * k - time.monotonic()))
        return k

    # --- the estimate, in its worker ---------------------------------------------------------
    est = w.pages["estimate"]
    w.wizard.go_to("sweeps")  # the live view is what the operator watches
    estimate_ran = est.run_button.isEnabled() and not args.no_estimate
    # Baseline: the same probe with nothing else running in this app, so the machine's own
    # load (other jobs on the cores) can be told apart from what the app adds.
    probe.start()
    t_base = time.monotonic()
    while time.monotonic() - t_base < 3.0:
        app.processEvents()
        time.sleep(0.001)
    baseline = np.asarray(lateness_ms)
    lateness_ms.clear()
    tick_at_s.clear()
    last[0] = clock.nsecsElapsed()
    t0_clock_s = last[0] / 1e9
    t_start = time.monotonic()
    prof = None
    if args.profile:
        import cProfile

        prof = cProfile.Profile()
        prof.enable()
    if not args.no_stream:
        stream.start(produce)
    if estimate_ran:
        est.start()
    # Until the time is up, or both loads are over (but measure at least 3 s).
    estimate_end_s = None
    while time.monotonic() - t_start < args.seconds:
        app.processEvents()
        time.sleep(0.001)
        if estimate_end_s is None and estimate_ran and not est.busy:
            estimate_end_s = time.monotonic() - t_start
        if not est.busy and not stream.running and time.monotonic() - t_start > 3.0:
            break
    elapsed = time.monotonic() - t_start
    if prof is not None:
        prof.disable()
        prof.dump_stats(args.profile)
    estimate_done = w.controller.estimate_result is not None
    probe.stop()
    stream.cancel()
    stream.wait()
    renders = w.viewport.render_count
    last_render_s = w.viewport.last_render_s
    w.close()
    shutil.rmtree(tmp, ignore_errors=True)

    lat = np.asarray(lateness_ms)
    at = np.asarray(tick_at_s) - t0_clock_s
    worst = np.argsort(lat)[::-1][:5]
    res = {
        "seconds": round(elapsed, 2),
        "samples": int(lat.size),
        "p50_ms": round(float(np.percentile(lat, 50)), 2),
        "p95_ms": round(float(np.percentile(lat, 95)), 2),
        "p99_ms": round(float(np.percentile(lat, 99)), 2),
        "max_ms": round(float(lat.max()), 2),
        "live_points": int(sweeps_page.viewport.live_point_count),
        "points_per_scan": args.points_per_scan,
        "viewport_renders": int(renders),
        "estimate_ran": bool(estimate_ran),
        "estimate_finished": bool(estimate_done),
        "target_p99_ms": TARGET_P99_MS,
        "idle_baseline_p99_ms": round(float(np.percentile(baseline, 99)), 2) if baseline.size else None,
        # the machine's load matters: with other jobs on the cores, timers fire late anyway
        "loadavg_1min": os.getloadavg()[0],
        "cpus": os.cpu_count(),
        "last_render_ms": round(1000 * last_render_s, 1),
        # diagnosis: the five longest stalls, [seconds into the run (when the late tick fired), ms]
        "worst_stalls": [[round(float(at[i]), 2), round(float(lat[i]), 1)] for i in worst],
        "estimate_ended_at_s": None if estimate_end_s is None else round(estimate_end_s, 2),
    }
    res["pass"] = res["p99_ms"] <= TARGET_P99_MS
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0 if res["pass"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
