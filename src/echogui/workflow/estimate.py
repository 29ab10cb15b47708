"""Estimate: preprocessing -> registration -> p_S and n_S, from the raw cloud."""

from __future__ import annotations

import dataclasses

import numpy as np

from echogui.core.estimate import EstimateParams, EstimateResult, estimate
from echogui.workflow.control import Progress, StopToken, Stopped, no_progress


def estimate_params(template: str = "auto", head_axis: str = "+y", anterior_axis: str = "+z",
                    standoff_m: float | None = None, exclude_subject: str | None = None) -> EstimateParams:
    """The estimate's parameters from the operator's choices. `exclude_subject`: a shipped body
    left out of the atlases (on the simulated profile the patient is one of them, and leaving it
    in would show an estimate better than any real patient gets; the accuracy benchmark leaves
    it out the same way)."""
    params = EstimateParams(template=template, head_axis=head_axis, anterior_axis=anterior_axis)
    if exclude_subject:
        params = dataclasses.replace(params, registration=dataclasses.replace(
            params.registration, atlas_exclude=(exclude_subject,)))
    if standoff_m is not None:
        params = dataclasses.replace(params, probe=dataclasses.replace(params.probe, standoff_m=standoff_m))
    return params


def run_estimate(points: np.ndarray, params: EstimateParams, *, progress: Progress = no_progress,
                 stop: StopToken | None = None) -> EstimateResult:
    """core.estimate on the raw points; `stop` ends it between stages (Stopped)."""

    def report(stage: str, fraction: float) -> None:
        progress(stage, fraction)
        if stop is not None and stop.is_set():
            # estimate() has no cancel hook of its own; raising from its progress callback is
            # the one place it can be stopped between stages.
            raise Stopped()

    return estimate(np.asarray(points, float), params, progress=report)
