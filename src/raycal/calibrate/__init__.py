"""Pipelines that turn observations into models (parametric, generic surface, free-function, test stand).

:func:`calibrate` — any registered parametric model, end to end:

1. generic linear initialisation at any field of view (:mod:`.init`: OCamCalib-style polynomial
   back-projection with per-view poses from the radial constraint; planar and 3-D targets),
2. conversion to the requested model by fitting it to the initial rays,
3. robust pose of every view with that model (:mod:`.pose`),
4. joint refinement of intrinsics and poses in raycal's sparse LM (:mod:`raycal.solver`): Huber
   loss, iterative outlier rejection, whitening by ``cov_px``, fixed parameters, bounds; the
   residuals come from the model's formula at every point
   (:meth:`~raycal.models.base.CameraModel.unrestricted`, OpenCV's objective), and the corners the
   estimated model's valid domain leaves out are counted (:mod:`.domain`: ``outside_domain`` in
   the result, its metadata and JSON, and a warning),
5. covariance of the intrinsics (Schur complement; scaled by σ0² when σ is unknown); parameters
   the data cannot determine get σ = inf and are named (``result.undetermined``),
6. honesty checks (:mod:`.quality`): degenerate view geometry is refused before solving, and a
   clearly broken fit (too many points lost, RMS far above the corners' own scatter) raises
   :class:`~raycal.errors.DegenerateError` unless ``force=True`` (then ``metadata["fit_failure"]``
   records why).

Models that contain the distortion-free pinhole (OpenCV's family and others) also run steps 2–4
from the perspective start OpenCV uses (:mod:`.zhang`: homographies, principal point at the
image centre, no distortion); the better final fit of the two is kept (:func:`_best_fit`), so a
fit reaches at least the minimum OpenCV's procedure reaches and the generic start's basin does
not decide alone. The perspective start is refined first: where it converges to a fit that
explains the corners to their own scatter (:func:`_settled`), the generic start is not run. A model that contains a simpler registered one (``nests``: ``rational`` ⊃
``pinhole`` ⊃ …) also starts from that model's fit (:mod:`.nested`), so it never ends above it.

A name ending in ``+ff`` calibrates the base model and then applies the free-function refinement
(:mod:`raycal.calibrate.freefunction`) where the base model leaves systematic error (the
model-error test, :mod:`raycal.calibrate.freefunction.gate`).
"""
from __future__ import annotations

import numpy as np

from ..errors import DegenerateError, InputError, NotBuiltError
from ..geometry import so3
from . import reuse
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


def _min_views(obs) -> int:
    """Views a calibration needs: one view of a 3-D target determines intrinsics and pose (spatial
    resection with self-calibration, 001 §2.5); planar boards need three."""
    return 1 if obs.views and all(not obs.targets[v.target].planar for v in obs.views) else 3


def _expand(P, idx, V):
    """Poses of the views ``idx`` as a ``(V, 6)`` array (NaN for the others)."""
    out = np.full((V, 6), np.nan)
    out[idx] = P
    return out


def _refine(obs, data, used, m0, poses, free, *, loss, loss_scale, outlier_p, reject, max_iter,
            need=3, posed=False):
    """From one start ``(m0, poses)``: every used view's pose with ``m0`` (the start's own
    pose as a candidate; ``posed``: the start's finite poses as they are), then the joint
    refinement. Returns the solver's solution."""
    from .pose import estimate_poses
    from .problem import ReprojectionProblem
    from ..solver import solve
    # every used view's pose with m0 (the start's own pose as a candidate), refined jointly
    todo = used & ~np.all(np.isfinite(poses), axis=1) if posed else used.copy()
    if todo.any():
        poses, ok = estimate_poses(m0, data, todo, poses, ransac_skip_px=RANSAC_SKIP_PX)
        used &= ok | ~todo
    if used.sum() < need:
        raise DegenerateError(f"only {int(used.sum())} views could be posed; need at least {need}")
    _check_parallel(obs, poses, used)
    # the model's formula everywhere (OpenCV's objective); its domain applies to the result
    prob = ReprojectionProblem(m0.unrestricted(), data)
    lo, hi = m0.bounds()
    L0 = np.where(np.isfinite(poses), poses, 0.0)
    sol = solve(prob, m0.params, L0, free=free, bounds=(lo, hi), active=used, loss=loss,
                loss_scale=loss_scale, outlier_p=outlier_p, reject=reject, max_iter=max_iter,
                min_block_inliers=MIN_VIEW_POINTS)
    return sol


