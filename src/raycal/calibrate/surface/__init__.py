"""Generic calibration: the surface model (000 ch. 4) calibrated directly from board views
(issue 12, the default path beyond the thesis's pipeline).

1. a robust parametric start: each of ``init`` (default kannala-brandt, scaramuzza, mei) is
   calibrated with :func:`raycal.calibrate.calibrate` (failures are skipped, all failing is an
   error) and ranked by its cross-validated prediction error over views (:mod:`.start`), not
   its training RMS: the surface stays at its start where the data cannot determine more, so
   the start must predict new views best (a start whose in-sample error already rules out a
   tie with the best is not cross-validated). Starts the data cannot rank (within one standard
   error of the best) each get a surface, and the surface with the lowest cross-validated
   error is kept;
2. the control grid is chosen from the data (:mod:`.grid`: region = the corners' bounding box,
   spacing from the corner density, refined until the start is represented to a tenth of its
   RMS) unless ``control=NVxNU`` / ``spacing=PX`` is given, and the start model is converted
   to a surface on it (:meth:`SurfaceModel.from_model`);
3. the joint adjustment of control points and every board pose (:mod:`.ba`), central first (all
   rays through the origin), as a correction of the start: a prior toward the start whose
   strength the data estimate (:mod:`.shrinkage`, empirical Bayes), so that directions the
   data cannot determine (few views, thin coverage) stay at the start; with ``central=auto``
   (default) the non-central surface is adjusted from it (its moments under the same kind of
   prior) and kept when Schwarz's criterion (BIC, effective parameters) prefers it — the χ²
   it gains, in units of its noise variance, exceeds ``Δp · ln n`` — ``central=true|false``
   forces either;
4. the reprojection RMS is measured by forward projection of every board point through the final
   surface (the adjustment's residual is its first-order equivalent).

Planar boards determine the camera only up to a reflection (:func:`.ba.mirror_frame`: the
mirrored rays and boards predict the same corners). The starts are right-handed lenses; a camera
that sees the world through one mirror (a catadioptric camera) is left-handed, and
``mirror=true`` reports that image. The non-central adjustment is also started from an axial
fit (:mod:`.axial`) when the data are non-central (``axial=auto``: the non-central surface
adjusted from the central one already passes Schwarz's criterion, or the central surface
misfits — RMS above :data:`AXIAL_MISFIT_RATIO` × the detections' scatter — where that
adjustment may be stuck at its central start; ``axial=true|false`` forces it); the candidate
with the lower truncated cost is kept. A cone's tip (the axial ray field
jumps across the axis's image) is masked where the grid cannot represent the axial start
(:mod:`.tip`), and the corners inside the mask are left out of that adjustment (the model has
no rays there; the truncated cost charges them what a fitting model pays, :func:`_pick_noncentral`).
A candidate whose adjustment fails (outlier rejection empties the reference view) is dropped
and named in ``info["noncentral_start"]["failed"]``; with none left the surface is central.

The camera frame is the start model's (its rotation is held through a reference view); a
non-central surface's frame is that view's pose in the start model.
"""
from __future__ import annotations

import math

import numpy as np

from ...errors import DegenerateError, InputError
from ...geometry import so3
from ..result import CalibrationResult
from . import ba as _ba
from .grid import choose_grid
from .shrinkage import prior_weights
from .start import (cross_validate_starts, rank_surface_cvs, surface_predictive_rms,
                    tied_with_best)

DEFAULT_INIT = ("kannala-brandt", "scaramuzza", "mei")
SETTINGS = ("control", "spacing", "central", "init", "method", "min_support", "prior_sigma",
            "axial", "mirror")
#: whether the non-central adjustment is also started from the axial fit (:mod:`.axial`):
#: ``auto`` (default) when the non-central surface adjusted from the central one already beats
#: the central surface by Schwarz's criterion (or ``central=false``), so that central cameras
#: pay nothing; ``--config axial=true|false`` forces it
AXIAL_DEFAULT = "auto"


def parse_config(config) -> dict:
    """``--config`` settings of ``--model surface``: ``control=30x24`` (n_u × n_v) or
    ``[nv, nu]``, ``spacing=28`` (px between control points), ``central=auto|true|false``,
    ``init=kannala-brandt,mei`` (start models), ``min_support``, ``prior_sigma``,
    ``axial=auto|true|false`` (also start the non-central adjustment from an axial fit; auto:
    when the data are non-central),
    ``mirror=true|false`` (report the mirror image: see :func:`.ba.mirror_frame`)."""
    cfg = {"control": None, "spacing": None, "central": "auto", "init": DEFAULT_INIT,
           "method": "joint", "min_support": 3, "prior_sigma": 0.01, "axial": AXIAL_DEFAULT,
           "mirror": False}
    method = (config or {}).get("method", "joint")
    if method not in ("joint", "thesis"):
        raise InputError(f"--config method={method!r}: expected joint or thesis")
    if method == "thesis":        # the thesis's pipeline has its own settings (.thesis)
        from .thesis import parse_config as thesis_config
        return thesis_config(config)
    for k, v in (config or {}).items():
        if k not in SETTINGS:
            raise InputError(f"model 'surface' has no setting {k!r}; its settings: {list(SETTINGS)}")
        if k == "control":
            if isinstance(v, str):
                try:
                    nu, nv = (int(x) for x in v.lower().split("x"))
                except ValueError:
                    raise InputError(f"--config control={v!r}: expected NUxNV, e.g. control=30x24") from None
            else:
                nv, nu = (int(x) for x in v)
            if min(nu, nv) < 4:
                raise InputError(f"--config control={v}: at least 4x4 control points (cubic spline)")
            cfg["control"] = (nv, nu)
        elif k == "spacing":
            try:
                cfg["spacing"] = float(v)
            except (TypeError, ValueError):
                raise InputError(f"--config spacing={v!r}: expected a number of pixels") from None
            if not cfg["spacing"] > 0:
                raise InputError("--config spacing must be a positive number of pixels")
        elif k == "central":
            s = str(v).lower()
            if s not in ("auto", "true", "false"):
                raise InputError(f"--config central={v!r}: expected auto, true or false")
            cfg["central"] = s
        elif k == "init":
            cfg["init"] = tuple(x.strip() for x in (v.split(",") if isinstance(v, str) else v) if x.strip())
        elif k == "axial":
            sv = str(v).lower()
            if sv not in ("auto", "true", "false"):
                raise InputError(f"--config axial={v!r}: expected auto, true or false")
            cfg[k] = sv
        elif k == "mirror":
            sv = str(v).lower()
            if sv not in ("true", "false"):
                raise InputError(f"--config {k}={v!r}: expected true or false")
            cfg[k] = sv == "true"
        elif k == "method":
            if v not in ("joint", "thesis"):
                raise InputError(f"--config method={v!r}: expected joint or thesis")
            cfg["method"] = v
        else:
            cfg[k] = type(cfg[k])(v)
    return cfg


