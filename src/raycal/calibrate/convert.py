"""Converting a camera model into another model (``raycal convert``).

The source model is a ray oracle: pixels on a grid over its valid image region (or a given
rectangle) are back-projected, and the target is fitted to those rays.

* ``surface``: the surface model of 000 §4.1 (:meth:`SurfaceModel.from_model`): data spacing
  ``d_d`` and an ``(n_u, n_v)`` control grid (defaults: ``d_d ≈ max(w, h)/36`` and 6 control
  points fewer than data points per axis, the thesis's ≈30 control points for 1024 px, L3124).
* any other registered model: least squares on the reprojection error of points on the source
  rays (10 m from the source's caustic centre, so non-central sources are handled), started by the
  generic ray fit of :mod:`raycal.calibrate.init` (several focal starts) and refined by
  ``scipy.optimize.least_squares`` with the target's analytic parameter Jacobians.

The reported errors are measured on a second, offset pixel grid (not the fitting samples):
``rms_px`` is the per-point RMS reprojection error (CONVENTIONS §1), ``max_px`` the largest.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import DegenerateError, InputError
from ..geometry import plucker


def _grid_in(region, step, offset=0.0):
    x0, y0, x1, y1 = region
    xs = np.arange(x0 + offset, x1 + 1e-9, step)
    ys = np.arange(y0 + offset, y1 + 1e-9, step)
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X.ravel(), Y.ravel()], -1)


def _points_on_rays(L, centre, dist=10.0):
    """Points ``dist`` from ``centre`` along lines ``L`` (forward)."""
    F, d = plucker.foot_point(L), L[:, :3]
    b = np.sum((F - centre) * d, -1)
    c = np.sum((F - centre) ** 2, -1) - dist ** 2
    return F + (-b + np.sqrt(np.maximum(b * b - c, 0.0)))[:, None] * d


def samples(source, region, n_target=4000, offset=0.0):
    """Valid pixels on a regular grid over ``region`` (about ``n_target`` of them), their rays and
    points 10 m along them."""
    x0, y0, x1, y1 = region
    step = max(1.0, math.sqrt((x1 - x0) * (y1 - y0) / n_target))
    q = _grid_in(region, step, offset * step)
    L = source.backproject(q)
    ok = np.all(np.isfinite(L), -1)
    if ok.sum() < 20:
        raise InputError(f"convert: the source model has only {ok.sum()} valid pixels in region "
                         f"{list(region)}; choose a region the camera sees")
    q, L = q[ok], L[ok]
    C = plucker.closest_point(L) if not source.central else np.zeros(3)
    if not np.all(np.isfinite(C)):
        C = np.zeros(3)
    return q, L, _points_on_rays(L, C)


def errors(target, q, P):
    r = target.project(P) - q
    e = np.linalg.norm(r, axis=-1)
    if not np.all(np.isfinite(e)):
        bad = int(np.sum(~np.isfinite(e)))
        raise DegenerateError(f"convert: the fitted {target.kind} model cannot project {bad} of "
                              f"{len(e)} check points; it does not cover this camera's field of view")
    return float(np.sqrt(np.mean(e ** 2))), float(e.max())


def _fit_parametric(cls, source, region):
    from scipy.optimize import least_squares

    from .init import fit_model_to_rays
    q, L, P = samples(source, region)
    w, h = source.image_size
    c = source.project(np.array([[0.0, 0.0, 1.0]]))[0]
    if not np.all(np.isfinite(c)):
        c = np.array([(w - 1) / 2, (h - 1) / 2])
    q1 = source.project(np.array([[0.02, 0.0, 1.0]]))[0]
    f = float(np.linalg.norm(q1 - c) / 0.02) if np.all(np.isfinite(q1)) else 0.5 * max(w, h)
    dirs = P / np.linalg.norm(P, axis=-1, keepdims=True)
    m, _ = fit_model_to_rays(cls, (w, h), q, dirs, centre=c, focal=f)
    lo, hi = m.bounds()
    x0 = np.clip(m.params, lo, hi)

    def res(p):
        r = m.with_params(p).project(P) - q
        return np.nan_to_num(r, nan=1e6).ravel()

    def jac(p):
        _, _, Jt = m.with_params(p).project(P, jacobians=True)
        return np.nan_to_num(Jt).reshape(-1, len(p))

    sol = least_squares(res, x0, jac=jac, bounds=(lo, hi), x_scale="jac", method="trf",
                        max_nfev=200)
    fitted = m.with_params(sol.x)
    fitted.metadata = dict(fitted.metadata, converted_from=source.kind)
    return fitted


def convert(source, to: str, region=None, spacing=None, control=None):
    """Fit model ``to`` to ``source``; returns ``(model, {"rms_px", "max_px"})``.

    ``region`` ``(x0, y0, x1, y1)`` pixels (default: the source's valid bounding box);
    ``spacing``, ``control = (n_u, n_v)`` only for ``surface``."""
    from ..models import registry
    from ..models.surface import SurfaceModel, valid_bounding_box
    cls = registry.get(to)
    w, h = source.image_size
    if region is None:
        region = valid_bounding_box(source)
    x0, y0, x1, y1 = (float(v) for v in region)
    if not (x1 > x0 and y1 > y0):
        raise InputError(f"convert: --region {list(region)} must have X1 > X0 and Y1 > Y0")
    region = (x0, y0, x1, y1)
    if cls is SurfaceModel:
        d = float(spacing) if spacing else float(max(8, round(max(w, h) / 36)))
        xs, ys = SurfaceModel.data_grid(region, d)
        if control is None:
            control = (max(4, len(xs) - 6), max(4, len(ys) - 6))
        nu, nv = (int(c) for c in control)
        model = SurfaceModel.from_model(source, region=region, spacing=d, control=(nv, nu))
    else:
        if spacing is not None or control is not None:
            raise InputError("convert: --spacing and --control apply only to --to surface")
        model = _fit_parametric(cls, source, region)
    q, _, P = samples(source, region, n_target=6000, offset=0.37)
    rms, mx = errors(model, q, P)
    model.metadata = dict(model.metadata, convert_rms_px=rms, convert_max_px=mx)
    return model, {"model": model.kind, "rms_px": rms, "max_px": mx}
