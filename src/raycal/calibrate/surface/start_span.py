"""The parametric start's directions in the surface's control-point space (issue 12): what the
covariance of the surface *shrunk toward its start* needs (:mod:`.ba`, ``set_start_span``).

The start surface is the start model (fitted to the same corners) converted to the grid,
``c_s = f(k̂)``; the prior of :mod:`.shrinkage` (and that of the unsupported control points)
is centred on it, so the start's own scatter over noise draws reaches the estimate where the
prior holds it. To first order that scatter lies in the span of ``∂c/∂k`` (the conversion
differentiated with respect to the start's estimated parameters, central differences at a
tenth of each parameter's σ) and, because the surface's gauge holds the reference view's
rotation while the start's frame is fixed by its own optical axis, of the infinitesimal
rotations of every control point (``δd = ω × d``, ``δm = ω × m``). Only this span is computed
here; its weight (the start's information) is the data's own normal matrix projected onto it
(:func:`.ba.start_aware_covariance`), which is the start's normal matrix when the start model
is nested in the surface (a central parametric model is, to the grid's representation error).
"""
from __future__ import annotations

import numpy as np

#: central-difference step of each start parameter, in units of its standard error
STEP_SIGMA = 0.1


def start_span(pm, surf0, central=True):
    """``(F (nv·nu·6, k), names)``: the derivatives of the start surface's control coordinates
    with respect to ``pm``'s estimated parameters (those with a finite, positive variance in
    ``pm.covariance``; every parameter when it has none) and the three frame rotations;
    ``surf0``: ``pm`` converted to the grid (:meth:`SurfaceModel.from_model`), whose region,
    spacing and control grid are reused. ``central``: the moments' rows are zero (a central
    surface holds them at 0). Raises ``ValueError`` when ``pm`` has no parameter vector or its
    conversion cannot be differentiated (``InputError`` when a perturbed start cannot be
    converted to the grid)."""
    from ...models.surface import SurfaceModel
    p0 = np.asarray(getattr(pm, "params", None), float)
    if p0.ndim != 1 or p0.size == 0 or not hasattr(pm, "with_params"):
        raise ValueError(f"start model {getattr(pm, 'kind', pm)!r} has no parameter vector")
    cov = getattr(pm, "covariance", None)
    if cov is not None and np.shape(cov) == (p0.size, p0.size):
        sd = np.sqrt(np.where(np.diag(cov) > 0, np.diag(cov), np.nan))
        est = np.flatnonzero(np.isfinite(sd) & (sd > 0))
        step = STEP_SIGMA * sd
    else:
        est = np.arange(p0.size)
        step = 1e-6 * np.maximum(np.abs(p0), 1.0)
    cfg = surf0.config
    # the mask as the pipeline's start surface (a data grid with invalid rays needs one)
    kw = dict(region=surf0.region, spacing=float(cfg["spacing"]),
              control=tuple(int(c) for c in cfg["control"]),
              mask_step=float(cfg.get("mask_step") or 2.0))
    cols, names = [], []
    for j in est:
        h = float(step[j])
        dp = np.zeros_like(p0)
        dp[j] = h
        cp = SurfaceModel.from_model(pm.with_params(p0 + dp), **kw).ctrl.reshape(-1, 6)
        cm = SurfaceModel.from_model(pm.with_params(p0 - dp), **kw).ctrl.reshape(-1, 6)
        cols.append(((cp - cm) / (2 * h)).reshape(-1))
        names.append(pm.names()[j])
    c0 = np.asarray(surf0.ctrl, float).reshape(-1, 6)
    for a in range(3):
        w = np.zeros(3)
        w[a] = 1.0
        cols.append(np.concatenate([np.cross(w, c0[:, :3]), np.cross(w, c0[:, 3:])], 1).ravel())
        names.append(f"frame rotation {'xyz'[a]}")
    F = np.stack(cols, 1)
    if central:
        F.reshape(-1, 6, F.shape[1])[:, 3:, :] = 0.0
    if not np.all(np.isfinite(F)):
        raise ValueError("the start model's conversion to the grid is not differentiable here")
    return F, names


__all__ = ["start_span", "STEP_SIGMA"]