def _fit_rms(sol):
    """RMS of a solution's whitened residuals over its inliers (px when no ``cov_px``)."""
    n = sol.n_obs // 2
    ssq = sum(float(np.sum(w[m] ** 2)) for w, m, a in zip(sol.whitened_norm, sol.inliers, sol.active)
              if a)
    return float(np.sqrt(ssq / max(n, 1)))


def _best_fit(sols, k):
    """Index of the best of several fits of the same data. Plain least squares (``k`` None):
    fewest points left out (unprojectable or in a dropped view), then the smallest cost.
    With outlier rejection: the smallest truncated cost ``Σ min(|W r|², T²)`` over every point
    (a point left out costs ``T²``), ``T = k σ̂`` at the tightest fit's σ̂ (its inlier RMS per
    coordinate): the fits are compared on the same points and the same threshold."""
    per = []
    for s in sols:
        e2 = np.concatenate([np.where(a, w, np.nan) ** 2 if w is not None else np.full(len(m), np.nan)
                             for w, m, a in zip(s.whitened_norm, s.inliers, s.active)])
        per.append(e2)
    if k is None:
        keys = [(int(np.sum(~np.isfinite(e2))), float(np.nansum(e2))) for e2 in per]
        return min(range(len(sols)), key=lambda i: keys[i])
    sig = min(_fit_rms(s) for s in sols) / np.sqrt(2.0)
    T2 = (k * max(sig, 1e-12)) ** 2
    scores = [float(np.sum(np.minimum(np.where(np.isfinite(e2), e2, T2), T2))) for e2 in per]
    return int(np.argmin(scores))


def _free_mask(cls, m, fixed):
    """Mask of the estimated parameters of start model ``m`` (``fixed`` held); an unknown name
    in ``fixed`` is an :class:`InputError`."""
    names = m.names()
    bad = [f for f in fixed if f not in names]
    if bad:
        raise InputError(f"--fix {bad}: not parameters of {cls.kind} (parameters: {', '.join(names)})")
    return np.array([n not in fixed for n in names])


def _settled(sol, obs, data, used):
    """Whether a start's refined fit ``sol`` is one the other starts need not be tried for: it
    converged (the solver's own test), it is not a broken fit by the result's own checks
    (:func:`.quality.fit_failure`), and it explains the corners to their own scatter (inlier
    RMS per coordinate at most the detections' σ, :func:`.quality.detection_scatter`): another
    basin could then lower the cost by no more than the noise. Otherwise the next start runs."""
    from .quality import fit_failure
    if sol is None or isinstance(sol, Exception) or not sol.converged or sol.sigma_known:
        return False            # (whitened residuals have no pixel scatter to compare with)
    n_in = int(sum(int(m.sum()) for m, a in zip(sol.inliers, sol.active) if a))
    n_all = int(sum(len(q) for _, q, _ in data))
    rms, ref = _fit_rms(sol), _scatter(obs, used)
    if not (np.isfinite(ref) and rms / np.sqrt(2.0) <= ref):
        return False
    return fit_failure(rms_px=rms, n_points=n_in, n_all=n_all, image_size=obs.image_size,
                       sigma_ref=ref, sigma0=sol.sigma0, sigma_known=sol.sigma_known) is None