def _plane_frames(obs):
    from ..init import plane_frame
    frames = {}
    for name, tg in obs.targets.items():
        pf = plane_frame(tg.points)
        if pf is None:
            raise InputError(f"target {name!r} is not planar; the surface calibration intersects "
                             "rays with board planes and needs planar targets")
        frames[name] = pf[:2]
    return frames


def _start(obs, names, loss, loss_scale, reject, outlier_p, log, calibrate):
    """The start candidates: each of ``names`` calibrated; with several, their cross-validated
    prediction error over views (:mod:`.start`). Returns ``(fits, table, tied)``: ``tied``
    the indices of ``fits`` the data cannot rank by prediction (the one-standard-error rule;
    the lowest training RMS alone where cross-validation is impossible)."""
    fits, table = [], []
    for name in names:
        try:
            # a start need not fit well (a central model of a non-central camera does not):
            # a clearly broken fit is kept and marked, the adjustment judges the result
            res = calibrate(obs, name, loss=loss, loss_scale=loss_scale, reject=reject,
                            outlier_p=outlier_p, force=True)
        except (DegenerateError, InputError) as e:
            table.append({"model": name, "error": str(e).split(";")[0]})
            continue
        table.append({"model": name, "rms_px": res.rms_px, "views": res.views_used,
                      "converged": res.converged,
                      "fit_failure": getattr(res, "fit_failure", None) or None})
        fits.append((res, table[-1]))
    if not fits:
        raise DegenerateError("surface calibration: no start model converged ("
                              + "; ".join(f"{t['model']}: {t.get('error')}" for t in table)
                              + "); give one with --config init=NAME")
    cvs = []
    if len(fits) > 1:
        # a start whose in-sample error already rules out a tie is not cross-validated (.start)
        cvs = cross_validate_starts(obs, [f[0] for f in fits], loss=loss, loss_scale=loss_scale,
                                    reject=reject, outlier_p=outlier_p)
        for (res, row), cv in zip(fits, cvs):
            row["cv_score_px"] = cv.get("score_px")
            row["cv"] = {k: v for k, v in cv.items() if k not in ("folds", "fold_models")}
    for res, row in fits:
        if log:
            log(f"surface start: {row['model']} RMS {res.rms_px:.4f} px, {res.views_used} views"
                + (f", cross-validated {row['cv_score_px']:.4f} px" if row.get("cv_score_px")
                   else ""))
    if cvs and all("folds" in cv or "skipped" in cv for cv in cvs):
        tied = tied_with_best(cvs)
    else:
        tied = [min(range(len(fits)), key=lambda i: fits[i][0].rms_px)]
    return fits, table, tied, cvs


