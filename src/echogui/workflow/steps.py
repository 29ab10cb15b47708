"""The examination's steps and when each may be taken, from the data so far (never from the
order they were clicked in): the wizard shows them, one per page.

Connect → Calibrate → Sweeps → Marker (optional, evaluation mode) → Estimate → Review & move.
"""

from __future__ import annotations

from enum import Enum

from echogui.workflow.examination import Examination
from echogui.workflow.settings import AppSettings


class StepState(str, Enum):
    LOCKED = "locked"
    READY = "ready"
    DONE = "done"
    FAILED = "failed"


STEPS = ("connect", "calibrate", "sweeps", "marker", "estimate", "review")
TITLES = {
    "connect": "Connect",
    "calibrate": "Calibrate",
    "sweeps": "Sweeps",
    "marker": "Marker",
    "estimate": "Estimate",
    "review": "Review & move",
}


def step_states(c: Examination, connected: bool, settings: AppSettings) -> dict[str, tuple[StepState, str]]:
    """(state, why) for every step of examination `c`."""
    has_cal = c.calibration is not None
    has_cloud = c.raw_cloud is not None
    has_pose = c.pose is not None
    evaluation = bool(settings.evaluation_mode) or c.offline
    out: dict[str, tuple[StepState, str]] = {}

    def put(step, unlocked, done, why_locked, why_done=""):
        if not unlocked:
            out[step] = (StepState.LOCKED, why_locked)
        elif step in c.failures:
            out[step] = (StepState.FAILED, c.failures[step])
        elif done:
            out[step] = (StepState.DONE, why_done)
        else:
            out[step] = (StepState.READY, "")

    put("connect", True, connected, "", "devices connected")
    put("calibrate", connected or has_cal or bool(settings.last_calibration), has_cal,
        "connect the devices first (or open a session)", f"calibration: {c.calibration_source}")
    put("sweeps", (connected and has_cal) or has_cloud, has_cloud,
        "needs connected devices and a calibration", "raw cloud captured")
    put("marker", has_cloud and evaluation, c.marker is not None or c.marker_skipped,
        "needs a raw cloud and evaluation mode" if not has_cloud else "evaluation mode is off (Settings)",
        "marker recorded" if c.marker is not None else "skipped")
    put("estimate", has_cloud, has_pose, "needs a raw cloud (Sweeps)", "pose estimated")
    put("review", has_pose, c.moved_to_precontact, "needs an estimated pose", "at the pre-contact pose")
    return out


def neighbour(current: str, direction: int, unlocked) -> str | None:
    """The step Back (direction -1) or Next (+1) goes to from `current`: the nearest one that
    `unlocked(step)`; only the optional Marker step may be jumped over."""
    i = STEPS.index(current) + direction
    while 0 <= i < len(STEPS):
        if unlocked(STEPS[i]):
            return STEPS[i]
        if STEPS[i] != "marker":
            return None
        i += direction
    return None
