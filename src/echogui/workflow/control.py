"""How a step reports and how it is stopped: the same for a GUI worker and the command line."""

from __future__ import annotations

import time
from typing import Callable, Protocol

Progress = Callable[[str, float], None]  # (stage in words, fraction of the step done 0..1)


class StopToken(Protocol):
    """Set by STOP or Cancel; a step looks at it between its pieces. A `threading.Event`, or a
    `multiprocessing` one for a step in a child process."""

    def is_set(self) -> bool: ...


class Stopped(Exception):
    """The step stopped because it was asked to (STOP, Cancel): not an error."""


def no_progress(stage: str, fraction: float) -> None:
    """The default `progress`: report nothing."""


class Throttled:
    """`progress` passed on at most every `min_interval_s`, but a stage change and the
    completion always: algorithms may report thousands of times a second, a display needs ~20."""

    def __init__(self, progress: Progress, min_interval_s: float = 0.05):
        self._progress, self._interval = progress, min_interval_s
        self._last_emit = 0.0
        self._last_stage: str | None = None

    def __call__(self, stage: str, fraction: float) -> None:
        now = time.monotonic()
        if stage != self._last_stage or fraction >= 1.0 or now - self._last_emit >= self._interval:
            self._last_emit, self._last_stage = now, stage
            self._progress(str(stage), float(fraction))


def raise_if_stopped(stop: StopToken | None) -> None:
    if stop is not None and stop.is_set():
        raise Stopped()
