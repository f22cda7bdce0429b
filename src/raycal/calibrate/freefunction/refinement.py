"""``refine(result)``: the free-function refinement of a calibration (``raycal calibrate
--model X+ff``), from the local field (:mod:`.field`, :mod:`.joint`) to the ``X+ff`` model."""
from __future__ import annotations

import numpy as np

from ...errors import InputError
from ...models.freefunction import FreeFunctionModel
from ...tables import build_tables, check_grid, closed_loop_error
from ..pose import refine_pose
from ..result import CalibrationResult
from .field import LocalField, fit_local_field, local_outliers
from .holdout import joint_cv_points, joint_cv_views
from .joint import joint_field
from .redundancy import effective_sigma0
from .views import predict, view_arrays

#: the joint field's candidate RBF spacings, as divisors of the image's shorter side (chosen by
#: point-wise held-out error, then gated by whole held-out views)
SPACING_DIVISORS = (6.0, 10.0, 16.0, 24.0)


def refine(result, obs=None, *, method="joint", threshold_px=0.01, n=None, step=None, basis="svd",
           passes=3, folds=5, seed=0, guard=True):
    """The free-function refinement of a calibration (001 §4.4): local field from the residuals
    of ``result.model`` (chosen by held-out error, see :func:`fit_local_field`), tables (least
    memory within ``threshold_px`` of the field), the ``X+ff`` model, every view's pose
    re-estimated with it. ``passes`` > 1 repeats field estimation on the refined model's
    residuals (with the re-estimated poses) and accumulates the field. Returns a new
    :class:`~raycal.calibrate.result.CalibrationResult` whose σ̂0 is the refined fit's own
    (:mod:`.redundancy`, ``info["free_function"]["sigma0"]``; the base's in
    ``metadata["base_sigma0"]``; NaN for ``pulses``/``gp`` fields, not linearised there)."""
    if obs is None:
        obs = getattr(result, "observations", None) or getattr(result, "obs", None)
    if obs is None:
        raise InputError("free-function refinement needs the observations of the calibration")
    base = result.model
    if isinstance(base, FreeFunctionModel):
        base = base.base
    data = view_arrays(obs, result)
    poses = np.array(result.poses, dtype=np.float64)
    inliers = [np.asarray(m, bool) for m in result.inliers]
    w, h = base.image_size
    fields = []
    model = base
    lin_field = None            # the field σ̂0's redundancy is linearised for (.redundancy)
    info = {"passes": []}
    # poses of a plain least-squares calibration are pulled by the very local distortion the
    # refinement looks for (each view's pose absorbs part of it, so residuals disagree between
    # views); re-estimate every pose robustly (Huber + rejection) with the base model first, so
    # the residuals show the local field consistently
    for i, (X, q, cov) in enumerate(data):
        if np.all(np.isfinite(poses[i])):
            sol = refine_pose(base, X, q, poses[i, :3], poses[i, 3:], cov, robust=True)
            if np.all(np.isfinite(sol.g)):
                poses[i] = sol.g
    if method == "joint":
        # RBF spacing (= the field's length scale) by view-wise k-fold held-out error, against
        # the zero field
        nact = len([i for i in range(len(data)) if np.all(np.isfinite(poses[i]))])
        m0 = min(w, h)
        cands = [m0 / d for d in SPACING_DIVISORS]
        spacing, cv_tab = m0 / 10.0, []
        if guard and nact >= 6:
            # the scale by point-wise k-fold error at the calibration's coverage; then whether
            # the field helps at all by whole held-out views (poses from their own points)
            best = None
            for sp in cands:
                cp = joint_cv_points(base, data, poses, (w, h), sp, folds=3, seed=seed)
                cv_tab.append({"spacing": sp, "held_out_points_rms_px": cp})
                if best is None or cp < best[0]:
                    best = (cp, sp)
            spacing = best[1]
            cw, cn = joint_cv_views(base, data, poses, (w, h), folds=3, spacing=spacing)
            best = (cw, spacing, cn)
            info["cv_points"] = cv_tab
            info["cv_views"] = [{"spacing": spacing, "with_field_rms_px": cw, "without_rms_px": cn}]
        f, poses = joint_field(base, data, poses, (w, h), spacing=spacing)
        info["passes"].append({"method": "joint", "length": f.params["length"],
                               "noise2": f.params["noise2"], "amplitude2": f.params["amplitude2"]})
        if cv_tab and not best[0] < best[2]:
            f = LocalField("zero", np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
            info["passes"][-1]["method"] = "zero (held-out views not improved)"
        lin_field = f
        u2d, d2u, tinfo = build_tables(f, (w, h), threshold_px=threshold_px, basis=basis, n=n, step=step)
        model = FreeFunctionModel.wrap(base, u2d, d2u)
        for i, (X, q, cov) in enumerate(data):
            if np.all(np.isfinite(poses[i])):
                sol = refine_pose(model, X, q, poses[i, :3], poses[i, 3:], cov, robust=True)
                if np.all(np.isfinite(sol.g)):
                    poses[i] = sol.g
                    inliers[i] = np.asarray(sol.inliers[0], bool)
        passes = 0
    for p in range(max(0, passes)):
        U, R, S2, G = [], [], [], []
        for i, (X, q, cov) in enumerate(data):
            if not np.all(np.isfinite(poses[i])):
                continue
            Y = predict(base, poses[i], X)                # base pixels u (the FF domain)
            pred = Y if model is base else model.distort_pixels(Y)
            r = q - pred
            # every point with a finite residual: a robust initial calibration rejects exactly
            # the points of strong local distortion; outliers are screened below by local
            # consistency instead
            ok = np.all(np.isfinite(r), 1) & np.all(np.isfinite(Y), 1)
            U.append(Y[ok])
            R.append(r[ok])
            S2.append(np.full(int(ok.sum()), np.nan) if cov is None
                      else 0.5 * (cov[ok, 0, 0] + cov[ok, 1, 1]))
            G.append(np.full(int(ok.sum()), i))
        U, R, S2, G = (np.concatenate(a) for a in (U, R, S2, G))
        keep = local_outliers(U, R) == 0
        U, R, S2, G = U[keep], R[keep], S2[keep], G[keep]
        s2 = None if np.any(~np.isfinite(S2)) else S2
        f = fit_local_field(U, R, (w, h), s2, G, method=method, folds=folds, seed=seed)
        info["passes"].append({"method": f.method, **{k: v for k, v in f.params.items()
                                                        if isinstance(v, float)},
                               "cv_mse": f.cv_error, "points": int(len(U)),
                               "rms_before_px": float(np.sqrt(np.mean(np.sum(R ** 2, 1))))})
        if f.method == "zero" and fields:
            break
        fields.append(f)

        def total(qq, _fs=tuple(fields), _prev=model):
            out = np.zeros(np.shape(qq))
            for ff in _fs:
                out = out + ff(qq)
            return out

        class _Sum:
            def __call__(self, qq, _fs=tuple(fields)):
                return total(qq)

            def grid(self, xs, ys, _fs=tuple(fields)):
                return sum(ff.grid(xs, ys) for ff in _fs)

        u2d, d2u, tinfo = build_tables(_Sum(), (w, h), threshold_px=threshold_px, basis=basis,
                                       n=n, step=step)
        model = FreeFunctionModel.wrap(base, u2d, d2u)
        for i, (X, q, cov) in enumerate(data):
            if not np.all(np.isfinite(poses[i])):
                continue
            sol = refine_pose(model, X, q, poses[i, :3], poses[i, 3:], cov, robust=True)
            if np.all(np.isfinite(sol.g)):
                poses[i] = sol.g
                inliers[i] = np.asarray(sol.inliers[0], bool)
    if method != "joint" and all(fl.method == "zero" for fl in fields):
        lin_field = LocalField("zero", np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    # final residuals and statistics
    residuals, vr = [], np.full(len(data), np.nan)
    ssq, n_in, n_all = 0.0, 0, 0
    for i, (X, q, cov) in enumerate(data):
        n_all += len(q)
        if not np.all(np.isfinite(poses[i])):
            residuals.append(np.full((len(q), 2), np.nan))
            inliers[i] = np.zeros(len(q), bool)
            continue
        r = q - predict(model, poses[i], X)
        inl = inliers[i] & np.all(np.isfinite(r), 1)
        inliers[i] = inl
        residuals.append(r)
        if inl.any():
            vr[i] = float(np.sqrt(np.mean(np.sum(r[inl] ** 2, 1))))
            ssq += float(np.sum(r[inl] ** 2))
            n_in += int(inl.sum())
    rms = float(np.sqrt(ssq / max(n_in, 1)))
    loop = closed_loop_error(model.u2d, model.d2u, check_grid(w, h, max(1.0, min(w, h) / 200)))
    info.update({"tables": tinfo, "closed_loop_max_px": loop["max"], "base_rms_px": float(result.rms_px)})
    model.metadata = dict(base.metadata, rms_px=rms, points=n_in, outliers=n_all - n_in,
                          views=int(np.sum(np.all(np.isfinite(poses), 1))),
                          free_function={k: v for k, v in info.items() if k != "passes"}
                          | {"field": info["passes"][-1]["method"]},
                          tool="raycal calibrate")
    # the refined fit's own σ̂0: its weighted residuals over its effective redundancy (the
    # field's effective parameters subtracted); not the base model's
    from ...targets.warp import N_PARAMS
    warp = base.metadata.get("warp") or {}
    n_warp = N_PARAMS * sum(1 for v in warp.values() if isinstance(v, dict) and v.get("estimated"))
    own = effective_sigma0(base, lin_field, data, poses, inliers, residuals, warp_params=n_warp)
    sigma0 = own["sigma0"] if own else float("nan")
    info["sigma0"] = own or {"sigma0": sigma0, "note": "σ̂0 not computed: the redundancy is "
                             "linearised for the joint field only (method='joint')"}
    model.metadata["sigma0"] = sigma0 if np.isfinite(sigma0) else None
    model.metadata["base_sigma0"] = float(getattr(result, "sigma0", float("nan")))
    model.metadata["redundancy"] = own["redundancy"] if own else None
    # the refined fit's residuals are of the nominal (or warped) board: the base's target-point
    # adjustment is the base's
    for k in ("target_sigma_mm", "target_points"):
        if k in model.metadata:
            model.metadata["base_" + k] = model.metadata.pop(k)
    kw = dict(model=model, poses=poses, residuals=residuals, inliers=inliers, rms_px=rms,
              n_points=n_in, n_outliers=n_all - n_in, converged=bool(result.converged),
              sigma0=sigma0, view_rms=vr,
              views_used=int(np.sum(np.all(np.isfinite(poses), 1))),
              pose_cov=None, sigma_known=bool(getattr(result, "sigma_known", False)),
              init_rms_px=float(result.rms_px), info=dict(getattr(result, "info", {}), free_function=info))
    return CalibrationResult(**kw)