def _scatter(obs, used):
    """The detections' scatter of the used views (:func:`.quality.detection_scatter`; shared
    with a nested model's calibration: :mod:`.reuse`)."""
    from .quality import detection_scatter
    idx = np.flatnonzero(used)
    arrays = [a for i in idx for a in (np.asarray(obs.views[i].pixels, float),
                                        obs.object_points(obs.views[i]))]
    return reuse.once("detection_scatter", arrays, tuple(int(i) for i in idx),
                      lambda: detection_scatter(obs, idx))


def _resolve(model):
    from ..models import registry
    from ..models.base import CameraModel
    if isinstance(model, CameraModel):
        return type(model), model
    if isinstance(model, type):
        return model, None
    return registry.get(str(model)), None


def _refuse_broken(res, obs, name, force, excluded=0):
    """The broken-fit check (:func:`.quality.fit_failure`) of a result that did not come
    through the parametric solver (``X+ff``, the surface model): raise
    :class:`DegenerateError`, or with ``force`` keep the reason in ``metadata["fit_failure"]``.
    ``excluded``: corners outside the model's valid domain by design (a surface's tip mask,
    reported in its metadata), not counted as lost. Returns ``res``."""
    from .quality import detection_scatter, fit_failure
    failure = fit_failure(rms_px=res.rms_px, n_points=res.n_points,
                          n_all=res.n_points + res.n_outliers - excluded,
                          image_size=obs.image_size,
                          sigma_ref=detection_scatter(obs), sigma0=res.sigma0,
                          sigma_known=res.sigma_known)
    if failure and not force:
        raise DegenerateError(f"the {name} fit does not fit these data: {failure}; try "
                              "another model (e.g. --model auto) or check the detections "
                              "(--force / force=True keeps the broken fit)")
    res.model.metadata.pop("fit_failure", None)
    res.info.pop("fit_failure", None)
    if failure:
        res.model.metadata["fit_failure"] = res.info["fit_failure"] = failure
    res.fit_failure = failure
    return res


