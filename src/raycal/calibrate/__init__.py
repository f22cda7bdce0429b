"""Pipelines that turn observations into models (parametric, generic surface, free-function, test stand).

:func:`calibrate` — any registered parametric model, end to end:

1. generic linear initialisation at any field of view (:mod:`.init`: OCamCalib-style polynomial
   back-projection with per-view poses from the radial constraint; planar and 3-D targets),
2. conversion to the requested model by fitting it to the initial rays,
3. robust pose of every view with that model (:mod:`.pose`),
4. joint refinement of intrinsics and poses in raycal's sparse LM (:mod:`raycal.solver`): Huber
   loss, iterative outlier rejection, whitening by ``cov_px``, fixed parameters, bounds,
5. covariance of the intrinsics (Schur complement; scaled by σ0² when σ is unknown).

A name ending in ``+ff`` calibrates the base model and then applies the free-function refinement
(:mod:`raycal.calibrate.freefunction`).
"""
from __future__ import annotations

import importlib

import numpy as np

from ..errors import DegenerateError, InputError, NotBuiltError
from ..geometry import so3
from .result import CalibrationResult

MIN_VIEW_POINTS = 6
#: a view's start pose needs no RANSAC when a plain PnP hypothesis or the linear initialisation
#: explains half its points to this many pixels (the joint refinement starts from it anyway)
RANSAC_SKIP_PX = 1.0


def _view_data(obs):
    out = []
    for v in obs.views:
        X = obs.object_points(v)
        out.append((X, np.asarray(v.pixels, float), v.cov_px))
    return out


def _check_parallel(obs, poses, used, min_deg=2.0):
    """All planar boards (nearly) parallel ⇒ focal length and distortion are not separable."""
    from .init import plane_frame
    normals = []
    for i in np.flatnonzero(used):
        X = obs.object_points(obs.views[i])
        pf = plane_frame(X)
        if pf is None:
            return
        n = so3.exp(poses[i, :3]) @ pf[1][:, 2]
        normals.append(n)
    if len(normals) < 2:
        return
    Nrm = np.array(normals)
    cosmax = np.abs(Nrm @ Nrm.T)
    if np.min(cosmax) > np.cos(np.radians(min_deg)):
        raise DegenerateError(f"all {len(normals)} boards are parallel to within {min_deg}°; "
                              "tilt the board between views (±20–45°) so intrinsics are determined")


def _resolve(model):
    from ..models import registry
    from ..models.base import CameraModel
    if isinstance(model, CameraModel):
        return type(model), model
    if isinstance(model, type):
        return model, None
    return registry.get(str(model)), None