def _central(obs, start, frames, cfg, loss, loss_scale, reject, outlier_p, max_iter, progress,
             log):
    """From one parametric start: the grid, the start surface, the unregularised central
    adjustment, the prior's strength (:mod:`.shrinkage`) and the central adjustment with it."""
    pm = start.model
    V = len(obs.views)
    use = np.array([np.all(np.isfinite(start.poses[i])) for i in range(V)])
    if use.sum() < 3:
        raise DegenerateError("surface calibration: fewer than 3 views posed by the start model")
    idx = np.flatnonzero(use)
    q_all = np.concatenate([np.asarray(obs.views[i].pixels, float) for i in idx])
    v_all = np.concatenate([np.full(obs.views[i].n, i) for i in idx])
    region, (nv, nu), stats, surf0 = _start_surface(pm, q_all, v_all, obs.image_size, cfg,
                                                    start.rms_px)
    views, R0, t0, frames_of = [], [], [], []
    for i in idx:
        v = obs.views[i]
        o, Q = frames[v.target]
        X = obs.object_points(v)
        xy = (X - o) @ Q[:, :2]
        R = so3.exp(start.poses[i, :3])
        views.append((xy, np.asarray(v.pixels, float), v.cov_px))
        R0.append(R @ Q)
        t0.append(R @ o + start.poses[i, 3:])
        frames_of.append((o, Q))
    ref = int(np.argmax([len(v[1]) for v in views]))
    R0, t0 = np.array(R0), np.array(t0)
    prob_c, out_c = _run_ba(surf0, views, R0, t0, ref, True, cfg, loss, loss_scale, reject,
                            outlier_p, max_iter, progress)
    # the surface as a correction of the start (.shrinkage): the prior's strength from the
    # unregularised adjustment, then the adjustment with it (warm-started)
    target = prob_c.ctrl0.copy()
    w_dir, shrink = prior_weights(prob_c, out_c, target, _s2(out_c), ("directions",))
    cov_data = out_c.ctrl_cov
    # the covariance of the estimate shrunk toward the start, the start's own scatter included
    # (ba.start_aware_covariance); without the start's span: the data's (see cov_note)
    span, cov_note = _start_span(pm, surf0)
    if np.any(w_dir > 0):
        prob_c, out_c = _run_ba(surf0.with_params(out_c.ctrl.reshape(-1)), views,
                                *_poses(out_c, R0, t0), ref, True, cfg, loss, loss_scale,
                                reject, outlier_p, max_iter, progress, prior=(target, w_dir),
                                span=span)
    elif span is not None:
        # no shrinkage, but the unsupported control points' prior is centred on the start too,
        # and the frame reported is the start's (.frame_gauge): the same adjustment
        # (warm-started at its minimum) for the covariance only
        import dataclasses
        _, o2 = _run_ba(surf0.with_params(out_c.ctrl.reshape(-1)), views,
                        *_poses(out_c, R0, t0), ref, True, cfg, loss, loss_scale, reject,
                        outlier_p, max_iter, progress, prior=(target, w_dir), span=span)
        out_c = dataclasses.replace(out_c, ctrl_cov=o2.ctrl_cov, start_span=o2.start_span,
                                    start_cov=o2.start_cov)
    if span is None:
        out_c = _data_covariance(out_c, cov_data)
    if log:
        log(f"surface ({pm.kind} start): prior toward the start, " + ", ".join(
            f"{g} τ {v['tau']:.3g} ({v['data_dims']:.0f} of {v['dims']} dims data-determined)"
            for g, v in shrink.items() if isinstance(v, dict)))
    return dict(start=start, pm=pm, use=use, idx=idx, stats=stats, surf0=surf0, views=views,
                R0=R0, t0=t0, frames_of=frames_of, ref=ref, prob_c=prob_c, out_c=out_c,
                target=target, w_dir=w_dir, shrink=shrink, grid=(nv, nu), cov_note=cov_note)


def _start_span(pm, surf0):
    """The start's span on the control points (:mod:`.start_span`) and a note on the covariance
    reported, or ``(None, note)`` when the start model cannot be differentiated."""
    from .start_span import start_span
    try:
        F, names = start_span(pm, surf0, central=True)
    except (ValueError, InputError, np.linalg.LinAlgError) as e:
        return None, (f"the data's (the unregularised adjustment's; pessimistic where the prior "
                      f"holds the surface at its start): {e}")
    return F, (f"the estimate's shrunk toward the start, the start's scatter included "
               f"({pm.kind}: {', '.join(names)})")


def _data_covariance(out, cov_data):
    """``out`` with the data's control covariance (the unregularised adjustment's): where the
    start's scatter cannot be propagated, the posterior given the start would claim a
    certainty nothing measured; the data's covariance errs on the safe side."""
    import dataclasses
    return out if cov_data is None else dataclasses.replace(out, ctrl_cov=cov_data)


def _run_ba(surf, views, R0, t0, ref, central, cfg, loss, loss_scale, reject, outlier_p,
            max_iter, progress, prior=None, span=None):
    prob = _ba.SurfaceBA(surf, views, R0, t0, central=central, ref_view=ref,
                         min_support=cfg["min_support"], prior_sigma=cfg["prior_sigma"])
    if prior is not None:
        prob.set_prior(*prior)
    if span is not None:
        prob.set_start_span(span)
    out = _ba.adjust(prob, loss=loss, loss_scale=loss_scale, reject=reject,
                     outlier_p=outlier_p, max_iter=max_iter, progress=progress)
    return prob, out


#: the start's representation error on the grid (RMS over the corners) may add at most this
#: fraction of the start's own RMS (1 % of its variance): the surface corrects its start, so it
#: must first represent it
REPRESENTATION_FRACTION = 0.1
#: at most this many refinements (spacing × 0.8 each: about half the density rule's spacing)
MAX_REFINE = 3


def _start_surface(pm, q, view, image_size, cfg, start_rms):
    """The control grid (:mod:`.grid`) and the start model converted to a surface on it. A grid
    chosen by the density rule is refined (spacing × 0.8, up to the grid's cap) until the
    conversion reproduces the start at the corners to ``REPRESENTATION_FRACTION`` of its RMS: a
    strongly curved start (KaidanOmni's kannala-brandt: 0.11 px mean, 1.2 px at worst on the
    density grid) would otherwise be lost before the adjustment starts."""
    from ...models.surface import SurfaceModel
    given = cfg["control"] is not None or cfg["spacing"] is not None
    spacing = cfg["spacing"]
    tol = REPRESENTATION_FRACTION * float(start_rms) if np.isfinite(start_rms) else 0.0
    Lp = pm.backproject(q)
    P = Lp[:, :3] / np.linalg.norm(Lp[:, :3], axis=1, keepdims=True)
    P = P + np.cross(P, Lp[:, 3:] / np.linalg.norm(Lp[:, :3], axis=1, keepdims=True))
    prev, rule0 = None, None
    for _ in range(1 + MAX_REFINE):
        region, (nv, nu), stats = choose_grid(q, image_size, control=cfg["control"],
                                              spacing=spacing, view=view)
        x0, y0, x1, y1 = region
        dd = min((x1 - x0) / (2 * (nu - 1)), (y1 - y0) / (2 * (nv - 1)))
        surf0 = SurfaceModel.from_model(pm, region=region, spacing=max(dd, 2.0),
                                        control=(nv, nu), mask_step=2.0)
        e = np.linalg.norm(surf0.project(P) - q, axis=1)
        e = e[np.isfinite(e)]
        err = float(np.sqrt(np.mean(e ** 2))) if e.size else float("inf")
        stats["start_representation_rms_px"] = err
        rule0 = rule0 or stats["rule"]
        if given or err <= tol or (nv, nu) == prev:
            break
        prev = (nv, nu)
        spacing = 0.8 * stats["spacing"]
    if prev is not None:
        stats["rule"] = (f"{rule0}; refined to {stats['spacing']:.1f} px to represent the "
                         f"start (≤ {tol:.3g} px RMS)")
    return region, (nv, nu), stats, surf0


