"""UR5e kinematics with the probe tip as TCP: the one arm model that planning, the safety gate,
the driver and the simulated controller share, so "what was planned", "what the gate checked"
and "what the robot does" agree.

FK/IK come from `ur_analytic_ik` (pure computation; it matches the UR5e DH table in
ur-rtde.md). The analytic solver works on the flange; the TCP offset `T_flange_tcp` is applied
here. IK solutions are unwrapped by multiples of 2π to the solution nearest the seed, because
UR joints span ±2π (elbow ±π) and a motion must stay on one continuous branch.
"""

from __future__ import annotations

import math

import numpy as np
from ur_analytic_ik import ur5e

from echogui.core.geometry import invert_T, make_T

# UR5e DH parameters (m, rad).
DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)

# Joint position limits. The e-Series controller allows ±360° on every joint; the elbow is
# kept to ±180° (as UR's own ROS description does) because beyond that the arm folds into
# itself.
JOINT_LIMITS_RAD = np.array([[-2 * np.pi, 2 * np.pi]] * 2 + [[-np.pi, np.pi]] + [[-2 * np.pi, 2 * np.pi]] * 3)
JOINT_SPEED_MAX_RAD_S = np.pi  # 180°/s; ur_rtde itself caps at 3.14
REACH_M = 0.85

# The probe tip sits 0.20 m along the flange z axis unless configured otherwise.
DEFAULT_TCP_OFFSET_M = 0.20

# UR's "home" posture: the seed that picks the IK branch (elbow up, wrist down) the plans,
# the gate and the driver work on.
HOME_Q = np.array([-np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])


def tcp_transform(offset_m: float = DEFAULT_TCP_OFFSET_M) -> np.ndarray:
    """T_flange_tcp for a straight tool of length `offset_m` along flange z."""
    return make_T(np.eye(3), [0.0, 0.0, float(offset_m)])


def fk(q, T_flange_tcp: np.ndarray | None = None) -> np.ndarray:
    """T_B_C (4x4) for joint angles q (6,)."""
    q = np.asarray(q, dtype=float)
    T = np.asarray(ur5e.forward_kinematics(*q))
    return T if T_flange_tcp is None else T @ T_flange_tcp


def fk_batch(Q, T_flange_tcp: np.ndarray | None = None) -> np.ndarray:
    """(N,6) -> (N,4,4)."""
    Q = np.asarray(Q, dtype=float).reshape(-1, 6)
    out = np.empty((len(Q), 4, 4))
    for i, q in enumerate(Q):
        out[i] = ur5e.forward_kinematics(*q)
    if T_flange_tcp is not None:
        out = out @ T_flange_tcp
    return out


def joint_frames(q) -> np.ndarray:
    """The UR5e's DH frames {0} (the base) to {6} (the flange) for joint angles q: (7,4,4) in
    {B}. Frame k is where joint k+1 turns (about its z axis) and where link k ends; the last one
    equals `fk(q)`. What the 3D view draws the arm from, link by link."""
    q = np.asarray(q, dtype=float).reshape(6)
    out = np.empty((7, 4, 4))
    T = np.eye(4)
    out[0] = T
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        A = np.array([[ct, -st * ca, st * sa, DH_A[i] * ct],
                      [st, ct * ca, -ct * sa, DH_A[i] * st],
                      [0.0, sa, ca, DH_D[i]],
                      [0.0, 0.0, 0.0, 1.0]])
        T = T @ A
        out[i + 1] = T
    return out


def within_joint_limits(q) -> bool:
    q = np.asarray(q, dtype=float)
    return bool(np.all(q >= JOINT_LIMITS_RAD[:, 0] - 1e-9) and np.all(q <= JOINT_LIMITS_RAD[:, 1] + 1e-9))


def unwrap_to(q, q_near):
    """Shift each joint by a multiple of 2π to land nearest q_near."""
    return q + 2 * np.pi * np.round((q_near - q) / (2 * np.pi))


def ik_solutions(T_B_C, T_flange_tcp: np.ndarray | None = None) -> list[np.ndarray]:
    """All analytic solutions (up to 8) for a TCP pose, angles in (-π, π]."""
    T_B_F = np.asarray(T_B_C, dtype=float)
    if T_flange_tcp is not None:
        T_B_F = T_B_F @ invert_T(T_flange_tcp)
    return [np.asarray(s) for s in ur5e.inverse_kinematics(np.ascontiguousarray(T_B_F))]


def ik_closest(T_B_C, q_near, T_flange_tcp: np.ndarray | None = None) -> np.ndarray | None:
    """The IK solution nearest `q_near` (max joint distance, after 2π unwrapping) that lies
    within the joint limits, or None when the pose is unreachable."""
    q_near = np.asarray(q_near, dtype=float)
    sols = ik_solutions(T_B_C, T_flange_tcp)
    if not sols:
        return None
    # all solutions at once: the gate calls this for every sample of every path it checks
    # (one approval of a transfer: ~150 calls), and a loop over them was most of the planning
    Q = np.asarray(sols, dtype=float).reshape(-1, 6)
    Q = Q[np.all(np.isfinite(Q), axis=1)]
    Q = Q + 2 * np.pi * np.round((q_near - Q) / (2 * np.pi))
    Q = Q[np.all((Q >= JOINT_LIMITS_RAD[:, 0] - 1e-9) & (Q <= JOINT_LIMITS_RAD[:, 1] + 1e-9), axis=1)]
    if not len(Q):
        return None
    return Q[int(np.argmin(np.max(np.abs(Q - q_near), axis=1)))]  # the first of equals, as before


def ik_nearest_home(T_B_C, T_flange_tcp: np.ndarray | None = None) -> np.ndarray | None:
    """The IK solution on the branch nearest the home posture (joint differences wrapped to
    (-π, π]), or None when the pose is unreachable."""
    sols = ik_solutions(T_B_C, T_flange_tcp)
    if not sols:
        return None
    Q = np.array(sols)
    d = np.angle(np.exp(1j * (Q - HOME_Q)))
    return Q[int(np.argmin(np.abs(d).sum(axis=1)))]


def arm_configuration(q) -> tuple[int, int, int]:
    """The UR arm configuration of q: shoulder (wrist centre ahead of or behind the base in the
    arm plane), elbow (sign of sin q3), wrist (sign of sin q5). A straight move keeps them;
    changing one takes a joint move."""
    reach = DH_A[1] * math.cos(q[1]) + DH_A[2] * math.cos(q[1] + q[2])
    return (1 if reach >= 0 else -1, 1 if math.sin(q[2]) >= 0 else -1, 1 if math.sin(q[4]) >= 0 else -1)


def wrist_centre(T_B_F: np.ndarray) -> np.ndarray:
    """The wrist centre of a flange pose: d6 back along the flange z."""
    return T_B_F[:3, 3] - DH_D[5] * T_B_F[:3, 2]


def tool_down_rotation() -> np.ndarray:
    """Tool z along −z_B, tool x along +x_B (a rotation of π about x_B)."""
    return np.diag([1.0, -1.0, -1.0])