@reuse.scoped
def calibrate(obs, model, *, fixed=(), config=None, loss="huber", loss_scale=2.0, reject=True,
              outlier_p=1e-4, max_iter=200, ff_options=None, search_centre=True,
              force=False, warp="auto", target_sigma=None, snooping=True,
              image_fixed=False, flex="none") -> CalibrationResult:
    """Calibrate ``model`` (a registered name, a class, or an instance used as the initial guess)
    from :class:`~raycal.observations.Observations`.

    ``fixed``: parameter names held at their initial values. Raises :class:`DegenerateError`
    (fewer than 3 usable views, parallel boards, model unable to represent the camera),
    :class:`NotBuiltError` (model not implemented), :class:`InputError`; a view whose target
    points are collinear or coincident, or a fit that is clearly broken
    (:func:`.quality.fit_failure`), raises :class:`DegenerateError` — ``force=True`` returns the
    broken fit instead, with the reason in ``metadata["fit_failure"]``.

    ``warp``: ``"none"``, ``"paraboloid"`` or ``"auto"`` — the board warp of planar targets
    (:mod:`.warp`; ``metadata["warp"]``); ``target_sigma``: σ (m) of the target points to
    model (default: what the targets state, ``point_cov``/``point_sigma``; ``0``: none).
    ``snooping`` (with ``reject``): data snooping after the robust stage (:mod:`.snooping`), its
    report in ``info["snooping"]``. ``image_fixed``: estimate an error fixed in the image and
    shared by the views (:func:`.image_variance.apply_image_fixed`; ``metadata["image_fixed"]``),
    in σ̂0 and the covariance where the data determine it. ``flex``: ``"none"``, ``"quadratic"``,
    ``"cubic"`` or ``"auto"`` — the board's own out-of-plane shape in each view (:mod:`.flex`;
    ``metadata["flex"]``), its coefficients counted among the unknowns."""
    if image_fixed:
        from .image_variance import apply_image_fixed
        return apply_image_fixed(calibrate(
            obs, model, fixed=fixed, config=config, loss=loss, loss_scale=loss_scale,
            reject=reject, outlier_p=outlier_p, max_iter=max_iter, ff_options=ff_options,
            search_centre=search_centre, force=force, warp=warp, target_sigma=target_sigma,
            snooping=snooping, flex=flex))
    if isinstance(model, str) and model.endswith("+ff"):
        from . import freefunction as ff
        # the base model may leave a systematic misfit (that is what the refinement is for):
        # the verdict is on the refined result. The refinement fits the nominal (or warped)
        # board's residuals: a base fit on adjusted target points (another datum and scale)
        # would not be the start its field and poses are estimated from
        if target_sigma:
            raise InputError(f"{model}: the free-function refinement works on the nominal (or "
                             "warped) board; a target-point σ cannot be combined with it "
                             "(drop --target-sigma or the +ff)")
        if flex != "none":
            raise InputError(f"{model}: the free-function refinement works on the nominal (or "
                             "warped) board; the per-view flex cannot be combined with "
                             "it (drop --flex or the +ff)")
        base = calibrate(obs, model[:-3], fixed=fixed, config=config, loss=loss,
                         loss_scale=loss_scale, reject=reject, outlier_p=outlier_p, max_iter=max_iter,
                         force=True, warp=warp, target_sigma=0.0, snooping=snooping)
        res = ff.refine_if_systematic(base, **(ff_options or {}))
        if res.observations is None:        # views named by image in summaries
            res.observations = obs
        _refuse_broken(res, obs, model, force)
        res.undetermined = res.undetermined or list(base.undetermined)
        res.n_unprojectable = int(sum(int((~np.all(np.isfinite(r), axis=1)).sum())
                                      for r, P in zip(res.residuals, res.poses)
                                      if np.all(np.isfinite(P))))
        return res
    from .init import fit_model_to_rays, generic_init
    from .quality import check_view_geometry, fit_failure
    from .zhang import perspective_start
    from ..solver.loss import chi2_quantile

    cls, start = _resolve(model)
    if cls.kind == "surface" and start is None:
        from .surface import calibrate_surface, parse_config
        res = calibrate_surface(obs, config=config, loss=loss, loss_scale=loss_scale,
                                reject=reject, outlier_p=outlier_p, fixed=fixed,
                                parametric=calibrate)
        # the thesis pipeline is the thesis's procedure reproduced, views its incremental loop
        # cannot pose included (reported in info["unposed"]): its result is returned as it is
        if parse_config(config)["method"] == "thesis":
            return res
        masked = 0
        if res.model.mask is not None:      # the corners inside a cone's tip mask (.surface.tip)
            q = np.concatenate([np.asarray(v.pixels, float) for v in obs.views])
            masked = int((~np.all(np.isfinite(res.model.backproject(q)), 1)).sum())
        return _refuse_broken(res, obs, "surface", force, excluded=masked)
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
    need = _min_views(obs)
    if used.sum() < need:
        raise DegenerateError(f"only {int(used.sum())} views have ≥ {MIN_VIEW_POINTS} points; "
                              f"calibration needs at least {need} views of the target")
    check_view_geometry(obs, used)
    info = {}
    opts = dict(loss=loss, loss_scale=loss_scale, outlier_p=outlier_p, reject=reject,
                max_iter=max_iter, need=need)
    early = {}                  # start label → its fit, refined before the other starts ran
    if start is None:
        idx = np.flatnonzero(used)
        views = [(data[i][0], data[i][1]) for i in idx]
        starts, err = [], None
        # the perspective (Zhang) start OpenCV descends from: a model started only from the
        # generic rays can end in another basin (or not be able to take them at all)
        ps = perspective_start(cls, views, obs.image_size, config=config, fixed=fixed)
        if ps is not None:
            ps = (ps[0], _expand(ps[1], idx, V), ps[2], "perspective")
            try:
                early["perspective"] = _refine(obs, data, used.copy(), ps[0], ps[1],
                                               _free_mask(cls, ps[0], fixed), posed=True, **opts)
            except DegenerateError as e:   # reported in the starts' order below
                early["perspective"] = e
        # the generic start: the fallback where the perspective one does not converge to a fit
        # (a model of the perspective family whose Zhang start converges needs no second start)
        if not _settled(early.get("perspective"), obs, data, used):
            try:
                # (shared with a nested model's calibration of the same views: .reuse)
                poly, P = reuse.once("generic_init", [a for v in views for a in v],
                                     (tuple(obs.image_size), bool(search_centre)),
                                     lambda: generic_init(views, obs.image_size,
                                                          search_centre=search_centre))
                q_all = np.concatenate([data[i][1] for i in idx])
                m0, init_rms = fit_model_to_rays(cls, obs.image_size, q_all, poly.rays(q_all),
                                                 centre=poly.c, focal=poly.focal_px,
                                                 config=config, fixed=fixed)
                starts.append((m0, _expand(P, idx, V), init_rms, "generic"))
                info["init_centre"] = poly.c.tolist()
                info["init_focal_px"] = float(poly.focal_px)
            except DegenerateError as e:
                err = e
        if ps is not None:
            starts.append(ps)
        if cls.nests and not fixed and not config:
            # the fit of the model this one contains: a richer model ends at least as low
            from .nested import nested_start
            ns = nested_start(cls, obs, calibrate, loss=loss, loss_scale=loss_scale,
                              reject=reject, outlier_p=outlier_p, max_iter=max_iter)
            if ns is not None:
                starts.append(ns + (float("nan"), "nested"))
        if not starts:
            raise err
    else:
        starts = [(start.copy(), np.full((V, 6), np.nan), float("nan"), "given")]
    names = starts[0][0].names()
    free = _free_mask(cls, starts[0][0], fixed)
    k_out = float(np.sqrt(chi2_quantile(1.0 - outlier_p, 2)))
    fits, err = [], None
    from ..progress import track
    for m_s, P_s, rms_s, label in track(starts, desc=f"calibrate {cls.kind} (starts)"):
        try:
            sol_s = early[label] if label in early else _refine(
                obs, data, used.copy(), m_s, P_s, free, posed=label in ("perspective", "nested"),
                **opts)
            if isinstance(sol_s, DegenerateError):
                raise sol_s
        except DegenerateError as e:       # the first start's reason is the one reported
            err = err or e
            continue
        fits.append((sol_s, m_s, rms_s, label))
    if not fits:
        raise err
    pick = _best_fit([f[0] for f in fits], k_out if reject else None)
    sol, m0, init_rms, label = fits[pick]
    info["start"] = label
    info["starts_whitened_rms"] = {f[3]: _fit_rms(f[0]) for f in fits}
    after_warp = None
    if reject and snooping:
        # gross errors by tests on standardised residuals, after the robust stage, of the final
        # model (warp included: its redundancy); before the target-point adjustment
        from .snooping import describe, snoop

        def after_warp(problem, s, fr, bounds):
            s, sn = snoop(problem, s, free=fr, bounds=bounds, min_view_points=MIN_VIEW_POINTS)
            info["snooping"] = describe(sn, obs)
            return s
    # imperfect targets: board warp and uncertain target points (.warp)
    from .flex import flex_stage
    from .target_variance import estimate_target_sigma
    from .warp import refine_targets
    sol, targets_report = refine_targets(obs, data, sol, m0.unrestricted(), free, warp=warp,
                                         target_sigma=target_sigma, loss=loss,
                                         loss_scale=loss_scale, outlier_p=outlier_p,
                                         reject=reject, max_iter=max_iter,
                                         estimate_sigma=estimate_target_sigma,
                                         after_warp=after_warp, flex=flex,
                                         flex_stage=flex_stage)
    if sol.active.sum() < need:
        raise DegenerateError(f"fewer than {need} views remain after outlier rejection; the model does "
                              f"not fit these data ({cls.kind})")
    m = m0.with_params(sol.g, covariance=sol.cov_global)
    residuals, inliers, vr = [], [], np.full(V, np.nan)
    n_in = 0
    n_all = 0
    n_unproj = 0
    ssq = 0.0
    for i in range(V):
        X, q, _ = data[i]
        n_all += len(q)
        if sol.active[i]:
            r = sol.residuals[i]
            fin = np.all(np.isfinite(r), axis=1)
            n_unproj += int((~fin).sum())
            inl = sol.inliers[i] & fin
            vr[i] = float(np.sqrt(np.mean(np.sum(r[inl] ** 2, 1)))) if inl.any() else np.nan
            ssq += float(np.sum(r[inl] ** 2))
            n_in += int(inl.sum())
        else:
            r = np.full((len(q), 2), np.nan)
            inl = np.zeros(len(q), bool)
        residuals.append(r)
        inliers.append(inl)
    rms = float(np.sqrt(ssq / n_in)) if n_in else float("nan")
    from .domain import outside_domain, warning as domain_warning
    n_outside = int(outside_domain(m, data, sol.L, sol.active, residuals).sum())
    undetermined = [names[j] for j in sol.undetermined]
    failure = fit_failure(rms_px=rms, n_points=n_in, n_all=n_all, image_size=obs.image_size,
                          sigma_ref=_scatter(obs, used), sigma0=sol.sigma0,
                          sigma_known=sol.sigma_known)
    if failure and not force:
        raise DegenerateError(f"the {cls.kind} fit does not fit these data: {failure}; try "
                              "another model (e.g. --model auto) or check the detections "
                              "(--force / force=True keeps the broken fit)")
    m.metadata = dict(m.metadata, rms_px=rms if n_in else None, views=int(sol.active.sum()), points=n_in,
                      outliers=n_all - n_in, unprojectable=n_unproj, outside_domain=n_outside,
                      sigma0=sol.sigma0,
                      undetermined=undetermined, tool="raycal calibrate",
                      redundancy=int(2 * n_in - int(free.sum()) - 6 * int(sol.active.sum())
                                     - targets_report["extra_params"]),
                      warp=targets_report["warp"])
    if "flex" in targets_report:
        m.metadata["flex"] = targets_report["flex"]
        info["flex"] = targets_report["flex"]
    if targets_report["target_points"] is not None:
        m.metadata["target_points"] = targets_report["target_points"]
    if targets_report.get("target_sigma") is not None:
        m.metadata["target_sigma_mm"] = targets_report["target_sigma"]
    info["warp"] = targets_report["warp"]
    if "snooping" in info:
        m.metadata["snooping"] = {k: info["snooping"][k] for k in (
            "test", "alpha", "critical", "sigma0", "rejected_points", "rejected_views")}
    if m.covariance is not None:
        from ..analysis.statistics import report
        st = report(m)
        m.metadata["statistics"] = {k: st[k] for k in ("alpha", "t_quantile", "high_correlations",
                                                      "insignificant")}
    if failure:
        m.metadata["fit_failure"] = failure
        info["fit_failure"] = failure
    info["outside_domain"] = n_outside
    if n_outside:
        info["domain_warning"] = domain_warning(n_outside, n_in, cls.kind)
    info["history"] = sol.history
    if sol.message:
        info["note"] = sol.message
    info["iterations"] = sol.iterations
    return CalibrationResult(model=m, poses=sol.L, residuals=residuals, inliers=inliers, rms_px=rms,
                             n_points=n_in, n_outliers=n_all - n_in, converged=sol.converged,
                             sigma0=sol.sigma0, view_rms=vr, views_used=int(sol.active.sum()),
                             pose_cov=sol.cov_local, sigma_known=sol.sigma_known,
                             init_rms_px=init_rms, info=info, observations=obs,
                             n_unprojectable=n_unproj, undetermined=undetermined,
                             fit_failure=failure, n_outside_domain=n_outside,
                             target_adjustment=getattr(sol, "target_adjustment", None))


__all__ = ["calibrate", "CalibrationResult"]
