"""Robot state stream cost in the app process and pose-lookup speed.

    .venv/bin/python benchmarks/robot_stream.py [--seconds 10] [--host 127.0.9.9] [--configs ...]

Starts the simulated controller in a child process, then for each configuration runs a fresh
"app" process that connects URRobot (real ur_rtde for commands, in URRobot's command child
process) and measures (a) its CPU (time.process_time delta over the window, all threads, C++
ones included, plus the command child's from /proc) while the 500 Hz
state stream fills the history — target < 5 % of a core — and, separately, the CPU of our
state reader thread and its wake-ups per second; (b) samples received per second, and the
gaps in the controller timestamps (ticks the driver never saw: on the "rtde" stream every
package is decoded, so gaps there are ticks the simulator itself skipped under load);
(c) 10⁵ interpolated pose lookups from the history — target ≤ 20 ms; (d) what the savings
cost: a command round trip (getForwardKinematics) through RTDEControlInterface's
lagging state, the age of `state()` at random moments, and how long `wait_for_sample`
takes to deliver a sample taken after "now".

Configurations (comma-separated key=value; unset keys take URRobot's defaults):
stream=rtde|ur_rtde (URRobot state_stream), batch (state_batch: packages per reader
wake-up), freq (RTDEControlInterface frequency, Hz), slack_ms (its receive thread's timer
slack); `stream=only` is our RTDEStateStream alone, without ur_rtde. The defaults
compare the shipped configuration with the per-package reader and the 500 Hz / 2 ms
control client it replaced (issue #5: 4.4–9.6 % then).
"""

import argparse
import inspect
import json
import os
import subprocess
import sys
import time

import numpy as np

DEFAULT_CONFIGS = ["stream=rtde", "stream=rtde,freq=500,slack_ms=2", "stream=rtde,batch=1",
                   "stream=rtde,batch=1,freq=500,slack_ms=2", "stream=ur_rtde", "stream=only"]


def _parse(cfg: str) -> dict:
    from echogui.devices.robot.ur import URRobot
    p = inspect.signature(URRobot).parameters  # unset keys: the driver's own defaults
    d = {"stream": "rtde", "slack_ms": 1000.0 * p["control_timer_slack_s"].default,
         "freq": p["control_frequency_hz"].default, "batch": p["state_batch"].default}
    for part in filter(None, cfg.split(",")):
        k, v = part.split("=")
        d[k] = v if k == "stream" else float(v)
    return d


def _gaps(ts) -> int:
    """Controller ticks (2 ms) missing between consecutive received samples."""
    d = np.diff(np.asarray(ts))
    return int(np.sum(np.maximum(np.round(d / 0.002) - 1, 0)))


def _thread_cpu_s(tid) -> float:
    """CPU seconds of one thread of this process (Linux schedstat, ns precision); nan elsewhere."""
    try:
        with open(f"/proc/self/task/{tid}/schedstat") as f:
            return int(f.read().split()[0]) / 1e9
    except (OSError, ValueError, IndexError):
        return float("nan")