def _s2(out):
    """Noise variance in the adjustment's cost units (whitened: 1)."""
    return 1.0 if out.sigma_known else out.sigma0 ** 2


def _poses(out, R0, t0):
    """An adjustment's poses, the start's where a view was dropped."""
    return (np.where(out.active[:, None, None], out.R, R0),
            np.where(out.active[:, None], out.t, t0))


#: the axial start is tried (``axial=auto``) where the central surface's per-coordinate RMS
#: exceeds this multiple of the detections' scatter (:func:`..quality.detection_scatter`): a
#: misfit variance at least three times the noise's, which a central camera's surface does
#: not leave
AXIAL_MISFIT_RATIO = 2.0
#: how a non-central candidate's adjustment fails on data it does not suit (outlier rejection
#: empties the reference view, a singular system): the candidate is dropped and reported, the
#: others remain
_CANDIDATE_FAILURES = (DegenerateError, np.linalg.LinAlgError)


def _misfit_ratio(out, obs):
    """Per-coordinate RMS of an adjustment's inliers over the detections' own scatter (NaN where
    the scatter cannot be measured; infinite on noise-free data that the fit misses)."""
    from ..quality import detection_scatter
    rms, sc = _rms(out) / math.sqrt(2.0), detection_scatter(obs)
    if not np.isfinite(sc) or not np.isfinite(rms):
        return float("nan")
    return rms / sc if sc > 0 else (math.inf if rms > 0 else 0.0)


def _axial_candidate(views, pm, R0, t0, image_size, surf0, ref, cfg, loss, loss_scale, reject,
                     outlier_p, max_iter, progress, log):
    """The non-central adjustment started from the axial fit (:mod:`.axial`), or ``None`` when
    that fit or its adjustment fails (the central-adjustment start remains)."""
    from .axial import fit_axial
    try:
        fit = fit_axial(views, pm, R0, t0, image_size)
        if fit is None:
            return None
        rays, Ra, ta, info = fit
        if log:
            log(f"surface: axial start, RMS {info['rms_px_start']:.3g} -> "
                f"{info['rms_px']:.3g} px")
        return adjust_from_axial(rays, Ra, ta, info, views, surf0, image_size, ref, cfg,
                                 loss=loss, loss_scale=loss_scale, reject=reject,
                                 outlier_p=outlier_p, max_iter=max_iter, progress=progress,
                                 log=log)
    except (DegenerateError, np.linalg.LinAlgError, RuntimeError, ValueError) as e:
        if log:
            log(f"surface: axial start failed ({e})")
        return None


def adjust_from_axial(rays, Ra, ta, info, views, surf0, image_size, ref, cfg, *, loss="huber",
                      loss_scale=2.0, reject=True, outlier_p=1e-4, max_iter=50, progress=None,
                      log=None):
    """The non-central surface adjusted from an axial fit ``(rays, Ra, ta, info)`` of
    :func:`.axial.fit_axial` on ``surf0``'s grid: ``("axial fit", prob, out, start surface,
    info)``. A ray field discontinuous at the axis's image (a cone's tip) is masked where the
    grid cannot represent it (:mod:`.tip`; reported in ``info["tip"]``) and the corners inside
    the mask are left out of the adjustment (``out``'s residuals NaN there, inliers False).
    ``cfg``: :func:`parse_config`'s settings (``min_support``, ``prior_sigma``)."""
    from ...models.surface import SurfaceModel
    from .axial import tip_discontinuity
    from .tip import expand, keep_outside, mask_radius, representation_error
    # a ray field discontinuous at the axis's image (a cone's tip): the axial rays are fitted
    # on the grid without those within one control spacing of it, as the thesis masks the tip
    # (L1837): no spline represents it, and its ripples would spread over the neighbouring
    # cells; the mask then grows to where the fit represents the axial rays (.tip)
    jump = tip_discontinuity(rays)
    x0, y0, x1, y1 = surf0.region
    nv, nu = (int(k) for k in surf0.config["control"])
    radius = max((x1 - x0) / (nu - 1), (y1 - y0) / (nv - 1)) if jump else 0.0
    info["tip"] = {"jump_deg": jump, "mask_radius_px": radius,
                   "centre_px": [float(k) for k in rays.c]}
    mstep = float(surf0.config["mask_step"] or 2.0)
    sa = SurfaceModel.from_model(rays.masked(radius), region=surf0.region,
                                 spacing=float(surf0.config["spacing"]),
                                 control=tuple(surf0.config["control"]), mask_step=mstep)
    mask = surf0.mask
    keeps = None
    if radius:
        # the mask grows to where the start surface represents its axial start (.tip): the
        # corners inside are left out of the adjustment, not left to the robust stage
        err = representation_error(rays, sa, views, Ra, ta)
        q_all = np.concatenate([v[1] for v in views])
        spacing = radius
        radius, rep = mask_radius(err, np.hypot(*(q_all - rays.c).T), spacing,
                                  info["rms_px"])
        info["tip"].update(mask_radius_px=radius, representation=rep)
        views_all = views
        views, keeps = keep_outside(views, rays.c, radius)
        ref = int(np.argmax([len(v[1]) for v in views]))
        if log and not rep["met"]:
            log(f"surface: the grid does not represent the axial start outside the tip "
                f"(RMS {rep['representation_rms_px']:.3g} px beyond {radius:.0f} px, "
                f"tolerance {rep['tolerance_px']:.3g} px); a finer grid (--config spacing) "
                "is needed")
        mx = np.arange(x0, x1 + 1e-9, mstep)
        my = np.arange(y0, y1 + 1e-9, mstep)
        MX, MY = np.meshgrid(mx, my)
        tip = np.hypot(MX - rays.c[0], MY - rays.c[1]) >= radius
        mask = tip if mask is None else (mask & tip)
        if log:
            log(f"surface: the ray field jumps by {jump:.1f} deg across the axis's image "
                f"({rays.c[0]:.1f}, {rays.c[1]:.1f}); masked within {radius:.0f} px")
    sa = SurfaceModel(sa.params, image_size, config=dict(sa.config, mask_step=mstep
                                                         if mask is not None else 0.0),
                      mask=mask)
    prob, out = _run_ba(sa, views, Ra, ta, ref, False, cfg, loss, loss_scale, reject,
                        outlier_p, max_iter, progress)
    # the surface as a correction of its axial start (.shrinkage), as of a parametric start:
    # where boards at one depth leave a ray's direction free (a non-central ray needs boards at
    # different depths) the data cannot move it, and without the prior the adjustment turned
    # the truth's own rays by 0.66° on 15 views (tests/test_surface_conic_tip.py)
    target = prob.ctrl0.copy()
    w, shrink = prior_weights(prob, out, target, _s2(out), ("directions", "moments"))
    info["prior_toward_start"] = shrink
    info["unregularised_rms_px"] = _rms(out)
    if np.any(w > 0):
        prob, out = _run_ba(sa.with_params(out.ctrl.reshape(-1)), views, *_poses(out, Ra, ta),
                            ref, False, cfg, loss, loss_scale, reject, outlier_p, max_iter,
                            progress, prior=(target, w))
    if log:
        log("surface (axial start): prior toward the start, " + ", ".join(
            f"{g} τ {v['tau']:.3g} ({v['data_dims']:.0f} of {v['dims']} dims data-determined)"
            for g, v in shrink.items() if isinstance(v, dict)))
    if keeps is not None:
        out = expand(out, keeps, prob, views_all)
    return ("axial fit", prob, out, sa, info)


