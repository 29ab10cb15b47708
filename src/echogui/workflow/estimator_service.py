"""A warm estimator: one process started when the app (or `echogui exam`) starts, which loads
the templates, atlases and shape-model members once (`workflow.estimator_worker`), so an
Estimate costs only its computation. Requests and results travel as JSON + npz frames over
its stdin/stdout (`workflow.estimator_wire`: nothing is unpickled). Like
`workflow.child_process`, it keeps Open3D's GIL-holding calls out of the app's process.

A request waits for the warm-up if that is still running. STOP or Cancel tells the worker,
which ends between stages; one that has not answered `grace_s` later is killed and a fresh
worker started for the next request. A worker that died is restarted the same way (the
request that saw it die fails with ChildFailed)."""

from __future__ import annotations

import collections
import logging
import os
import queue
import subprocess
import sys
import threading
import time

import numpy as np

from echogui.core.estimate import EstimateResult
from echogui.workflow import estimator_wire as wire
from echogui.workflow.child_process import ChildFailed
from echogui.workflow.control import Progress, StopToken, Stopped, no_progress

log = logging.getLogger(__name__)


class EstimatorService:
    def __init__(self, grace_s: float = 3.0):
        self.grace_s = grace_s
        self._proc: subprocess.Popen | None = None
        self._frames: queue.Queue | None = None
        self._stderr: collections.deque = collections.deque(maxlen=30)
        self._lock = threading.Lock()  # one request at a time
        self._write = threading.Lock()  # one frame at a time on the worker's stdin
        self._prepare: threading.Thread | None = None  # the last prepare frame's writer
        self.ready_info: dict | None = None
        self.started_at: float | None = None

    # --- the process ---------------------------------------------------------------
    def start(self) -> "EstimatorService":
        """Start the worker (returns at once; it warms up in the background)."""
        if self._proc is not None and self._proc.poll() is None:
            return self
        self.ready_info = None
        self.started_at = time.monotonic()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._proc = subprocess.Popen([sys.executable, "-m", "echogui.workflow.estimator_worker"],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      env=env, start_new_session=True)
        frames: queue.Queue = queue.Queue()
        self._frames = frames
        threading.Thread(target=self._read, args=(self._proc, frames), name="estimator-frames", daemon=True).start()
        threading.Thread(target=self._drain_stderr, args=(self._proc,), name="estimator-stderr", daemon=True).start()
        return self

    @staticmethod
    def _read(proc, frames: queue.Queue) -> None:
        try:
            while True:
                frames.put(wire.read_frame(proc.stdout))
        except (EOFError, wire.WireError, OSError, ValueError) as exc:
            frames.put(({"eof": True, "why": str(exc)}, {}))

    def _drain_stderr(self, proc) -> None:
        for line in iter(proc.stderr.readline, b""):
            self._stderr.append(line.decode(errors="replace").rstrip())

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def close(self, timeout_s: float = 3.0) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            proc.stdin.close()  # the worker ends at the end of its input
        except OSError:
            pass
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)

    def _restart(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
        self.start()

    def _next(self, timeout_s: float):
        try:
            return self._frames.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def _ready_queued(self) -> bool:
        """The warm-up's ready frame has arrived and waits, unread, at the head of the queue."""
        with self._frames.mutex:
            return bool(self._frames.queue) and bool(self._frames.queue[0][0].get("ready"))

    def _died(self) -> ChildFailed:
        tail = [ln for ln in self._stderr if ln.strip()][-1:]
        code = None if self._proc is None else self._proc.poll()
        return ChildFailed(f"the estimator process ended unexpectedly (exit code {code})"
                           + (f": {tail[0]}" if tail else ""))

    # --- a request -------------------------------------------------------------------
    def estimate(self, points: np.ndarray, choices: dict, *, progress: Progress = no_progress,
                 stop: StopToken | None = None) -> EstimateResult:
        """core.estimate on `points` with `workflow.estimate.estimate_params(**choices)` in the
        warm worker. Raises Stopped, ChildFailed (its one-line message), or InputError-like
        failures as ChildFailed."""
        with self._lock:
            if not self.alive:
                self._restart()
            pts = np.ascontiguousarray(points, dtype=float)
            if self._prepare is not None:  # its scan goes first (its frame blocks only as this one would)
                self._prepare.join()
            try:
                with self._write:
                    wire.write_frame(self._proc.stdin, {"estimate": dict(choices)}, {"points": pts})
            except (BrokenPipeError, OSError):
                self._restart()
                raise self._died() from None
            if self.ready_info is None and not self._ready_queued():
                progress("waiting for the estimator to load", 0.0)
            stop_sent = None
            while True:
                if stop is not None and stop.is_set() and stop_sent is None:
                    stop_sent = time.monotonic()
                    try:
                        with self._write:
                            wire.write_frame(self._proc.stdin, {"cancel": True})
                    except OSError:
                        pass
                if stop_sent is not None and time.monotonic() - stop_sent > self.grace_s:
                    self._restart()  # it does not look at the flag mid-stage: a fresh one
                    raise Stopped()
                got = self._next(0.1)
                if got is None:
                    continue
                header, arrays = got
                if header.get("eof"):
                    err = self._died()
                    self._restart()
                    raise err
                if header.get("ready"):
                    self.ready_info = header
                    log.info("estimator warm after %.1f s", header.get("warmup_s", float("nan")))
                elif "progress" in header:
                    stage, fraction = header["progress"]
                    progress(str(stage), float(fraction))
                elif header.get("stopped"):
                    raise Stopped()
                elif "error" in header:
                    log.error("estimator failed:\n%s", header.get("traceback", ""))
                    if header.get("warmup"):
                        self._restart()
                    raise ChildFailed(str(header["error"]))
                elif "result" in header:
                    result = wire.decode(header["result"], arrays)
                    result.timings["warm_compute_s"] = float(header.get("compute_s", float("nan")))
                    return result

    def prepare(self, points: np.ndarray, choices: dict) -> bool:
        """Send a scan ahead of its estimate: the worker preprocesses it now (the estimate of the
        same points and choices then costs only the rest). Returns at once (the frame is
        written by a thread of its own: a worker still loading reads it later); False when
        there is no worker to send it to. Nothing is answered; a failure costs only the time."""
        proc = self._proc
        if proc is None or proc.poll() is not None:
            return False
        pts = np.ascontiguousarray(points, dtype=float)

        def send():
            try:
                with self._write:
                    wire.write_frame(proc.stdin, {"prepare": dict(choices)}, {"points": pts})
            except (OSError, ValueError):  # the worker went away: the estimate will say so
                pass

        self._prepare = threading.Thread(target=send, name="estimator-prepare", daemon=True)
        self._prepare.start()
        return True

    def wait_ready(self, timeout_s: float = 60.0) -> bool:
        """Block until the warm-up is done (benchmarks, tests); False on timeout or death."""
        with self._lock:
            deadline = time.monotonic() + timeout_s
            while self.ready_info is None:
                if not self.alive or time.monotonic() > deadline:
                    return False
                got = self._next(0.1)
                if got is not None and got[0].get("ready"):
                    self.ready_info = got[0]
                elif got is not None and (got[0].get("eof") or got[0].get("error")):
                    return False
            return True


def estimate_with(service: EstimatorService, points, choices: dict, *, progress: Progress = no_progress,
                  stop: StopToken | None = None) -> EstimateResult:
    """A workflow step (fn(..., progress, stop)) over the service."""
    return service.estimate(points, choices, progress=progress, stop=stop)
