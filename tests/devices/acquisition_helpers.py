"""Helpers shared by the acquisition tests (test_gated_motion.py, test_capture_tour_and_sweeps.py)."""

from __future__ import annotations

import json
import time

import numpy as np

from echogui.core import planning
from echogui.devices.safety import verify_approved

LAYOUT = planning.DEFAULT_LAYOUT


def short_sweeps(n: int = 2, length_m: float = 0.10):
    """The planned sweeps over a shorter stretch of chest (0.2 m of travel each at the planned
    5 cm/s), so a fault test does not spend 20 s sweeping."""
    return planning.sweep_paths(planning.chest_region(LAYOUT), planning.NOMINAL_T_C_L, length_m=length_m)[:n]


def distance_to_segment(p, a, b):
    d = b - a
    s = np.clip((p - a) @ d / (d @ d), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * d), axis=1), s


def manifest(session) -> dict:
    return json.loads((session.path / "session.json").read_text())


def still(robot, seconds: float = 0.1) -> float:
    """How far the TCP moves over `seconds` (m)."""
    a = robot.state().T_B_C[:3, 3]
    time.sleep(seconds)
    return float(np.linalg.norm(robot.state().T_B_C[:3, 3] - a))


def chained(gate, motions, T_from, T_to):
    """The motions are sealed approvals, each starting where the previous ended."""
    for m in motions:
        verify_approved(m)
    np.testing.assert_allclose(motions[0].T_from, T_from, atol=1e-9)
    for a, b in zip(motions[:-1], motions[1:]):
        np.testing.assert_allclose(b.T_from[:3, 3], a.T_to[:3, 3], atol=1e-6)
        np.testing.assert_allclose(b.q_from, a.q_to, atol=1e-6)
    np.testing.assert_allclose(motions[-1].T_to, T_to, atol=1e-6)
    for m in motions:
        assert gate.contains_positions(m.T_path[:, :3, 3]).all()