def _process_cpu_s(pid) -> float:
    """CPU seconds (user + system) of another process (Linux /proc); nan elsewhere."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def child(cfg: str, host: str, seconds: float) -> dict:
    c = _parse(cfg)
    if c["stream"] == "only":
        from echogui.devices.robot.rtde_stream import RTDEStateStream
        ts = []
        s = RTDEStateStream(host, on_samples=lambda b, t: ts.extend(b.column("timestamp").tolist()),
                            batch=int(c["batch"]))
        s.connect(5.0)
        time.sleep(0.5)
        tid = s._thread.native_id
        n0, c0, w0, r0, b0 = len(ts), time.process_time(), time.monotonic(), _thread_cpu_s(tid), s.blocks
        time.sleep(seconds)
        n1, c1, w1, r1, b1 = len(ts), time.process_time(), time.monotonic(), _thread_cpu_s(tid), s.blocks
        s.close()
        return {"cfg": cfg, "cpu_pct": 100 * (c1 - c0) / (w1 - w0), "reader_pct": 100 * (r1 - r0) / (w1 - w0),
                "wakes": (b1 - b0) / (w1 - w0), "rate": (n1 - n0) / (w1 - w0), "gaps": _gaps(ts[n0:n1]),
                "ticks": round((ts[n1 - 1] - ts[n0]) / 0.002) + 1}
    from echogui.devices.robot.ur import URRobot
    rob = URRobot(host, state_stream=c["stream"], control_timer_slack_s=c["slack_ms"] / 1000.0,
                  control_frequency_hz=c["freq"], state_batch=int(c["batch"]))
    rob.connect()
    time.sleep(0.5)
    tid = rob._stream._thread.native_id if rob._stream is not None else rob._poll_thread.native_id

    def blocks():
        return rob._stream.blocks if rob._stream is not None else float("nan")

    ctl = rob._control.pid  # ur_rtde's command clients run in a child process: its CPU is the app's too
    n0, c0, w0, r0, b0 = rob.samples_received, time.process_time(), time.monotonic(), _thread_cpu_s(tid), blocks()
    k0 = _process_cpu_s(ctl)
    time.sleep(seconds)
    n1, c1, w1, r1, b1 = rob.samples_received, time.process_time(), time.monotonic(), _thread_cpu_s(tid), blocks()
    k1 = _process_cpu_s(ctl)
    t, _ = rob.history.window(w0 - 0.01, w1)
    out = {"cfg": cfg, "cpu_pct": 100 * (c1 - c0 + k1 - k0) / (w1 - w0), "ctl_pct": 100 * (k1 - k0) / (w1 - w0),
           "reader_pct": 100 * (r1 - r0) / (w1 - w0),
           "wakes": (b1 - b0) / (w1 - w0), "rate": (n1 - n0) / (w1 - w0), "gaps": _gaps(t),
           "ticks": round((t[-1] - t[0]) / 0.002) + 1}
    # What the batching costs in freshness: the age of state() at random moments, and how
    # long a wait for a sample taken after "now" takes (the stream wakes per package then).
    rng = np.random.default_rng(1)
    ages, syncs = [], []
    for _ in range(40):
        time.sleep(rng.uniform(0.005, 0.05))
        now = time.monotonic()
        ages.append(now - rob.state().t_host)
    for _ in range(20):
        time.sleep(rng.uniform(0.005, 0.05))
        t0 = time.monotonic()
        rob.wait_for_sample(t0 + 0.002, 1.0)
        syncs.append(time.monotonic() - t0)
    out.update(age_ms=1e3 * float(np.median(ages)), age_max_ms=1e3 * float(np.max(ages)),
               sync_ms=1e3 * float(np.median(syncs)))
    t_first, t_last = rob.history.span()
    tq = np.sort(np.random.default_rng(0).uniform(t_first, t_last, 100_000))
    best = np.inf
    for _ in range(7):
        t0 = time.perf_counter()
        _T, valid = rob.history.poses_at(tq)
        best = min(best, time.perf_counter() - t0)
    # One command round trip through the register hand-shake (the cost of the timer slack).
    rt = []
    for _ in range(20):
        t0 = time.perf_counter()
        rob._call("getForwardKinematics")
        rt.append(time.perf_counter() - t0)
    rob.disconnect()
    out.update(lookup_ms=best * 1e3, history=len(rob.history), valid_pct=100 * valid.mean(),
               fk_ms=1e3 * float(np.median(rt)))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--host", default="127.0.9.9")
    ap.add_argument("--configs", nargs="*", default=DEFAULT_CONFIGS)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child, a.host, a.seconds)), flush=True)
        return
    from echogui.devices.sim.ur_controller import ControllerProcess
    rows = []
    with ControllerProcess(a.host):
        for cfg in a.configs:
            p = subprocess.run([sys.executable, __file__, "--child", cfg, "--host", a.host, "--seconds",
                                str(a.seconds)], capture_output=True, text=True, timeout=a.seconds + 60)
            if p.returncode:
                print(f"{cfg}: failed\n{p.stderr[-2000:]}")
                continue
            rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
    print(f"app-process CPU over {a.seconds:.0f} s with the simulated controller in another process "
          f"(target < 5 % of one core)")
    print(f"{'configuration':40s} {'CPU %':>6s} {'ctl %':>6s} {'reader':>6s} {'wakes/s':>7s} {'samples/s':>9s} "
          f"{'missed/ticks':>13s} {'lookup ms':>9s} {'FK rt ms':>8s} {'age ms':>11s} {'sync ms':>7s}")

    def col(r, key, w, fmt=".1f"):
        return f"{r[key]:{w}{fmt}}" if key in r else f"{'-':>{w}s}"

    for r in rows:
        age = f"{r['age_ms']:5.1f}/{r['age_max_ms']:<5.1f}" if "age_ms" in r else f"{'-':>11s}"
        print(f"{r['cfg']:40s} {r['cpu_pct']:6.2f} {col(r, 'ctl_pct', 6, '.2f')} {col(r, 'reader_pct', 6, '.2f')} {col(r, 'wakes', 7, '.0f')} "
              f"{r['rate']:9.0f} "
              f"{r['gaps']:6d}/{r['ticks']:<6d} {col(r, 'lookup_ms', 9)} {col(r, 'fk_ms', 8)} {age} "
              f"{col(r, 'sync_ms', 7)}")
    print("CPU: whole app process plus the ur_rtde command child; ctl: that child alone (ur_rtde's control "
          "receive thread, mostly); reader: our state thread alone; wakes/s: its reads (blocks of packages; ur_rtde fallback: -). missed: controller ticks absent "
          "from the history (the loaded simulator skips ticks; every package it sent is there). lookup: 100000 "
          "interpolated poses from the history (best of 7; target <= 20 ms). FK rt: median getForwardKinematics "
          "round trip. age: state() age, median/max of 40 random reads. sync: median wait_for_sample(now + 2 ms)")


if __name__ == "__main__":
    main()
