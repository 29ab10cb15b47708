"""The fault campaign: what the app does with broken streams, broken sessions, hostile motion
requests and a live world that fails under it. Prints counts per part and a table of targets;
exit status 0 only when every target holds.

    .venv/bin/python benchmarks/faults.py            # the full campaign
    .venv/bin/python benchmarks/faults.py --quick    # a tenth of each count (< 3 min on 2 cores)
    .venv/bin/python benchmarks/faults.py --parts c1,motions
    .venv/bin/python benchmarks/faults.py --live-budget-s 3600   # as many live rounds as fit

Parts (benchmarks/fault_campaign/, one module each; their docstrings say what is counted):
- c1: 10⁶ random bytes, and real frames with 0.1 / 1 / 10 % of bytes flipped, inserted or
  deleted, fed to both C1 decoders in random chunks: exceptions, hangs, memory growth, wrong
  samples emitted;
- sessions: 1,000 mutations of a real session through `echogui session open|export|reprocess`
  and the GUI's open: clean refusals, tracebacks, silent wrong results, writes outside the
  folder, damage to the original;
- motions: 10⁴ random targets and paths through the safety gate (hypothesis): approvals
  outside the envelope, exceptions other than a refusal;
- live: 100 each of LiDAR unplug, protective stop, robot disconnect and controller restart at
  random moments of a calibration, the sweeps and the move to the pre-contact pose.
Each part runs in a process of its own (a crash is counted, not fatal to the campaign); the
live part runs beside the others, on two simulated worlds at once in the full campaign.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

FULL = {"c1": 1.0, "sessions": 1000, "motions": 10_000, "live": 100}
PARTS = tuple(FULL)


def run_part(name: str, n, seed: int, host: str, deadline: float | None = None) -> dict:
    if name == "c1":
        from fault_campaign import c1
        return c1.run(float(n), seed)
    if name == "sessions":
        from fault_campaign import sessions
        return sessions.run(int(n), seed, Path(__file__), log=lambda m: print(m, file=sys.stderr))
    if name == "motions":
        from fault_campaign import motions
        return motions.run(int(n), seed)
    from fault_campaign import live
    return live.run(int(n), seed, host, log=lambda m: print(m, file=sys.stderr), deadline=deadline)


def _report(name: str, res: dict) -> list[str]:
    from fault_campaign import c1, live, motions, sessions
    return {"c1": c1, "sessions": sessions, "motions": motions, "live": live}[name].report(res)


def _spawn(name: str, n, seed: int, host: str, out: Path, deadline: float | None = None) -> subprocess.Popen:
    n = n if name == "c1" else int(n)
    extra = [] if deadline is None else ["--deadline", repr(deadline)]
    return subprocess.Popen([sys.executable, str(Path(__file__)), "--part", name, "--n", str(n), "--seed", str(seed),
                             "--host", host, "--json", str(out)] + extra, stderr=subprocess.PIPE, text=True)


def _merge_live(results: list[dict]) -> dict:
    from fault_campaign import live
    rows = []
    for r in results:
        rows += r["rows"]
    return live.summarise(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a tenth of each count")
    ap.add_argument("--parts", default=",".join(PARTS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--host", default="127.0.61.2", help="loopback address of the first live world")
    ap.add_argument("--live-budget-s", type=float, help="start no round of the four live faults that would end "
                    "after this many seconds from the start (the report counts the trials that ran)")
    ap.add_argument("--deadline", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--part", help=argparse.SUPPRESS)
    ap.add_argument("--n", help=argparse.SUPPRESS)
    ap.add_argument("--json", help=argparse.SUPPRESS)
    ap.add_argument("--sessions-worker", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.sessions_worker:
        from fault_campaign import sessions
        return sessions.worker(Path(a.sessions_worker), a.seed)
    if a.part:
        res = run_part(a.part, float(a.n) if a.part == "c1" else int(a.n), a.seed, a.host, a.deadline)
        Path(a.json).write_text(json.dumps(res, default=lambda o: o.item() if hasattr(o, "item") else str(o)))
        return 0

    parts = [p for p in a.parts.split(",") if p]
    counts = {p: (FULL[p] / 10 if a.quick else FULL[p]) for p in parts}
    t0 = time.perf_counter()
    deadline = None if a.live_budget_s is None else time.time() + a.live_budget_s
    tmp = Path(tempfile.mkdtemp(prefix="echogui-faults-"))
    host_base = a.host.rsplit(".", 1)[0]
    jobs = []  # (part, out path, process)
    if "live" in parts:  # beside the others: it mostly waits for the arm
        n_live = int(counts["live"])
        halves = [n_live - n_live // 2, n_live // 2] if n_live > 1 else [n_live]
        for k, n in enumerate(h for h in halves if h):
            out = tmp / f"live{k}.json"
            jobs.append(("live", out, _spawn("live", n, a.seed + 1000 * k, f"{host_base}.{2 + k}", out, deadline)))
    results, crashed = {}, {}
    for p in parts:
        if p == "live":
            continue
        out = tmp / f"{p}.json"
        proc = _spawn(p, counts[p], a.seed, a.host, out)
        _, err = proc.communicate()
        print(f"[{p}: {time.perf_counter() - t0:.0f} s]", flush=True)
        if proc.returncode != 0 or not out.exists():
            crashed[p] = f"exit {proc.returncode}: {err.strip().splitlines()[-1] if err.strip() else ''}"
        else:
            results[p] = json.loads(out.read_text())
    live_parts = []
    for p, out, proc in jobs:
        _, err = proc.communicate()
        if proc.returncode != 0 or not out.exists():
            crashed["live"] = f"exit {proc.returncode}: {err.strip().splitlines()[-1] if err.strip() else ''}"
        else:
            live_parts.append(json.loads(out.read_text()))
    if live_parts and "live" not in crashed:
        results["live"] = _merge_live(live_parts)
    elapsed = time.perf_counter() - t0

    print(f"fault campaign{' (quick)' if a.quick else ''}, seed {a.seed}: {elapsed:.0f} s wall")
    for p in parts:
        print(f"\n== {p} ==")
        if p in crashed:
            print(f"  the part itself failed: {crashed[p]}")
            continue
        print("\n".join(_report(p, results[p])))
        if p == "live" and a.live_budget_s is not None:
            ran = min(t["trials"] for t in results[p]["table"].values())
            print(f"  the time budget (--live-budget-s {a.live_budget_s:g}) let {ran} of {int(counts[p])} trials "
                  "per fault run")
    print("\n== targets ==")
    ok_all = not crashed
    for p in parts:
        if p in crashed:
            print(f"  {'part ' + p + ' crashed':58s} {'-':>10s}  target ran         FAIL")
            continue
        for name, (value, limit) in results[p]["targets"].items():
            ok = value <= limit
            ok_all &= ok
            print(f"  {name:58s} {value!s:>10s}  target <= {limit!s:8s} {'ok' if ok else 'FAIL'}")
    print(f"\n{'every target holds' if ok_all else 'SOME TARGETS FAIL'}")
    return 0 if ok_all else 1


if __name__ == "__main__":
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    sys.exit(main())