def _rms(out):
    """RMS (px) of an adjustment's inlier residuals."""
    r = np.concatenate(out.residuals)[np.concatenate(out.inliers)]
    return float(np.sqrt(np.mean(np.sum(r ** 2, 1)))) if len(r) else float("nan")


def _pick_noncentral(cands, outlier_p):
    """Index of the non-central adjustment with the lowest truncated cost (each residual's
    whitened square, capped at the rejection threshold: a candidate cannot win by rejecting
    points) over every corner. A corner a candidate leaves out by design (inside the axial
    candidate's tip mask: ``out.left_out``) costs it what a model that fits would pay there,
    E[min(χ²₂, cap)] = 2(1 − e^(−cap/2)): neutral against a candidate that fits the corner, a
    gain against one that misfits it. Any other corner a candidate cannot model (no residual:
    unprojectable, or its view dropped) costs the cap, as a rejected one does. (Charged the cap
    for the tip mask, the central adjustment won for any sizeable mask; left out of every cost,
    the central adjustment's misfit inside the mask was invisible and it won at 2.5 σ RMS —
    conic seed 10, BENCHMARKS.) The numbers each candidate leaves out and cannot model are
    reported beside its cost."""
    from ...solver import loss as _loss
    k2 = float(_loss.chi2_quantile(1 - outlier_p, 2))
    fit_cost = 2.0 * (1.0 - math.exp(-0.5 * k2))
    s2 = min((1.0 if o.sigma_known else o.sigma0 ** 2) for _, _, o, _ in cands)
    costs, left_out, unmodelled = [], [], []
    for _, prob, out, _ in cands:
        r = np.concatenate(out.residuals)
        if prob.Wpx is not None:
            r = np.einsum("nij,nj->ni", prob.Wpx, r)
        e2 = np.sum(r ** 2, 1) / s2
        fin = np.isfinite(e2)
        lo = (np.concatenate(out.left_out) if getattr(out, "left_out", None) is not None
              else np.zeros(len(e2), bool)) & ~fin
        cost = np.where(lo, fit_cost, k2)
        cost[fin] = np.minimum(e2[fin], k2)
        costs.append(float(cost.sum()))
        left_out.append(int(lo.sum()))
        unmodelled.append(int((~fin & ~lo).sum()))
    return {"chosen": int(np.argmin(costs)), "truncated_cost": costs,
            "corners_compared": int(len(e2)), "corners_left_out": left_out,
            "corners_unmodelled": unmodelled, "left_out_cost": fit_cost, "cap": k2}


def _chi2(prob, out, mask):
    """Whitened χ² of an adjustment over the points ``mask`` (a common set for the F-test)."""
    r = np.concatenate(out.residuals)[mask]
    if prob.Wpx is not None:
        r = np.einsum("nij,nj->ni", prob.Wpx[mask], r)
    return float(np.sum(r ** 2)), 2 * int(mask.sum())


