"""A step in a spawned child process, its progress relayed and its stop honoured.

open3d (pybind11) keeps the GIL for the whole of a call such as FGR or Poisson: in the app's
process one call froze the event loop for ~2 s (benchmarks/gui_latency.py) and starves the
robot's and the LiDAR's reader threads (a stale robot stream counts as a lost connection).
The estimate therefore runs in a child process, in the app and in `echogui exam` alike.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue as queue_mod
import time
import traceback
from typing import Callable

from echogui.workflow.control import Progress, StopToken, Stopped, Throttled, no_progress

log = logging.getLogger(__name__)


class ChildFailed(RuntimeError):
    """The step raised in the child (its message: the exception's first line) or the child died."""


def one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _child_main(fn, q, stop) -> None:
    try:
        # The computation yields the CPU to the GUI (and the robot/LiDAR threads) when cores
        # are scarce; it only runs slower, the operator's controls stay responsive.
        os.nice(5)
    except (AttributeError, OSError):
        pass
    try:
        result = fn(progress=Throttled(lambda stage, f: q.put(("progress", stage, f))), stop=stop)
    except Stopped:
        q.put(("stopped",))
    except BaseException as exc:  # everything goes back to the parent as one message
        q.put(("error", one_line(exc), traceback.format_exc()))
    else:
        q.put(("result", result))


def run_in_child(fn: Callable, *, progress: Progress = no_progress, stop: StopToken | None = None,
                 grace_s: float = 3.0):
    """`fn(progress=..., stop=...)` (picklable: a module-level function or a partial of one) in
    a spawned process; its progress is relayed here. When `stop` is set the child is told; one
    that has not ended `grace_s` later is terminated. Raises Stopped, or ChildFailed."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    child_stop = ctx.Event()
    proc = ctx.Process(target=_child_main, args=(fn, q, child_stop), daemon=True, name="echogui-step")
    proc.start()
    stop_sent_at = None
    try:
        while True:
            if stop is not None and stop.is_set() and stop_sent_at is None:
                child_stop.set()
                stop_sent_at = time.monotonic()
            if stop_sent_at is not None and time.monotonic() - stop_sent_at > grace_s:
                proc.terminate()  # the computation does not look at the flag: end it
                raise Stopped()
            try:
                msg = q.get(timeout=0.1)
            except queue_mod.Empty:
                if not proc.is_alive():
                    # a crash (segfault, killed) leaves no message behind
                    raise ChildFailed(f"the computation process ended unexpectedly (exit code {proc.exitcode})")
                continue
            if msg[0] == "progress":
                progress(msg[1], msg[2])
            elif msg[0] == "result":
                return msg[1]
            elif msg[0] == "stopped":
                raise Stopped()
            else:
                log.error("child step failed:\n%s", msg[2])
                raise ChildFailed(msg[1])
    finally:
        proc.join(timeout=2.0)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=2.0)
        q.close()
        q.join_thread()
