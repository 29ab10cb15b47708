"""What a registration returns: the fit, its score, every attempt, and the mapped target."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Attempt:
    template: str
    stage: str
    scale: float
    fitness: float
    inlier_rmse_m: float
    note: str = ""


@dataclass
class RegistrationResult:
    T_B_template: np.ndarray          # similarity (rotation x scale, translation) template -> {B}
    scale: float
    fitness: float
    inlier_rmse_m: float
    converged: bool
    reason: str
    attempts: list[Attempt]
    template_point_B: np.ndarray
    aligned_points: np.ndarray        # template points mapped into {B} (non-rigid for 'ours')
    template: str = ""
    method: str = ""
    fitness_direction: str = "template->scan"
    info: dict = field(default_factory=dict)
