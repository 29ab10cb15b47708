"""How a step reports and how it is stopped: the same for a GUI worker and the command line."""

from __future__ import annotations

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


def raise_if_stopped(stop: StopToken | None) -> None:
    if stop is not None and stop.is_set():
        raise Stopped()
