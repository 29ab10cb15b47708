"""Workers on QThreads: the main thread never waits for a device or an algorithm.

`TaskRunner` runs one callable on its own QThread and reports progress/result/failure by
signals; `DeviceMonitor` polls LiDAR and robot status on a QThread at a few hertz.

Cross-thread signals land on `@Slot` methods of QObjects that live on the main thread
(pitfalls.md): lambdas would run on the emitting thread.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
import weakref
from functools import partial
from typing import Any, Callable
from PySide6.QtCore import QObject, QThread, QTimer, Signal, Slot

from echogui.devices.interfaces import Lidar, Robot
from echogui.workflow.child_process import ChildFailed, one_line, run_in_child
from echogui.workflow.control import Stopped, Throttled
from echogui.workflow.status import DeviceStatus, read_status

log = logging.getLogger(__name__)

# Every QThread this module starts, so teardown (and the test fixture) can find stragglers.
_THREADS: "weakref.WeakSet[QThread]" = weakref.WeakSet()


def running_threads() -> list[QThread]:
    out = []
    for t in list(_THREADS):
        try:
            if t.isRunning():
                out.append(t)
        except RuntimeError:  # C++ side already deleted
            pass
    return out


class TaskContext:
    """What a task function receives: progress reporting and a cancel flag."""

    def __init__(self, emit_progress: Callable[[str, float], None], cancel_event: threading.Event,
                 emit_data: Callable[[object], None] | None = None):
        self.progress = Throttled(emit_progress)  # (stage, fraction), to the GUI at ~20 Hz
        self._emit_data = emit_data
        self.cancel_event = cancel_event

    def data(self, obj: object) -> None:
        """Hand intermediate data (e.g. live points) to the GUI thread."""
        if self._emit_data is not None:
            self._emit_data(obj)

    @property
    def cancelled(self) -> bool:
        return self.cancel_event.is_set()

    def check(self) -> None:
        if self.cancel_event.is_set():
            raise Stopped()


class Step:
    """A workflow step as a task: `fn(*args, progress=ctx.progress, stop=..., **kwargs)`.

    `stop`: the token the step honours (default: the runner's cancel flag; motion steps get
    the controller's STOP event). `live_data`: the name of the step's callback argument that
    hands intermediate data to the GUI thread (ctx.data). `in_child`: run it in a child
    process (`workflow.child_process`; fn and args picklable)."""

    def __init__(self, fn: Callable, *args, stop: threading.Event | None = None, live_data: str | None = None,
                 in_child: bool = False, **kwargs):
        self.fn, self.args, self.kwargs = fn, args, kwargs
        self.stop, self.live_data, self.in_child = stop, live_data, in_child

    def __call__(self, ctx: TaskContext):
        kwargs = dict(self.kwargs)
        if self.live_data:
            kwargs[self.live_data] = ctx.data
        stop = ctx.cancel_event if self.stop is None else self.stop
        if self.in_child:
            return run_in_child(partial(self.fn, *self.args, **kwargs), progress=ctx.progress, stop=stop)
        return self.fn(*self.args, progress=ctx.progress, stop=stop, **kwargs)


class _TaskWorker(QObject):
    progress = Signal(str, float)
    data = Signal(object)
    finished = Signal(object)
    failed = Signal(str, str)  # message, traceback
    cancelled = Signal()

    def __init__(self, fn: Callable[[TaskContext], Any], cancel_event: threading.Event):
        super().__init__()
        self._fn = fn
        self._cancel = cancel_event

    @Slot()
    def run(self) -> None:
        ctx = TaskContext(self.progress.emit, self._cancel, self.data.emit)
        try:
            result = self._fn(ctx)
        except Stopped:
            self.cancelled.emit()
        except Exception as exc:  # reported to the operator as one message; traceback to the log
            self.failed.emit(_one_line(exc), traceback.format_exc())
        else:
            # a task that honours cancel by returning early still delivers what it had
            self.finished.emit(result)


def _one_line(exc: BaseException) -> str:
    # a child's failure already names the exception it raised there
    return str(exc) if isinstance(exc, ChildFailed) else one_line(exc)


class TaskRunner(QObject):
    """Runs `fn(ctx)` on a QThread. Lives on the main thread; re-emits the worker's signals.

    One runner runs one task at a time; `running` tells whether it is busy.
    """

    progress = Signal(str, float)
    data = Signal(object)
    finished = Signal(object)
    failed = Signal(str)
    cancelled = Signal()
    done = Signal()  # after any of finished / failed / cancelled

    def __init__(self, name: str, parent: QObject | None = None):
        super().__init__(parent)
        self.name = name
        self._thread: QThread | None = None
        self._worker: _TaskWorker | None = None
        self._cancel = threading.Event()

    @property
    def running(self) -> bool:
        return self._thread is not None

    @property
    def cancel_event(self) -> threading.Event:
        return self._cancel

    def start(self, fn: Callable[[TaskContext], Any]) -> bool:
        """Run `fn(ctx)` on a QThread (a workflow step: `Step(...)`)."""
        if self._thread is not None:
            return False
        self._cancel = threading.Event()
        thread = QThread()
        thread.setObjectName(f"task-{self.name}")
        worker = _TaskWorker(fn, self._cancel)
        worker.moveToThread(thread)
        thread.started.connect(worker.run)
        worker.progress.connect(self._on_progress)
        worker.data.connect(self._on_data)
        worker.finished.connect(self._on_finished)
        worker.failed.connect(self._on_failed)
        worker.cancelled.connect(self._on_cancelled)
        self._thread, self._worker = thread, worker
        _THREADS.add(thread)
        thread.start()
        return True

    def cancel(self) -> None:
        self._cancel.set()

    def wait(self, timeout_ms: int = 10000) -> bool:
        """Cancel and join (teardown only: this blocks the caller)."""
        if self._thread is None:
            return True
        self._cancel.set()
        t = self._thread
        ok = True
        # The worker's run() returns by itself once it sees the cancel flag; its final
        # signal is queued to us, so quitting the thread here is enough to join it.
        t.quit()
        ok = t.wait(timeout_ms)
        self._cleanup()
        return ok

    def _cleanup(self) -> None:
        t, w = self._thread, self._worker
        self._thread = self._worker = None
        if t is not None:
            t.quit()
            t.wait()
            t.deleteLater()
        if w is not None:
            w.deleteLater()

    @Slot(str, float)
    def _on_progress(self, stage: str, fraction: float) -> None:
        if self._thread is not None:
            self.progress.emit(stage, fraction)

    @Slot(object)
    def _on_data(self, obj: object) -> None:
        if self._thread is not None:
            self.data.emit(obj)

    @Slot(object)
    def _on_finished(self, result: object) -> None:
        self._cleanup()
        self.finished.emit(result)
        self.done.emit()

    @Slot(str, str)
    def _on_failed(self, message: str, tb: str) -> None:
        log.error("task %s failed: %s\n%s", self.name, message, tb)
        self._cleanup()
        self.failed.emit(message)
        self.done.emit()

    @Slot()
    def _on_cancelled(self) -> None:
        self._cleanup()
        self.cancelled.emit()
        self.done.emit()


# ---------------------------------------------------------------------------------------
# Device status
# ---------------------------------------------------------------------------------------


class _MonitorWorker(QObject):
    status = Signal(object)

    def __init__(self, lidar: Lidar, robot: Robot, period_ms: int):
        super().__init__()
        self._lidar, self._robot, self._period = lidar, robot, period_ms
        self._timer: QTimer | None = None

    @Slot()
    def start(self) -> None:
        # The timer is created here so it belongs to the worker's thread.
        self._timer = QTimer(self)
        self._timer.setInterval(self._period)
        self._timer.timeout.connect(self.poll)
        self._timer.start()
        self.poll()

    @Slot()
    def poll(self) -> None:
        self.status.emit(read_status(self._lidar, self._robot))

    @Slot()
    def shutdown(self) -> None:
        if self._timer is not None:
            self._timer.stop()
            self._timer.deleteLater()
            self._timer = None
        self.thread().quit()


class DeviceMonitor(QObject):
    """Polls LiDAR health/rate and robot mode/safety mode/TCP pose on its own QThread."""

    status = Signal(object)
    _shutdown = Signal()

    def __init__(self, lidar: Lidar, robot: Robot, period_ms: int = 200, parent: QObject | None = None):
        super().__init__(parent)
        self._thread = QThread()
        self._thread.setObjectName("device-monitor")
        self._worker = _MonitorWorker(lidar, robot, period_ms)
        self._worker.moveToThread(self._thread)
        self._thread.started.connect(self._worker.start)
        self._worker.status.connect(self._on_status)
        self._shutdown.connect(self._worker.shutdown)
        _THREADS.add(self._thread)
        self._thread.start()

    @Slot(object)
    def _on_status(self, status: DeviceStatus) -> None:
        self.status.emit(status)

    def stop(self, timeout_ms: int = 5000) -> None:
        if self._thread is None:
            return
        self._shutdown.emit()  # queued: the timer is stopped on its own thread
        if not self._thread.wait(timeout_ms):
            log.warning("device monitor did not stop in time")
        self._worker.deleteLater()
        self._thread.deleteLater()
        self._thread = None
