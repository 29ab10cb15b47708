"""'ours' (the default) and 'multiatlas': the multi-start multi-atlas fit (multiatlas.py),
then, for 'ours', the statistical chest shape model (core/shape_model.py) fitted from the
best atlas's pose and shape; its PMI replaces the fused atlas point (a failed fit, or one
more than ``max_shift_m`` from the atlas point, leaves that point; ``info['shape_model']``
says which and why). Without a phantom set the patient-frame template fit stands in
(recorded in ``info['fallback']``)."""

from __future__ import annotations

import time

import numpy as np

from echogui.core import shape_model as sm
from echogui.core.atlas import members, template_atlas
from echogui.core.errors import InputError
from echogui.core.registration import multiatlas
from echogui.core.registration.context import ScanContext
from echogui.core.registration.params import RegistrationParams
from echogui.core.registration.result import RegistrationResult


def sexes_for(template) -> tuple:
    """'male'/'female' keeps the atlas members of that sex (intermediate bodies belong to
    both); 'auto' (or a Template object) keeps all."""
    return () if template == "auto" or not isinstance(template, str) else (template, "intermediate")


def register_atlases(template, cands: dict, ctx: ScanContext, params: RegistrationParams,
                     with_shape_model: bool) -> RegistrationResult | None:
    """None: no (readable) phantom set, so the caller falls back to the template fit."""
    sexes = sexes_for(template)
    try:
        atlases = multiatlas.prepare(params)
    except (OSError, InputError):
        return None
    if params.multistart.templates_as_atlases:  # the templates are annotated bodies too
        atlases = {**atlases, **{f"template:{n}": template_atlas(n, t) for n, t in cands.items()}}
    r = multiatlas.register_multistart(ctx, params, atlases, sexes)
    if r is not None and with_shape_model:
        r.method = "ours"
        shape_model_point(r, members(atlases, params.excluded(), sexes), ctx, params)
    return r


def shape_model_point(r: RegistrationResult, bodies: dict, ctx: ScanContext, params: RegistrationParams) -> None:
    """The shape model over the same members (leave-one-out and sex as the atlases), fitted
    from the best atlas's pose and its own coefficients, replaces the fused atlas point. Any
    failure, or a point implausibly far from the atlases' (``max_shift_m``), leaves the
    multi-atlas point in place with the reason in ``info['shape_model']``."""
    t0 = time.perf_counter()
    sp = params.shape_model
    info = {"used": False, "multiatlas_point_B": r.template_point_B}
    model = sm.build(bodies, sp)
    if model is None:
        info["reason"] = f"fewer than {sp.min_members} bodies with a mesh"
    elif "best_atlas" not in r.info:
        info["reason"] = "no atlas fit to start from"
    else:
        info["members"] = list(model.members)
        best = bodies[r.info["best_atlas"]]
        # a template starts from the shape of the body it was cut from (its source phantom)
        body = (best.meta.get("source_phantoms") or [best.name])[0] if best.meta.get("template") else best.name
        b0 = model.coefficients.get(body)  # None (the mean body) for a body outside the model
        pts, nrm, tree = ctx.surface()
        try:
            f = sm.fit(model, pts, nrm, r.T_B_template, b0, sp, tree=tree)
        except sm.FitError as exc:
            info["reason"] = str(exc)
        else:
            shift = float(np.linalg.norm(f.point_B - r.template_point_B))
            info.update(start=body, coefficients=f.coefficients, n_pairs=f.n_pairs, rms_m=f.rms_m,
                        shift_m=shift, T_B_P=f.T_B_P, vertices_B=f.vertices_B)
            if shift > sp.max_shift_m:
                info["reason"] = (f"the model's point is {shift * 1000:.0f} mm from the atlases' "
                                  f"(> {sp.max_shift_m * 1000:.0f}): kept the atlases'")
            else:
                info["used"] = True
                r.template_point_B = f.point_B
    info["elapsed_s"] = time.perf_counter() - t0
    r.info["shape_model"] = info
    r.info.setdefault("timings_s", {})["shape_model_s"] = info["elapsed_s"]
