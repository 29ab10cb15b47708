"""GUI main-thread stalls with the robot drawn and moving, and how often the drawn arm updates.

    python benchmarks/robot_view.py [--seconds 20] [--points-per-scan 1500] [--no-stream]
                                    [--arm-not-drawn] [--json OUT.json]

Re-runs itself under xvfb-run when there is no X display. The real window connects to the
simulated world (the real drivers); a worker then drives the arm back and forth by gated joint
moves (base and wrist joints, 0.6 rad/s, `SafetyEnvelope.approve_joint` -> `robot.execute`)
while points stream into the live view at 10 Hz as in a sweep (the Sweeps page's live-points
path, as benchmarks/gui_latency.py does). The arm reaches the view the way it does at the
bedside: the device monitor reads the robot's state at 20 Hz (`RobotPose`), the window hands
it to `Viewport.show_robot`, which moves the parts' actors by their user matrices at the next
frame. A 10 ms QTimer on the main thread measures how late it fires (the event-loop latency the
operator feels, STOP included).

Printed: main-thread lateness p50/p95/p99/max (target p99 <= 20 ms), the idle baseline
(the same probe before the arm moves), the arm's pose updates received per second, joint
states written into the scene per second and frames per second (target >= 10 Hz for the drawn
arm), the last frame's render time, the 1-minute load average. Exit status 1 if a target is
missed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

TARGET_P99_MS = 20.0
TARGET_ARM_HZ = 10.0


# the one re-exec under a virtual screen (tools/screenshots.py), with the offline session
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from screenshots import app_settings, offline_session, reexec_under_xvfb, show_window  # noqa: E402


def drive_arm(devices, stop: threading.Event, speed_rad_s: float = 0.6) -> int:
    """Gated joint moves back and forth around the start posture until `stop`; returns how many."""
    robot, envelope = devices.robot, devices.envelope
    q0 = np.asarray(robot.state().q, float)
    # the base turns away from the head-side plane (the start pose is 5 cm before it)
    offsets = [np.array([-0.4, 0.2, -0.2, 0, 0.3, 0.4]), np.array([-0.05, -0.1, 0.1, 0, -0.3, -0.4])]
    n = 0
    while not stop.is_set():
        q_from = np.asarray(robot.state().q, float)
        m = envelope.approve_joint(q_from, q0 + offsets[n % 2], speed_rad_s, 1.0)
        robot.execute(m)
        while robot.is_moving() and not stop.is_set():
            time.sleep(0.02)
        if stop.is_set():
            robot.stop()
        robot.wait(10.0)
        n += 1
    return n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0, help="measure this long with the arm moving")
    p.add_argument("--points-per-scan", type=int, default=1500)
    p.add_argument("--no-stream", action="store_true", help="diagnosis: the arm only, no live points")
    p.add_argument("--arm-not-drawn", action="store_true",
                   help="diagnosis (the control): the arm moves but the view does not draw it")
    p.add_argument("--json", help="write the numbers here")
    args = p.parse_args(argv)
    reexec_under_xvfb()

    tmp = Path(tempfile.mkdtemp(prefix="echogui-robot-view-"))
    from PySide6.QtCore import QElapsedTimer, QTimer

    from echogui.gui.workers import TaskRunner

    app, settings = app_settings(tmp)
    w = show_window(settings)
    raw = offline_session(tmp / "offline").load_raw_cloud().points
    c = w.controller

    def pump(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            app.processEvents()
            time.sleep(0.001)

    w.pages["connect"].connect_button.click()
    t_end = time.monotonic() + 120
    while not (c.connected or "connect" in c.failures) and time.monotonic() < t_end:
        pump(0.05)
    if not c.connected:
        print(json.dumps({"error": f"connect failed: {c.failures}"}))
        w.close()
        return 1
    pump(2.0)
    v = w.viewport
    if args.arm_not_drawn:
        v.clear_layer("robot")
        v.show_robot = lambda *a, **k: None
    # a view of the whole arm over the bed, as the operator has it while sweeping
    v.focus_on(np.array([[0.0, 0.0, 0.0], [0.3, 0.5, 0.5], [0.0, 0.6, -0.2]]), radius_m=0.5)

    lateness_ms: list[float] = []
    clock = QElapsedTimer()
    clock.start()
    last = [clock.nsecsElapsed()]
    period_ms = 10

    def tick():
        now = clock.nsecsElapsed()
        lateness_ms.append(max(0.0, (now - last[0]) / 1e6 - period_ms))
        last[0] = now

    probe = QTimer()
    probe.setTimerType(probe.timerType().PreciseTimer)
    probe.setInterval(period_ms)
    probe.timeout.connect(tick)
    poses = [0]
    c.robot_pose.connect(lambda _p: poses.__setitem__(0, poses[0] + 1))

    probe.start()
    pump(3.0)
    baseline = np.asarray(lateness_ms)
    lateness_ms.clear()

    stop = threading.Event()
    moves = [0]
    arm = threading.Thread(target=lambda: moves.__setitem__(0, drive_arm(c.devices, stop)), name="bench-arm")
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

    arm.start()
    pump(0.5)  # the first move under way
    poses[0] = 0
    updates0, frames0 = v.robot_updates, v.render_count
    last[0] = clock.nsecsElapsed()
    lateness_ms.clear()
    t0 = time.monotonic()
    if not args.no_stream:
        stream.start(produce)
    pump(args.seconds)
    elapsed = time.monotonic() - t0
    probe.stop()
    n_poses, n_updates, n_frames = poses[0], v.robot_updates - updates0, v.render_count - frames0
    stream.cancel()
    stream.wait()
    stop.set()
    arm.join(15)
    last_render_ms = 1000 * v.last_render_s
    w.close()
    shutil.rmtree(tmp, ignore_errors=True)

    lat = np.asarray(lateness_ms)
    res = {
        "seconds": round(elapsed, 2),
        "samples": int(lat.size),
        "p50_ms": round(float(np.percentile(lat, 50)), 2),
        "p95_ms": round(float(np.percentile(lat, 95)), 2),
        "p99_ms": round(float(np.percentile(lat, 99)), 2),
        "max_ms": round(float(lat.max()), 2),
        "idle_baseline_p99_ms": round(float(np.percentile(baseline, 99)), 2) if baseline.size else None,
        "arm_moves": int(moves[0]),
        "arm_pose_updates_hz": round(n_poses / elapsed, 1),
        "arm_scene_updates_hz": round(n_updates / elapsed, 1),
        "frames_hz": round(n_frames / elapsed, 1),
        "last_render_ms": round(last_render_ms, 1),
        "live_points": not args.no_stream,
        "arm_drawn": not args.arm_not_drawn,
        "points_per_scan": args.points_per_scan,
        "target_p99_ms": TARGET_P99_MS,
        "target_arm_hz": TARGET_ARM_HZ,
        "loadavg_1min": os.getloadavg()[0],
        "cpus": os.cpu_count(),
    }
    res["pass"] = bool(res["p99_ms"] <= TARGET_P99_MS and
                       (args.arm_not_drawn or res["arm_scene_updates_hz"] >= TARGET_ARM_HZ))
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0 if res["pass"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
