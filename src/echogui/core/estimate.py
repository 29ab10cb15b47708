"""The whole estimation: raw cloud -> preprocessing -> template registration -> probe pose.

`estimate()` returns the POSE.json dictionary of the contract (plus extra keys, which the
contract allows) together with every intermediate result, so the GUI can show each stage
and the command line can write the file. A registration that does not reach the fitness
threshold still yields a pose (from the best attempt, for display) but ``converged`` is
false and ``reason`` says why; callers must not move the robot on it.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from typing import Callable

import numpy as np

from echogui.core.errors import InputError
from echogui.core.evaluation_trials import tangential_error
from echogui.core.geometry import parse_axis
from echogui.core.preprocessing import PreprocessParams, PreprocessResult, preprocess
from echogui.core.probe_pose import ProbePose, ProbePoseParams, probe_pose
from echogui.core.registration import METHODS, RegistrationParams, RegistrationResult, register

TEMPLATE_CHOICES = ("male", "female", "auto")


# The estimate registers on the paper's Poisson surface, not the denoised quadrics surface
# `echogui preprocess` returns: the quadrics keep the sparse edges Poisson trims, which made
# e_∥ worse (benchmarks/accuracy.py: 6.8 against 4.7 mm mean on the shipped phantoms, one
# trial not converged), and the confidence of 'ours' was calibrated on Poisson's points.
ESTIMATE_PREPROCESS = PreprocessParams(surface_method="poisson")


@dataclass(frozen=True)
class EstimateParams:
    preprocess: PreprocessParams = ESTIMATE_PREPROCESS
    registration: RegistrationParams = field(default_factory=RegistrationParams)
    probe: ProbePoseParams = field(default_factory=ProbePoseParams)
    template: str = "auto"
    head_axis: str = "+y"
    anterior_axis: str = "+z"
    method: str | None = None  # one of METHODS: shortcut that overrides registration.method


@dataclass
class EstimateResult:
    pose: dict
    preprocess: PreprocessResult
    registration: RegistrationResult
    probe: ProbePose
    timings: dict


def load_templates(kind: str, directory=None) -> dict:
    """{'male': Template, 'female': Template} as needed for `kind` (InputError if missing/corrupt)."""
    from echogui.core.phantoms import load_template

    if kind not in TEMPLATE_CHOICES:
        raise InputError(f"template must be one of {', '.join(TEMPLATE_CHOICES)}, not {kind!r}")
    names = ("male", "female") if kind == "auto" else (kind,)
    out = {}
    for n in names:
        t = load_template(n, directory)
        if len(t.points) < 100:
            raise InputError(f"template {n!r} has only {len(t.points)} points")
        out[n] = t
    return out


def pose_confidence(reg: RegistrationResult, probe: ProbePose, bound_m: float):
    """(uncertainty_m or None, converged, reason) of the pose. The point put on the scan (p_S,
    the nearest scan point) is farther from the fitted target by the snap, so the snap along
    the skin adds to the predicted error in quadrature (a target in a hole of the scan is not
    found); converged then asks the same bound of the total as the method asked of its own."""
    if not np.isfinite(reg.uncertainty_m):
        return None, bool(reg.converged), reg.reason
    snap = float(tangential_error(probe.point_m, probe.normal, reg.template_point_B))
    total = float(np.hypot(reg.uncertainty_m, snap))
    bound = bound_m
    if reg.converged and total > bound:
        return total, False, (f"predicted error {total * 1000:.0f} mm (more than {bound * 1000:.0f} mm): the scan "
                              f"point nearest the target is {snap * 1000:.0f} mm from it along the skin")
    return total, bool(reg.converged), reg.reason


def check_axes(head_axis: str, anterior_axis: str) -> None:
    try:
        h, a = parse_axis(head_axis), parse_axis(anterior_axis)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if abs(h @ a) > 1e-9:
        raise InputError(f"head axis {head_axis} and anterior axis {anterior_axis} must be perpendicular")


def estimate(points: np.ndarray, params: EstimateParams = EstimateParams(),
             progress: Callable[[str, float], None] | None = None, templates: dict | None = None,
             source=None, preprocessed=None) -> EstimateResult:
    """Run the pipeline. ``templates`` overrides the shipped templates (name -> Template).
    ``preprocessed``: `core.preprocessing.preprocess` of these points with ``params``' own
    preprocessing parameters and axes, made ahead (the warm estimator's, while the operator
    was on the way to Estimate): used instead of preprocessing again; its stage timings are
    kept, ``preprocess_s`` is then this call's (none) and ``preprocess_ahead_s`` the work's."""
    t_start = time.perf_counter()
    c_start = time.process_time()
    report = progress or (lambda stage, fraction: None)
    check_axes(params.head_axis, params.anterior_axis)
    timings = {}

    report("templates", 0.0)
    t0 = time.perf_counter()
    if templates is None:
        templates = load_templates(params.template)
    elif params.template != "auto" and params.template not in templates:
        raise InputError(f"no {params.template!r} template given")
    timings["templates_s"] = time.perf_counter() - t0

    reg_params = params.registration
    if params.method is not None:
        if params.method not in METHODS:
            raise InputError(f"method must be one of {', '.join(repr(m) for m in METHODS)}, not {params.method!r}")
        reg_params = replace(reg_params, method=params.method)
    if reg_params.method == "multiatlas":
        # The atlases do not depend on the scan: build them on the second core meanwhile.
        from echogui.core.registration.multiatlas import prefetch

        prefetch(reg_params)

    report("preprocess", 0.05)
    t0 = time.perf_counter()
    if preprocessed is None:
        pre = preprocess(points, params.preprocess, params.head_axis, params.anterior_axis, source=source)
    else:
        pre = preprocessed
        timings["preprocess_ahead_s"] = float(sum(s.elapsed_s for s in pre.stages))
    timings["preprocess_s"] = time.perf_counter() - t0
    timings.update({f"preprocess.{s.name}_s": s.elapsed_s for s in pre.stages})
    timings.update({f"preprocess.{s.name}_cpu_s": s.cpu_s for s in pre.stages})

    report("registration", 0.45)
    t0 = time.perf_counter()
    c0 = time.process_time()
    reg = register(pre.points, pre.normals, params.template, reg_params, params.head_axis,
                   params.anterior_axis, templates=templates, bed_plane=pre.bed_plane)
    timings["registration_s"] = time.perf_counter() - t0
    timings["registration_cpu_s"] = time.process_time() - c0
    timings.update({f"registration.{k}": v for k, v in reg.info.get("timings_s", {}).items()})

    report("probe_pose", 0.95)
    t0 = time.perf_counter()
    probe = probe_pose(pre.points, reg.template_point_B, params.head_axis, params.anterior_axis, params.probe)
    timings["probe_pose_s"] = time.perf_counter() - t0
    uncertainty, converged, reason = pose_confidence(reg, probe, reg_params.ours.converged_max_m)
    elapsed = time.perf_counter() - t_start
    timings["total_s"] = elapsed
    timings["total_cpu_s"] = time.process_time() - c_start

    pose = {
        "probe_point_m": probe.point_m,
        "probe_normal": probe.normal,
        "probe_pose": probe.T_B_probe,
        "template": reg.template,
        "scale": reg.scale,
        "fitness": reg.fitness,
        "inlier_rmse_m": reg.inlier_rmse_m,
        "converged": converged,
        "elapsed_s": elapsed,
        # beyond the contract's minimum
        "uncertainty_m": uncertainty,
        "reason": reason,
        "method": reg_params.method,
        "fitness_direction": reg.fitness_direction,
        "template_point_m": reg.template_point_B,
        "precontact_pose": probe.T_B_precontact,
        "standoff_m": params.probe.standoff_m,
        "k_neighbours": params.probe.k_neighbours,
        "head_axis": params.head_axis,
        "anterior_axis": params.anterior_axis,
        "template_requested": params.template,
        "T_B_template": reg.T_B_template,
        "stage_counts": pre.counts(),
        "attempts": [asdict(a) for a in reg.attempts],
        "registration_info": {k: v for k, v in reg.info.items()},
        "timings_s": timings,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    report("done", 1.0)
    return EstimateResult(pose=pose, preprocess=pre, registration=reg, probe=probe, timings=timings)
