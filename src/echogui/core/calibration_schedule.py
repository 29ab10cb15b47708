"""How long to record at each calibration pose and when to stop: the adaptive part of the
fast calibration (`core.calibration_planning.calibration_plan` chooses the poses).

After each pose the capture shows this schedule what it recorded. The board line of that pose
(core.calibration.lines, the solver's own line fit) gives the noise actually measured (its
RMS) and the returns on the board; from the poses so far, weighted by those, the predicted
1-sigma of T_C_L (`core.calibration_planning.sigma_from_information`). Once that comes near the targets,
the calibration itself is solved on the capture so far, and the capture stops as soon as its
reported sigma (the one CALIBRATION.json will hold) meets the target on every axis. It also
records more revolutions a pose when the line is noisier or sparser than the plan assumed
(and fewer when it is cleaner)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from echogui.core import calibration_planning, planning
from echogui.core.calibration import CalibrationParams, calibrate, check_pose_diversity
from echogui.core.calibration.lines import fit_pose_line


@dataclass(frozen=True)
class ScheduleParams:
    target_sigma_translation_m: float = calibration_planning.TARGET_SIGMA_TRANSLATION_M
    target_sigma_rotation_deg: float = calibration_planning.TARGET_SIGMA_ROTATION_DEG
    min_poses: int = 7  # one more than the solver's minimum: a pose may turn out an outlier
    min_revolutions: int = 5
    max_revolutions: int = 30
    range_sigma_m: float = 0.0025  # the noise the plan assumed (CalibrationPlanParams)
    # solve when the prediction is within this factor of the targets (it runs ~1.5x high:
    # the solver's range refinement uses the rays' geometry better than the plane model)
    solve_within: float = 1.8


@dataclass
class CalibrationSchedule:
    plan: calibration_planning.CalibrationPlan
    board_T_B: np.ndarray
    params: ScheduleParams = field(default_factory=ScheduleParams)
    calibration: CalibrationParams = field(default_factory=CalibrationParams)
    T_C_L: np.ndarray = field(default_factory=lambda: planning.NOMINAL_T_C_L.copy())
    poses: list = field(default_factory=list)  # the recorded TCP poses
    noise_m: list = field(default_factory=list)  # measured line RMS a pose
    samples: list = field(default_factory=list)  # board returns a pose
    _revolutions: int | None = None
    last_solution: object = None  # the solve that ended the capture (the same as the final one)

    def revolutions(self, k: int) -> int:
        """Revolutions to record at pose k: the plan's until a line was measured, then scaled
        by (measured / assumed noise)^2 x (assumed / measured returns a revolution)."""
        return self.plan.revolutions if self._revolutions is None else self._revolutions

    def observe(self, k: int, T_B_C: np.ndarray, angle_deg: np.ndarray, range_m: np.ndarray,
                revolutions: int) -> None:
        line = fit_pose_line(k, np.arange(len(angle_deg)), np.asarray(angle_deg, float), np.asarray(range_m, float),
                             self.calibration, np.random.default_rng([self.calibration.seed, k]))
        if not line.ok:
            return  # no board line: this pose adds nothing (the solver will say why)
        self.poses.append(np.asarray(T_B_C, float))
        self.noise_m.append(max(float(line.rms_m), 1e-4))
        self.samples.append(line.n_inliers)
        p = self.params
        per_rev = np.median(np.asarray(self.samples) / max(revolutions, 1))
        noise = float(np.median(self.noise_m))
        want = self.plan.revolutions * (noise / p.range_sigma_m) ** 2 * (self.plan.samples_per_revolution / per_rev)
        self._revolutions = int(min(max(math.ceil(want), p.min_revolutions), p.max_revolutions))

    def predicted(self) -> dict | None:
        """The predicted 1-sigma of T_C_L from the poses so far at their measured noise."""
        if not self.poses:
            return None
        H = sum(calibration_planning.pose_information(T, self.board_T_B, self.T_C_L, n_samples=n, range_sigma_m=s)
                for T, n, s in zip(self.poses, self.samples, self.noise_m))
        return calibration_planning.sigma_from_information(H)

    def enough(self, capture: dict | None = None) -> bool:
        """Whether the capture so far meets the targets: the prediction near them, the pose set
        not degenerate, and (given the capture) the solver's own sigma under them."""
        p = self.params
        if len(self.poses) < p.min_poses:
            return False
        pred = self.predicted()
        f = p.solve_within
        if pred is None or not calibration_planning.meets_targets(pred, f * p.target_sigma_translation_m,
                                                      f * p.target_sigma_rotation_deg):
            return False
        if not check_pose_diversity(np.asarray(self.poses), self.calibration).ok:
            return False
        if capture is None:
            return calibration_planning.meets_targets(pred, p.target_sigma_translation_m, p.target_sigma_rotation_deg)
        try:
            result = calibrate(capture, self.calibration)
        except Exception:  # degenerate or no lines yet: record on
            return False
        self.last_solution = result
        return calibration_planning.meets_targets({"sigma_translation_m": result.sigma_translation_m,
                                       "sigma_rotation_deg": result.sigma_rotation_deg},
                                      p.target_sigma_translation_m, p.target_sigma_rotation_deg)
