"""Template registration: where does the template's probe point p_T land on this body?

The methods (``RegistrationParams.method``, one registry: ``METHODS``):

- ``'ours'`` (the default): ``'multiatlas'``, then the statistical chest shape model
  (core/shape_model.py) fitted to the scan carries the PMI (ours.py).
- ``'multiatlas'``: every shipped phantom and both templates as annotated atlases, several
  patient-frame starts each, the best fits' PMIs fused (multiatlas.py).
- ``'template'``: one chest template, patient-frame init, flip rejection, robust scaled and
  affine fit (template.py).
- ``'atlas'``: 'template', then the atlases started from its fit (atlas_method.py).
- ``'paper'``: II-C as published: FPFH + FGR + ICP over a ±10 % scale loop (paper.py).

**Fitness direction (fixed for every method): template -> scan**, i.e. the fraction of
template (or atlas) points that have a scan point within ``fit.icp_distance_m``. The
template is a chest crop and the scan covers the whole front of the trunk, so this is the
direction in which "≥ 0.9" means "the template lies on this body"; scan -> template would be
capped by the scan's extra coverage (abdomen, sides, arms' remnants) and never reach 0.9.

The shared Open3D/numpy pieces are in toolbox.py, the scan every method sees is a
``ScanContext`` (context.py) built once here, where the axes are checked.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

from echogui.core.geometry import parse_axis
from echogui.core.methods import SUMMARIES
from echogui.core.registration.atlas_method import register_atlas
from echogui.core.registration.context import ScanContext
from echogui.core.registration.cpd import cpd_nonrigid
from echogui.core.registration.ours import register_atlases
from echogui.core.registration.paper import register_paper
from echogui.core.registration.params import (AffineParams, AtlasParams, CPDParams, FitParams, MultiStartParams,
                                              PaperParams, RegistrationParams, TemplateParams)
from echogui.core.registration.result import Attempt, RegistrationResult
from echogui.core.registration.template import register_template

__all__ = ["METHODS", "AffineParams", "AtlasParams", "Attempt", "CPDParams", "FitParams", "MultiStartParams",
           "PaperParams", "RegistrationParams", "RegistrationResult", "ScanContext", "TemplateParams",
           "cpd_nonrigid", "register"]


class Method(NamedTuple):
    run: Callable  # (template, candidates, ctx, params) -> RegistrationResult
    summary: str   # one line for the command line's help


def _per_template(fn, label):
    """A method fitted to each candidate template, the better kept (``pick``)."""
    def run(template, cands, ctx, params):
        results = []
        for name, tpl in cands.items():
            r = fn(name, tpl, ctx, params)
            r.template, r.method = name, label
            results.append(r)
        return pick(results)
    return run


def _atlases(with_shape_model):
    def run(template, cands, ctx, params):
        r = register_atlases(template, cands, ctx, params, with_shape_model)
        if r is not None:
            return r
        best = _per_template(register_template, "template")(template, cands, ctx, params)
        best.info["fallback"] = "no atlas available: the patient-frame template fit instead"
        return best
    return run


def _atlas(template, cands, ctx, params):
    best = _per_template(register_template, "template")(template, cands, ctx, params)
    return register_atlas(best, ctx, params, cands)


_RUN = {"ours": _atlases(True), "multiatlas": _atlases(False),
        "template": _per_template(register_template, "template"), "atlas": _atlas,
        "paper": _per_template(register_paper, "paper")}
METHODS: dict[str, Method] = {name: Method(_RUN[name], line) for name, line in SUMMARIES.items()}


def register(points, normals, template, params: RegistrationParams = RegistrationParams(), head_axis="+y",
             anterior_axis="+z", templates: dict | None = None) -> RegistrationResult:
    """Register a template (or the better of several) to the preprocessed cloud.

    ``template`` is a Template-like object (``points``, ``p_T``, ``n_T``) or, with
    ``templates={'male': T1, 'female': T2}``, the name 'male' / 'female' / 'auto'."""
    import open3d as o3d

    if params.method not in METHODS:
        raise ValueError(f"registration method must be one of {', '.join(METHODS)}, not {params.method!r}")
    if templates is not None:
        names = ["male", "female"] if template == "auto" else [template]
        cands = {n: templates[n] for n in names}
    else:
        cands = {getattr(template, "name", "template"): template}
    head = parse_axis(head_axis)
    anterior = parse_axis(anterior_axis)
    if abs(head @ anterior) > 1e-9:
        raise ValueError("head and anterior axes must be perpendicular")
    ctx = ScanContext.build(points, normals, head, anterior, params)
    # One thread: Open3D's parallel reductions (FGR, ICP, FPFH) otherwise differ in the last
    # bits from run to run, and the scale loop can then branch differently.
    o3d.utility.set_max_threads(1)
    try:
        return METHODS[params.method].run(template, cands, ctx, params)
    finally:
        o3d.utility.set_max_threads(0)


def pick(results: list[RegistrationResult]) -> RegistrationResult:
    """The better of several templates' fits: converged first, then the lower two-sided cost
    (methods that have one) or the higher fitness; every attempt and candidate recorded."""
    def key(r):
        if "selection_cost_m" in r.info:
            return (r.converged, -r.info["selection_cost_m"])
        return (r.converged, r.fitness, -r.inlier_rmse_m)
    best = max(results, key=key)
    if len(results) > 1:
        best.attempts = [a for r in results for a in r.attempts]
        best.info["candidates"] = {r.template: {"fitness": r.fitness, "inlier_rmse_m": r.inlier_rmse_m,
                                                "converged": r.converged,
                                                "selection_cost_m": r.info.get("selection_cost_m")}
                                   for r in results}
    return best