def calibrate(obs, model, *, fixed=(), config=None, loss="huber", loss_scale=2.0, reject=True,
              outlier_p=1e-4, max_iter=200, ff_options=None, search_centre=True) -> CalibrationResult:
    """Calibrate ``model`` (a registered name, a class, or an instance used as the initial guess)
    from :class:`~raycal.observations.Observations`.

    ``fixed``: parameter names held at their initial values. Raises :class:`DegenerateError`
    (fewer than 3 usable views, parallel boards, model unable to represent the camera),
    :class:`NotBuiltError` (model not implemented), :class:`InputError`."""
    if isinstance(model, str) and model.endswith("+ff"):
        try:
            ff = importlib.import_module("raycal.calibrate.freefunction")
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("raycal.calibrate.freefunction"):
                raise NotBuiltError(f"model {model!r}: the free-function refinement is not built yet "
                                    "in this raycal version") from None
            raise
        base = calibrate(obs, model[:-3], fixed=fixed, config=config, loss=loss,
                         loss_scale=loss_scale, reject=reject, outlier_p=outlier_p, max_iter=max_iter)
        return ff.refine(base, **(ff_options or {}))
    from .init import fit_model_to_rays, generic_init
    from .pose import estimate_pose
    from .problem import ReprojectionProblem
    from ..solver import solve

    cls, start = _resolve(model)
    if cls.kind == "surface" and start is None:
        from .surface import calibrate_surface
        return calibrate_surface(obs, config=config, loss=loss, loss_scale=loss_scale,
                                 reject=reject, outlier_p=outlier_p, fixed=fixed)
    if not cls.estimable:
        raise InputError(f"model {cls.kind!r} is a simulated ground-truth camera, not a model to "
                         "estimate; choose a camera model such as kannala-brandt, mei or scaramuzza")
    if config:
        unknown = sorted(set(config) - set(cls.default_config()))
        if unknown:
            raise InputError(f"model {cls.kind!r} has no setting {unknown}; its settings: "
                             f"{sorted(cls.default_config()) or 'none'}")
    data = _view_data(obs)
    V = len(data)
    if V == 0:
        raise InputError("the observations hold no views; detect a target in some images first")
    used = np.array([len(X) >= MIN_VIEW_POINTS for X, _, _ in data])
    if used.sum() < 3:
        raise DegenerateError(f"only {int(used.sum())} views have ≥ {MIN_VIEW_POINTS} points; "
                              "calibration needs at least 3 views of the target")
    poses = np.full((V, 6), np.nan)
    info = {}
    if start is None:
        idx = np.flatnonzero(used)
        poly, P = generic_init([(data[i][0], data[i][1]) for i in idx], obs.image_size,
                               search_centre=search_centre)
        poses[idx] = P
        q_all = np.concatenate([data[i][1] for i in idx])
        d_all = poly.rays(q_all)
        m0, init_rms = fit_model_to_rays(cls, obs.image_size, q_all, d_all, centre=poly.c,
                                         focal=poly.focal_px, config=config, fixed=fixed)
        info["init_centre"] = poly.c.tolist()
        info["init_focal_px"] = float(poly.focal_px)
    else:
        m0 = start.copy()
        init_rms = float("nan")
    names = m0.names()
    bad = [f for f in fixed if f not in names]
    if bad:
        raise InputError(f"--fix {bad}: not parameters of {cls.kind} (parameters: {', '.join(names)})")
    # poses with the converted model (fall back to the linear ones)
    for i in np.flatnonzero(used):
        X, q, cov = data[i]
        try:
            pose, inl, _ = estimate_pose(m0, X, q, cov, candidates=[poses[i]],
                                         ransac_skip_px=RANSAC_SKIP_PX)
            if np.all(np.isfinite(pose)):
                poses[i] = pose
        except (DegenerateError, np.linalg.LinAlgError):
            pass
        if not np.all(np.isfinite(poses[i])):
            used[i] = False
    if used.sum() < 3:
        raise DegenerateError(f"only {int(used.sum())} views could be posed; need at least 3")
    _check_parallel(obs, poses, used)
    prob = ReprojectionProblem(m0, data)
    free = np.array([n not in fixed for n in names])
    lo, hi = m0.bounds()
    L0 = np.where(np.isfinite(poses), poses, 0.0)
    sol = solve(prob, m0.params, L0, free=free, bounds=(lo, hi), active=used, loss=loss,
                loss_scale=loss_scale, outlier_p=outlier_p, reject=reject, max_iter=max_iter,
                min_block_inliers=MIN_VIEW_POINTS)
    if sol.active.sum() < 3:
        raise DegenerateError("fewer than 3 views remain after outlier rejection; the model does "
                              f"not fit these data ({cls.kind})")
    m = m0.with_params(sol.g, covariance=sol.cov_global)
    residuals, inliers, vr = [], [], np.full(V, np.nan)
    n_in = 0
    n_all = 0
    ssq = 0.0
    for i in range(V):
        X, q, _ = data[i]
        n_all += len(q)
        if sol.active[i]:
            r = sol.residuals[i]
            inl = sol.inliers[i] & np.all(np.isfinite(r), axis=1)
            vr[i] = float(np.sqrt(np.mean(np.sum(r[inl] ** 2, 1)))) if inl.any() else np.nan
            ssq += float(np.sum(r[inl] ** 2))
            n_in += int(inl.sum())
        else:
            r = np.full((len(q), 2), np.nan)
            inl = np.zeros(len(q), bool)
        residuals.append(r)
        inliers.append(inl)
    rms = float(np.sqrt(ssq / max(n_in, 1)))
    m.metadata = dict(m.metadata, rms_px=rms, views=int(sol.active.sum()), points=n_in,
                      outliers=n_all - n_in, sigma0=sol.sigma0, tool="raycal calibrate")
    info["history"] = sol.history
    if sol.message:
        info["note"] = sol.message
    info["iterations"] = sol.iterations
    return CalibrationResult(model=m, poses=sol.L, residuals=residuals, inliers=inliers, rms_px=rms,
                             n_points=n_in, n_outliers=n_all - n_in, converged=sol.converged,
                             sigma0=sol.sigma0, view_rms=vr, views_used=int(sol.active.sum()),
                             pose_cov=sol.cov_local, sigma_known=sol.sigma_known,
                             init_rms_px=init_rms, info=info, observations=obs)


__all__ = ["calibrate", "CalibrationResult"]