def _central_test(prob_c, out_c, prob_n, out_n):
    """Schwarz's criterion (BIC) between the central and the non-central adjustment on their
    common inliers: ``(table, non-central preferred)``."""
    both = np.concatenate(out_c.inliers) & np.concatenate(out_n.inliers)
    c2c, nc = _chi2(prob_c, out_c, both)
    c2n, nn = _chi2(prob_n, out_n, both)
    # effective parameters: free columns minus the parameterisation constraints (a prior's
    # share removed: tr(W H⁻¹), .ba)
    pn = out_n.n_eff - len(prob_n.norm_rows(out_n.ctrl)[0])
    pc = out_c.n_eff - len(prob_c.norm_rows(out_c.ctrl)[0])
    dp = pn - pc
    s2 = max(c2n / max(nn - pn, 1), 1e-300)      # noise variance of the larger model
    gain = (c2c - c2n) / s2
    # the non-central surface must explain Δp·ln(n) more; an F-test accepted it on 3 views of
    # KaidanOmni (held-out RMS 1.44 px)
    penalty = dp * math.log(max(nn, 2))
    return ({"chi2_central": c2c, "chi2_noncentral": c2n, "extra_params": float(dp),
             "gain": float(gain), "bic_penalty": float(penalty)}, bool(gain > penalty))


