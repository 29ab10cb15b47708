"""Moving near the patient: the gate for the final approach, the pre-contact pose, the move
there, and the retreat along the probe axis before anything else may move."""

from __future__ import annotations

import dataclasses

import numpy as np

from echogui.devices import motion
from echogui.devices.acquisition import AcquisitionAborted, AcquisitionParams, PlanRefused
from echogui.devices.safety import SafetyEnvelope
from echogui.workflow.connect import DeviceSet
from echogui.workflow.control import Progress, StopToken, no_progress

NEAR_BODY = ("The probe is near the patient (for instance at the pre-contact pose), where the safety envelope "
             "refuses every transfer. It has to retreat along the probe axis to a safe height first: press "
             "Start again and confirm the retreat.")
NO_SCAN_TO_RETREAT = ("The probe is near the patient and no scan of the body is loaded to check a retreat "
                      "against: move it clear on the pendant, then start again.")


def approach_envelope(envelope: SafetyEnvelope, surface_points: np.ndarray | None) -> SafetyEnvelope:
    """The gate for the final approach. Until the body is scanned the gate keeps the TCP above a
    conservative chest box, which the pre-contact pose (a few cm off the skin) is necessarily
    inside; once the surface is measured, that box is replaced by the measured surface as an
    obstacle (min_clearance above every scanned point) — the rest of the envelope (workspace,
    head plane, bed, speeds, joints) stays as it is."""
    if surface_points is None or len(surface_points) == 0:
        return envelope
    near = SafetyEnvelope(dataclasses.replace(envelope.config, body_box_min_m=None, body_box_max_m=None))
    near.update_obstacles(np.asarray(surface_points, float))
    return near


def tcp_now(devices: DeviceSet | None, fallback: np.ndarray | None = None) -> np.ndarray | None:
    """The robot's TCP pose from its state stream (no command is sent), else `fallback`."""
    try:
        return np.asarray(devices.robot.state().T_B_C, float)
    except Exception:  # no devices, or a robot that does not answer: the caller's last known pose
        return None if fallback is None else np.asarray(fallback, float)


def retreat_distance(devices: DeviceSet | None, T_B_C: np.ndarray | None,
                     params: AcquisitionParams = AcquisitionParams()) -> float | None:
    """How far the probe must back out along its axis before the transfer gate accepts where it
    is: 0.0 when it is clear already (or nothing is connected), None when no retreat along the
    axis gets it clear."""
    if devices is None or T_B_C is None:
        return 0.0
    target = motion.retreat_target(devices.envelope, np.asarray(T_B_C, float), params)
    return None if target is None else target[1]


def clear_of_the_body(devices: DeviceSet, surface_points: np.ndarray | None, *,
                      params: AcquisitionParams = AcquisitionParams(), allow_retreat: bool = False,
                      progress: Progress = no_progress, stop: StopToken | None = None) -> float:
    """Make sure the next transfer starts where the gate accepts the TCP. Near the body (the
    pre-contact pose) that takes a retreat along the probe axis, approved against the scanned
    surface; only with `allow_retreat` (the operator confirmed it), else a clear refusal
    (PlanRefused). Returns the distance retreated (m)."""
    target = motion.retreat_target(devices.envelope, devices.robot.state().T_B_C, params)
    if target is not None and target[1] == 0.0:
        return 0.0
    if not allow_retreat:
        raise PlanRefused(NEAR_BODY)
    if surface_points is None or len(surface_points) == 0:
        raise PlanRefused(NO_SCAN_TO_RETREAT)
    near = approach_envelope(devices.envelope, surface_points)
    return motion.retreat(devices.robot, near, devices.envelope, progress=progress, stop=stop, params=params)


def precontact_pose(pose: dict, standoff_m: float) -> np.ndarray:
    """The pre-contact TCP pose of a POSE.json: the one core.estimate computed, else (a pose from
    elsewhere) the probe pose backed off along the outward normal by `standoff_m`."""
    if "precontact_pose" in pose:
        return np.asarray(pose["precontact_pose"], float)
    T = np.array(pose["probe_pose"], dtype=float)
    n = np.asarray(pose["probe_normal"], float)
    T[:3, 3] = np.asarray(pose["probe_point_m"], float) + standoff_m * n / np.linalg.norm(n)
    return T


def move_to_pose(devices: DeviceSet, T_target: np.ndarray, *, speed_m_s: float,
                 surface_points: np.ndarray | None = None, params: AcquisitionParams = AcquisitionParams(),
                 progress: Progress = no_progress, stop: StopToken | None = None) -> bool:
    """Take the TCP to T_target by a path the gate approves segment by segment before anything
    moves (up to a safe height, across, down to 10 cm before the target along its tool axis, in
    along the axis), with the scanned surface as the obstacle. True when arrived, False on STOP.
    Raises PlanRefused (nothing moved) or AcquisitionError (a robot fault)."""
    envelope = approach_envelope(devices.envelope, surface_points)
    params = dataclasses.replace(params, move_speed_m_s=float(speed_m_s))
    progress("moving", 0.0)
    try:
        motion.move_to_pose(devices.robot, envelope, np.asarray(T_target, float),
                                 progress=lambda _stage, f: progress("moving", f), stop=stop, params=params)
    except AcquisitionAborted:
        return False
    progress("arrived", 1.0)
    return not (stop is not None and stop.is_set())
