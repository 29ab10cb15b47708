"""The quick check of a stored calibration: a few poses over the board, their lines against the
stored T_C_L and the stored board plane.

With the board plane fixed (CALIBRATION.json's `plane_normal_B`, `plane_offset_m`: the board
does not move in the work cell), each pose's board line, mapped into {B} with the stored
T_C_L, must lie on that plane. A LiDAR that moved on its holder lifts or tilts the lines off
it. The check fits the point-to-plane residual of each line with a straight line along it
(offset + slope: the systematic part; the rest is the sensor's noise) and takes the largest
systematic RMS over the lines: the "mount offset". It passes under `max_offset_m`.
Poses are chosen (`check_poses`) so that each of the six single moves that must be rejected
(2 mm along a {C} axis, 0.5 deg about one) lifts at least one line as far as the poses
allow, per second of robot time. Either the LiDAR or the board having moved fails the check,
and a full calibration follows."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core import calibration_planning, planning
from echogui.core.calibration import CalibrationParams, CalibrationResult
from echogui.core.calibration.lines import fit_all_lines
from echogui.core.geometry import SECTOR_DEG, make_T


@dataclass(frozen=True)
class CheckParams:
    n_poses: int = 4
    revolutions: int = 3
    # pass when no line sits further off the stored plane than this (systematic RMS)
    max_offset_m: float = 0.00045
    min_lines: int = 3
    # the moves the poses are chosen to reveal (2 mm, 0.5 deg: what must be rejected)
    reveal_translation_m: float = 0.002
    reveal_rotation_deg: float = 0.5


@dataclass
class CalibrationCheck:
    passed: bool
    reason: str
    offset_m: float  # the largest systematic RMS of a line off the stored plane
    per_pose_offset_m: list  # each line's systematic RMS (None: no board line)
    per_pose_rms_m: list  # each line's whole RMS off the plane (noise included)
    residual_rms_m: float  # of all the lines' points
    lines_used: int
    stored_created_utc: str
    stored_rms_m: float
    params: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        return (f"{'passed' if self.passed else 'failed'}: the lines sit at most {1000 * self.offset_m:.2f} mm off "
                f"the stored board plane (limit {1000 * self.params.get('max_offset_m', float('nan')):.2f} mm), "
                f"{self.lines_used} poses, residual {1000 * self.residual_rms_m:.2f} mm RMS"
                + ("" if self.passed else f"; {self.reason}"))


def reveal_responses(T_B_C, board_T_B, T_C_L, params: CheckParams = CheckParams()) -> np.ndarray:
    """(6,) RMS lift of the pose's line off the plane for each single move of the mount (a
    rotation of `reveal_rotation_deg` about each {C} axis, a shift of `reveal_translation_m`
    along each)."""
    J = calibration_planning._plane_jacobian(np.asarray(T_B_C, float), T_C_L, board_T_B, (0.6, 0.9), SECTOR_DEG, 60)
    moves = np.r_[[np.radians(params.reveal_rotation_deg)] * 3, [params.reveal_translation_m] * 3]
    return np.sqrt(np.mean((J[:, :6] * moves) ** 2, axis=0))


def check_poses(board_T_B: np.ndarray, T_C_L: np.ndarray, T_start: np.ndarray | None = None,
                params: CheckParams = CheckParams(), seed: int = 1,
                transfer: calibration_planning.TransferModel = calibration_planning.TransferModel()) -> np.ndarray:
    """`params.n_poses` poses over the board (the fast plan's candidates for this T_C_L) in
    visit order, greedily raising the worst-revealed move's best lift (`reveal_responses`,
    the largest over the poses chosen) per square root of the seconds each costs."""
    board_T_B = np.asarray(board_T_B, float)
    T_C_L = np.asarray(T_C_L, float)
    cands = np.array(calibration_planning._calibration_candidates(
        board_T_B, None, seed, T_C_L, (0.6, 0.9), SECTOR_DEG, planning.NOMINAL_T_F_C,
        calibration_planning.FAST_PLAN_PARAMS))
    n = params.n_poses
    if len(cands) < n:
        raise ValueError(f"only {len(cands)} poses over the board for the check (need {n})")
    R = np.array([reveal_responses(T, board_T_B, T_C_L, params) for T in cands])
    best_lift = np.zeros(6)
    prev = None if T_start is None else np.asarray(T_start, float)
    free = np.ones(len(cands), bool)
    chosen = []
    for _ in range(n):
        worst = np.sort(np.maximum(best_lift[None], R), axis=1)
        # the worst move first, the next worst to break ties
        value = worst[:, 0] + 1e-3 * worst[:, 1]
        move = np.zeros(len(cands)) if prev is None else transfer.hop_s(prev, cands)
        score = np.where(free, value / np.sqrt(move + transfer.overhead_s + params.revolutions * transfer.revolution_s),
                         -np.inf)
        b = int(np.argmax(score))
        chosen.append(b)
        free[b] = False
        best_lift = np.maximum(best_lift, R[b])
        prev = cands[b]
    return cands[chosen]


def check_calibration(capture: dict, stored: CalibrationResult, params: CheckParams = CheckParams(),
                      calibration: CalibrationParams = CalibrationParams()) -> CalibrationCheck:
    """The stored calibration against a check capture (contract calibration-capture layout)."""
    tcp = np.asarray(capture["tcp_poses"], float)
    all_lines = fit_all_lines(capture, calibration)
    lines = [ln for ln in all_lines if ln.ok]
    n_B = np.asarray(stored.plane_normal_B, float)
    d = float(stored.plane_offset_m)
    T = np.asarray(stored.T_C_L, float)
    base = dict(stored_created_utc=stored.created_utc, stored_rms_m=float(stored.overall_rms_m),
                params=asdict(params), lines_used=len(lines))
    per_offset = [None] * len(tcp)
    per_rms = [None] * len(tcp)
    if len(lines) < params.min_lines:
        return CalibrationCheck(False, f"only {len(lines)} of {len(tcp)} poses saw the board line (need "
                                f"{params.min_lines}): is the board where it was?", float("nan"), per_offset,
                                per_rms, float("nan"), **base)
    res_all = []
    for ln in lines:
        p_B = (ln.points_L @ T[:3, :3].T + T[:3, 3]) @ tcp[ln.pose, :3, :3].T + tcp[ln.pose, :3, 3]
        r = p_B @ n_B + d
        # position along the line: the points' coordinate along the line's direction in {L}
        u = np.array([-ln.normal[1], ln.normal[0], 0.0])
        s_ = ln.points_L @ u
        A = np.column_stack([np.ones_like(s_), s_ - s_.mean()])
        coef = np.linalg.lstsq(A, r, rcond=None)[0]
        per_offset[ln.pose] = float(np.sqrt(np.mean((A @ coef) ** 2)))
        per_rms[ln.pose] = float(np.sqrt(np.mean(r ** 2)))
        res_all.append(r)
    offset = max(v for v in per_offset if v is not None)
    rms = float(np.sqrt(np.mean(np.concatenate(res_all) ** 2)))
    if offset > params.max_offset_m:
        passed, reason = False, (f"a board line sits {1000 * offset:.2f} mm off the stored plane: the LiDAR moved "
                                 "on its holder (or the board on its table)")
    else:
        passed, reason = True, ""
    return CalibrationCheck(passed, reason, offset, per_offset, per_rms, rms, **base)