def _align_frame(out, surf0, pm, views, central):
    """Fix the camera frame (a gauge of generic calibration) to the start model's: the rotation
    that best maps the surface's ray directions at the observed pixels onto the start model's
    (Kabsch), and for a non-central surface the translation that puts the point closest to its
    rays where the start model's is (the origin for a central start)."""
    from ...geometry import plucker
    q = np.concatenate([v[1] for v in views])
    s = surf0.with_params(out.ctrl.reshape(-1))
    Ls = s.backproject(q)
    Lp = pm.backproject(q)
    ok = np.all(np.isfinite(Ls), 1) & np.all(np.isfinite(Lp), 1)
    ds = Ls[ok, :3] / np.linalg.norm(Ls[ok, :3], axis=1, keepdims=True)
    dp = Lp[ok, :3] / np.linalg.norm(Lp[ok, :3], axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(ds.T @ dp)
    Dg = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    Rg = (U @ Dg @ Vt).T
    t = np.zeros(3)
    if central and out.start_cov is not None and out.ctrl_cov is not None:
        # the covariance into the frame reported (the start's, not the reference board's)
        from .frame_gauge import start_aligned_covariance
        import dataclasses
        out = dataclasses.replace(out, ctrl_cov=start_aligned_covariance(
            s, q[ok], out.ctrl_cov, out.start_span, out.start_cov))
    if not central:
        Lr = _ba.transform_lines(Ls[ok], Rg, np.zeros(3))
        cs = plucker.closest_point(Lr)
        cp = np.zeros(3) if pm.central else plucker.closest_point(Lp[ok])
        if np.all(np.isfinite(cs)) and np.all(np.isfinite(cp)):
            t = cp - cs
    return _ba.move_frame(out, Rg, t)


def calibrate_surface(obs, *, config=None, loss="huber", loss_scale=2.0, reject=True,
                      outlier_p=1e-4, max_iter=50, log=None, progress=None,
                      fixed=(), parametric) -> CalibrationResult:
    """Calibrate a :class:`~raycal.models.surface.SurfaceModel` from ``obs`` (see the module
    docstring). ``parametric``: the parametric calibration that gives the start
    (:func:`raycal.calibrate.calibrate` passes itself; the surface pipeline does not import it,
    so that the two modules stay free of an import cycle). Raises :class:`DegenerateError` when no start model converges or too few views
    remain, :class:`InputError` for bad settings or non-planar targets."""
    from ...models.surface import SurfaceModel
    if fixed:
        raise InputError(f"--fix {list(fixed)}: the surface model's control points cannot be held "
                         "fixed individually; use --config central=true to fix the moments")
    cfg = parse_config(config)
    if cfg["method"] == "thesis":
        from .thesis import calibrate_surface_thesis
        return calibrate_surface_thesis(obs, config=config, log=log, progress=progress,
                                        parametric=parametric)
    frames = _plane_frames(obs)
    fits, table, tied, cvs = _start(obs, cfg["init"], loss, loss_scale, reject, outlier_p, log,
                                    parametric)
    built = []
    for i in tied:
        try:
            built.append(_central(obs, fits[i][0], frames, cfg, loss, loss_scale, reject,
                                  outlier_p, max_iter, progress, log))
            built[-1]["fold_models"] = cvs[i].get("fold_models", []) if cvs else []
        except DegenerateError as e:
            fits[i][1]["surface_error"] = str(e)
    if not built:
        raise DegenerateError("surface calibration: the adjustment failed from every start ("
                              + "; ".join(fits[i][1].get("surface_error", "") for i in tied) + ")")
    pick, rk = 0, None
    if len(built) > 1:
        # the data cannot rank these starts by prediction: the surfaces built on them are
        # ranked by their own cross-validated prediction error over views
        cvs_s = []
        for b in built:
            s0 = b["surf0"]

            def convert(m, s0=s0):
                return SurfaceModel.from_model(m, region=s0.region,
                                               spacing=float(s0.config["spacing"]),
                                               control=tuple(s0.config["control"]),
                                               mask_step=float(s0.config["mask_step"]))
            cvs_s.append(surface_predictive_rms(
                convert, b["views"], *_poses(b["out_c"], b["R0"], b["t0"]), b["w_dir"],
                b["fold_models"], central=True,
                min_support=cfg["min_support"], prior_sigma=cfg["prior_sigma"], loss=loss,
                loss_scale=loss_scale, reject=reject, outlier_p=outlier_p, max_iter=max_iter))
        # a held-out point no surface projects is reported, not scored (.start)
        rk = rank_surface_cvs(cvs_s)
        for b, cv, sc, ms in zip(built, cvs_s, rk["scores_px"], rk["misses"]):
            row = next(r for r in table if r.get("model") == b["pm"].kind)
            row["surface_cv_score_px"] = sc if np.isfinite(sc) else None
            row["surface_cv_misses"] = ms
            if "error" in cv:
                row["surface_cv_error"] = cv["error"]
            if log:
                log(f"surface from {b['pm'].kind}: cross-validated {sc:.4f} px"
                    + (f" ({ms} held-out points it cannot project)" if ms else ""))
        for _, row in fits:
            row["surface_cv_note"] = rk["note"]
        if log:
            log("surface cross-validation: " + rk["note"])
        pick = rk["pick"]
    rule = ("the only start" if len(fits) == 1 else
            "lowest training RMS (cross-validation impossible)" if "cv_score_px" not in fits[0][1]
            else "cross-validated prediction error over views" if len(built) == 1 else
            "starts tied on prediction (one-standard-error rule): the surface's own "
            "cross-validated prediction error")
    if len(built) > 1 and not rk["ranked"]:
        rule += f" — which cannot rank them either; kept {built[pick]['pm'].kind}"
    for _, row in fits:
        row["chosen_by"] = rule
    B = built[pick]
    start, pm, use, idx, stats, surf0 = (B[k] for k in ("start", "pm", "use", "idx", "stats",
                                                        "surf0"))
    views, R0, t0, frames_of, ref = (B[k] for k in ("views", "R0", "t0", "frames_of", "ref"))
    prob_c, out_c, target, w_dir, shrink = (B[k] for k in ("prob_c", "out_c", "target", "w_dir",
                                                           "shrink"))
    nv, nu = B["grid"]
    V = len(obs.views)
    runs = {}
    bases = {True: surf0}
    ncs, axial_info = None, None
    kinds = {"true": [True], "false": [True, False], "auto": [True, False]}[cfg["central"]]
    runs[True] = (prob_c, out_c)
    chosen = True
    test = None
    if False in kinds:
        surf_c = surf0.with_params(out_c.ctrl.reshape(-1))
        Rs, ts = _poses(out_c, R0, t0)
        cands, failed, no_moments = [], {}, False
        try:
            prob_n, out_n = _run_ba(surf_c, views, Rs, ts, ref, False, cfg, loss, loss_scale,
                                    reject, outlier_p, max_iter, progress,
                                    prior=(target, w_dir))
        except _CANDIDATE_FAILURES as e:
            # no non-central adjustment from the central one: the axial start is the other way
            prob_n = out_n = None
            failed["central adjustment"] = str(e)
        if prob_n is not None:
            # the moments' prior strength likewise (a central start: toward zero moments)
            w_mom, sh_m = prior_weights(prob_n, out_n, target, _s2(out_n), ("moments",))
            shrink.update(sh_m)
            if sh_m.get("moments", {}).get("tau", 1.0) == 0.0:
                # the data ask this adjustment for no moment at all: its non-central surface is
                # the central one (an axial start may still find the moments it could not)
                no_moments = True
            elif np.any(w_mom > 0):
                try:
                    prob_p, out_p = _run_ba(surf0.with_params(out_n.ctrl.reshape(-1)), views,
                                            *_poses(out_n, Rs, ts), ref, False, cfg, loss,
                                            loss_scale, reject, outlier_p, max_iter, progress,
                                            prior=(target, np.maximum(w_dir, w_mom)))
                except _CANDIDATE_FAILURES as e:
                    # held toward its central start, the adjustment lost the reference view:
                    # not a candidate (its unregularised run still says whether to go axial)
                    failed["central adjustment"] = str(e)
                else:
                    prob_n, out_n = prob_p, out_p
            if "central adjustment" not in failed:
                cands.append(("central adjustment", prob_n, out_n, surf0))
        ax = None
        # the central surface's misfit against the detections' own scatter: a central camera's
        # dense surface reaches it, so a misfit well above it asks for the axial start even
        # where the adjustment from the central one found no moments (stuck at its start)
        misfit = _misfit_ratio(out_c, obs)
        if (cfg["axial"] == "true" or (cfg["axial"] == "auto" and (
                cfg["central"] == "false" or prob_n is None or misfit > AXIAL_MISFIT_RATIO
                or _central_test(prob_c, out_c, prob_n, out_n)[1]))):
            ax = _axial_candidate(views, pm, R0, t0, obs.image_size, surf0, ref, cfg, loss,
                                  loss_scale, reject, outlier_p, max_iter, progress, log)
        if ax is not None:
            cands.append(ax[:4])
            axial_info = ax[4]
        if no_moments and (ax is None or cfg["central"] == "false"):
            # nothing non-central beyond the central surface (kept where asked for)
            kinds = [True]
        elif no_moments:
            cands = [c for c in cands if c[0] != "central adjustment"]
        if failed and log:
            for k, why in failed.items():
                log(f"surface: the non-central {k} failed ({why})")
        if not cands:
            # no non-central surface could be adjusted at all: central (reported)
            if cfg["central"] == "false":
                raise DegenerateError("surface calibration: no non-central adjustment "
                                      f"succeeded ({'; '.join(failed.values())})")
            ncs = {"candidates": [], "failed": failed, "central_misfit_ratio": float(misfit)}
        else:
            ncs = _pick_noncentral(cands, outlier_p)
            nc_from, prob_n, out_n, base_n = cands[ncs["chosen"]]
            ncs["candidates"] = [c[0] for c in cands]
            ncs["central_misfit_ratio"] = float(misfit)
            if failed:
                ncs["failed"] = failed
            if log:
                log(f"surface: non-central start from the {nc_from}")
            runs[False] = (prob_n, out_n)
            bases[False] = base_n
        if cfg["central"] == "false":
            chosen = False
        elif not cands:
            chosen = True
            test = {"note": "no non-central adjustment succeeded: central"}
        elif False not in kinds:
            chosen = True
            test = {"note": "the moments' prior strength is zero (evidence): central"}
        else:
            test, noncentral = _central_test(prob_c, out_c, prob_n, out_n)
            chosen = not noncentral
    prob, out = runs[chosen]
    # the control covariance: central, that of the estimate shrunk toward the start with the
    # start's own scatter (_central); non-central, the sandwich with the prior's centre given
    # (the start's scatter is not propagated through the moments' prior and the axial start)
    cov_note = B["cov_note"] if chosen else (
        "the non-central adjustment's with the prior's centre (the start) taken as given: the "
        "start's own scatter is not included (optimistic where the prior holds the surface)")
    if chosen and out.start_cov is not None:
        cov_note += "; in the start model's frame, the model's (frame_gauge)"
    out = _align_frame(out, surf0, pm, views, chosen)
    if cfg["mirror"]:
        # planar boards fix the camera only up to a reflection; a camera seeing the world
        # through one mirror is left-handed, every parametric start right-handed
        out = _ba.mirror_frame(out)
    model = SurfaceModel(out.ctrl.reshape(-1), obs.image_size, config=dict(bases[chosen].config),
                         covariance=out.ctrl_cov, mask=bases[chosen].mask)
    model._seeds = None
    # poses back to the targets' frames, true reprojection residuals
    poses = np.full((V, 6), np.nan)
    pose_cov = np.full((V, 6, 6), np.nan)
    residuals, inliers = [], []
    vr = np.full(V, np.nan)
    ssq, n_in, n_all = 0.0, 0, 0
    pe_ssq = 0.0
    k = 0
    for i in range(V):
        v = obs.views[i]
        q = np.asarray(v.pixels, float)
        n_all += len(q)
        kk = k
        k += int(use[i])
        if not use[i] or not out.active[kk]:
            residuals.append(np.full((len(q), 2), np.nan))
            inliers.append(np.zeros(len(q), bool))
            continue
        o, Q = frames_of[kk]
        Rp, tp = out.R[kk], out.t[kk]
        R = Rp @ Q.T
        t = tp - R @ o
        rv = so3.log(R)
        poses[i] = np.concatenate([rv, t])
        # covariance of [δrot | t_p] → [r | t]: r' ≈ r + J_l(r)⁻¹ δ, t = t_p − R_p Qᵀ o
        C = out.pose_cov[kk]
        if np.all(np.isfinite(C)):
            A = np.zeros((6, 6))
            A[:3, :3] = np.linalg.inv(so3.left_jacobian(rv))
            A[3:, :3] = so3.skew(R @ o)
            A[3:, 3:] = np.eye(3)
            pose_cov[i] = A @ C @ A.T
        X = obs.object_points(v)
        pred = model.project(X @ R.T + t)
        r = q - pred
        inl = out.inliers[kk] & np.all(np.isfinite(r), 1)
        pe_ssq += float(np.sum(out.residuals[kk][out.inliers[kk]] ** 2))
        residuals.append(r)
        inliers.append(inl)
        if inl.any():
            vr[i] = float(np.sqrt(np.mean(np.sum(r[inl] ** 2, 1))))
            ssq += float(np.sum(r[inl] ** 2))
            n_in += int(inl.sum())
    if n_in == 0:
        raise DegenerateError("surface calibration: the final surface projects none of the "
                              "board points; the adjustment failed")
    rms = float(np.sqrt(ssq / n_in))
    used = int(np.isfinite(poses[:, 0]).sum())
    if used < 3:
        raise DegenerateError("surface calibration: fewer than 3 views remain after outlier "
                              "rejection")
    n_reg = int(out.regularised.sum())
    model.metadata = dict(model.metadata, rms_px=rms, views=used, points=n_in,
                          outliers=n_all - n_in, sigma0=out.sigma0, tool="raycal calibrate",
                          central=bool(chosen), start_model=pm.kind,
                          mirrored=bool(cfg["mirror"]), start_rms_px=start.rms_px,
                          tip_mask=(axial_info or {}).get("tip") if bases[chosen] is not surf0
                          and (axial_info or {}).get("tip", {}).get("mask_radius_px") else None,
                          control=f"{nu}x{nv}", control_spacing_px=stats["spacing"],
                          grid_rule=stats["rule"], regularised_control_points=n_reg,
                          regulariser=(f"prior P = P_start (σ {cfg['prior_sigma']}) on {n_reg} "
                                       f"of {nu * nv} control points with < {cfg['min_support']} "
                                       "corners or one view only in their support") if n_reg else "none")
    info = {"start": table, "grid": stats, "prior_toward_start": shrink, "central_test": test, "noncentral_start": ncs,
            "axial_start": axial_info, "iterations": out.iterations,
            "history": out.history, "ba_rms_px": float(np.sqrt(pe_ssq / n_in)),
            "regularised": out.regularised, "reference_view": int(idx[ref]),
            "covariance": cov_note}
    if n_reg:
        info["note"] = (f"{n_reg} of {nu * nv} control points have (almost) no corners in "
                        "their support and are held near the start model by a prior")
    return CalibrationResult(model=model, poses=poses, residuals=residuals, inliers=inliers,
                             rms_px=rms, n_points=n_in, n_outliers=n_all - n_in,
                             converged=bool(out.converged), sigma0=out.sigma0, view_rms=vr,
                             views_used=used, pose_cov=pose_cov, sigma_known=out.sigma_known,
                             init_rms_px=start.rms_px, info=info, observations=obs)


__all__ = ["adjust_from_axial", "calibrate_surface", "parse_config"]
