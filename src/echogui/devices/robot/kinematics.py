"""The UR5e model the driver, the safety gate and the simulated controller use: the arm's
kinematics from `core.kinematics` (pure; planning uses them too), plus where the robot starts.
"""

from __future__ import annotations

import numpy as np

from echogui.core.geometry import make_T
from echogui.core.kinematics import (DEFAULT_TCP_OFFSET_M, DH_A, DH_ALPHA, DH_D, HOME_Q, JOINT_LIMITS_RAD,  # noqa: F401
                                     JOINT_SPEED_MAX_RAD_S, REACH_M, fk, fk_batch, ik_closest, ik_solutions,
                                     tcp_transform, tool_down_rotation, within_joint_limits)

# Neutral start pose: probe tip 0.45 m above the base plane at (0.15, 0.33) m, pointing down,
# elbow up and wrist down (the branch nearest the classic UR "home" posture). This sits
# between the board and the bed, clear of the patient and on the feet side of the head plane
# (the shoulder marker at y_B = 0.38 m in core.planning.DEFAULT_LAYOUT), with all joints far from
# their limits.
DEFAULT_START_TCP = make_T(tool_down_rotation(), [0.15, 0.33, 0.45])


def default_start_q(T_flange_tcp: np.ndarray | None = None) -> np.ndarray:
    T_ft = tcp_transform() if T_flange_tcp is None else T_flange_tcp
    q = ik_closest(DEFAULT_START_TCP, HOME_Q, T_ft)
    if q is None:  # pragma: no cover - only with an absurd tool length
        raise ValueError("default start pose unreachable with this TCP offset")
    return q
