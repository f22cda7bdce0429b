"""The surface's parametric start, chosen by predictive error (issue 12).

The surface is adjusted as a correction of its start (:mod:`.shrinkage`): where the data cannot
determine more it stays at the start, so the start must be the parametric model that predicts
*new views* best, not the one that fits the training views best. On few views the two differ:
three views of KaidanOmni fit mei best (0.22 px) and predict it worst (0.86 px on the other
views, BENCHMARKS).

Criterion: cross-validation over views. The views are split into ``k = min(V, MAX_FOLDS)``
folds; for each fold every candidate is re-fitted on the other views (warm-started from its fit
on all views, the same robust solver; a planar 2-view fit is allowed here, as a warm-started
refinement, since three views leave only two), and each held-out view is posed from its own
points with the re-fitted intrinsics (the held-out protocol of ``raycal evaluate``). The score
is the pooled per-point RMS, a point the model cannot project or pose counting as a miss by the
image diagonal (as :func:`raycal.analysis.evaluate.cross_validate`). The warm start carries
information from the held-out view into undetermined parameter directions, which makes the
estimate optimistic by the same mechanism for every candidate.

Cost: the cross-validation refits every candidate k times. A candidate whose in-sample error
per fold (its full fit's residuals on the fold's views, a lower bound of its cross-validated
error) already cannot be tied with the best cross-validated candidate is not cross-validated
(:func:`cross_validate_starts`, :func:`cannot_tie`): with many views the in-sample errors
separate the candidates and only the close ones are refitted.
"""
from __future__ import annotations

import numpy as np

from ...errors import DegenerateError
from ..pose import estimate_pose
from ..problem import ReprojectionProblem

#: folds of the cross-validation (leave-one-view-out when there are fewer views)
MAX_FOLDS = 5
#: fewest points of a view in a refit (as the parametric calibration)
MIN_VIEW_POINTS = 6


def view_folds(n_views: int, k: int) -> list[np.ndarray]:
    """Interleaved folds ``[j, j + k, ...]``: each fold spans the sequence of views."""
    return [np.arange(j, n_views, k) for j in range(k)]


def held_out_points(model, views) -> list[np.ndarray]:
    """The held-out protocol of ``raycal evaluate`` on ``views`` (``(X, pixels)`` each): every
    view posed from its own points with ``model`` fixed. Per view the squared residual of each
    point, NaN where the model cannot project the point or pose the view."""
    out = []
    for X, q in views:
        try:
            _, _, r = estimate_pose(model, X, q)
        except (DegenerateError, np.linalg.LinAlgError):
            out.append(np.full(len(q), np.nan))
            continue
        r = np.asarray(r, float)
        out.append(np.where(np.all(np.isfinite(r), 1), np.sum(r ** 2, 1), np.nan))
    return out


def held_out_residuals(model, views) -> tuple[float, int, int]:
    """:func:`held_out_points` pooled: ``(sum of squared residuals, points with a finite
    residual, points missed)`` — a view that cannot be posed misses all its points."""
    sq = np.concatenate([np.zeros(0)] + held_out_points(model, views))
    fin = np.isfinite(sq)
    return float(sq[fin].sum()), int(fin.sum()), int((~fin).sum())


def _fold(test, ssq, n, bad, miss2) -> dict:
    return {"test_views": np.asarray(test).tolist(),
            "rms_px": float(np.sqrt(ssq / n)) if n else float("nan"), "misses": bad,
            "mse_px2": (ssq + bad * miss2) / max(n + bad, 1)}


def predictive_rms(obs, res, *, loss="huber", loss_scale=2.0, reject=True, outlier_p=1e-4,
                   max_iter=50) -> dict:
    """Cross-validated prediction error of the parametric calibration ``res`` on ``obs`` (see
    the module docstring): ``{"score_px", "rms_px", "points", "misses", "folds"}``, or
    ``{"error": ...}`` when it cannot be computed (fewer than 3 posed views)."""
    from ...solver import solve
    m = res.model
    V = len(obs.views)
    posed = np.flatnonzero(np.all(np.isfinite(res.poses), 1))
    if len(posed) < 3:
        return {"error": f"{len(posed)} posed views: no held-out view can be spared"}
    data = []
    for v in obs.views:
        data.append((obs.object_points(v), np.asarray(v.pixels, float), v.cov_px))
    k = min(len(posed), MAX_FOLDS)
    miss2 = float(np.hypot(*obs.image_size)) ** 2
    ssq = pen = 0.0
    n = n_all = 0
    folds, models = [], []
    lo, hi = m.bounds()
    prob = ReprojectionProblem(m.unrestricted(), data)
    for test in view_folds(len(posed), k):
        test_v = posed[test]
        train = np.zeros(V, bool)
        train[np.setdiff1d(posed, test_v)] = True
        L0 = np.where(np.isfinite(res.poses), res.poses, 0.0)
        try:
            sol = solve(prob, m.params, L0, bounds=(lo, hi), active=train, loss=loss,
                        loss_scale=loss_scale, outlier_p=outlier_p, reject=reject,
                        max_iter=max_iter, min_block_inliers=MIN_VIEW_POINTS, covariance=False)
            mf = m.with_params(sol.g)
            models.append(mf)
        except (DegenerateError, np.linalg.LinAlgError, ValueError) as e:
            return {"error": f"refit without views {test_v.tolist()} failed: {e}"}
        f_ssq, f_n, f_bad = held_out_residuals(mf, [data[i][:2] for i in test_v])
        ssq += f_ssq
        n += f_n
        pen += f_ssq + f_bad * miss2
        n_all += f_n + f_bad
        folds.append(_fold(test_v, f_ssq, f_n, f_bad, miss2))
    return {"score_px": float(np.sqrt(pen / max(n_all, 1))),
            "rms_px": float(np.sqrt(ssq / n)) if n else float("nan"), "points": n,
            "misses": n_all - n, "k": k, "folds": folds, "fold_models": models}


def in_sample_fold_mse(obs, res) -> list[float] | None:
    """Per fold of :func:`predictive_rms` (the same folds), the mean squared residual of the
    full fit ``res`` on the fold's views (points it cannot project count 0): a lower bound of
    that fold's cross-validated error. For least squares at the minima it is exact: with
    ``E`` the other views' cost and ``r_f(θ)`` the fold's cost with its poses re-fitted, the
    full fit ``θ̂`` minimises ``E + r_f`` and the fold's refit ``θ₋f`` minimises ``E``, so
    ``E(θ̂) + r_f(θ̂) ≤ E(θ₋f) + r_f(θ₋f) ≤ E(θ̂) + r_f(θ₋f)``, i.e. ``r_f(θ̂) ≤ r_f(θ₋f)``;
    under the robust loss it holds approximately. ``None`` when cross-validation is impossible."""
    posed = np.flatnonzero(np.all(np.isfinite(res.poses), 1))
    if len(posed) < 3:
        return None
    out = []
    for test in view_folds(len(posed), min(len(posed), MAX_FOLDS)):
        ssq, n = 0.0, 0
        for i in posed[test]:
            r = np.asarray(res.residuals[i], float)
            ssq += float(np.sum(r[np.all(np.isfinite(r), 1)] ** 2))
            n += len(r)
        out.append(ssq / max(n, 1))
    return out


def cannot_tie(lower, best) -> bool:
    """Whether a candidate whose per-fold cross-validated errors are at least ``lower``
    (:func:`in_sample_fold_mse`) cannot be tied with a candidate of per-fold errors ``best``
    by :func:`tied_with_best`, so that its cross-validation cannot change the choice. With
    ``d = lower − best`` and the unknown excess ``o ≥ 0`` (``mse = lower + o``): the rule ties
    when ``mean(d + o) ≤ se(d + o)``; ``se`` is a seminorm and ``se(o) ≤ mean(o)`` for any
    ``o ≥ 0`` (``Σ o² ≤ (Σ o)²``), so a tie needs ``mean(d) ≤ se(d)``: its negation is
    returned."""
    d = np.asarray(lower, float) - np.asarray(best, float)
    if len(d) < 2 or not np.all(np.isfinite(d)):
        return False
    return bool(d.mean() > d.std(ddof=1) / np.sqrt(len(d)))


def cross_validate_starts(obs, fits, **kw) -> list[dict]:
    """:func:`predictive_rms` of each start ``fits`` (calibration results), skipping those that
    provably (:func:`cannot_tie`) cannot be tied with the best: candidates are evaluated in
    order of their in-sample error, each remaining one is skipped while its lower bound cannot
    tie the best evaluated so far, and the skipped ones are re-checked against the final best.
    A skipped candidate's entry is ``{"skipped": reason, "lower_bound_px": ...}``. ``kw``: the
    settings of :func:`predictive_rms`."""
    lbs = [in_sample_fold_mse(obs, r) for r in fits]
    cvs: list = [None] * len(fits)
    order = sorted(range(len(fits)), key=lambda i: (np.inf if lbs[i] is None
                                                    else float(np.mean(lbs[i]))))

    def best():
        ok = [c for c in cvs if c is not None and "folds" in c]
        return None if not ok else min(ok, key=lambda c: np.mean([f["mse_px2"] for f in c["folds"]]))

    while True:
        todo = [i for i in order if cvs[i] is None]
        b = best()
        run = [i for i in todo if b is None or lbs[i] is None
               or len(lbs[i]) != len(b["folds"])
               or not cannot_tie(lbs[i], [f["mse_px2"] for f in b["folds"]])]
        if not run:
            break
        cvs[run[0]] = predictive_rms(obs, fits[run[0]], **kw)
    for i in range(len(fits)):
        if cvs[i] is None:
            cvs[i] = {"skipped": "its in-sample error per fold cannot tie the best's "
                                 "cross-validated error (one-standard-error rule)",
                      "lower_bound_px": float(np.sqrt(np.mean(lbs[i])))}
    return cvs


def tied_with_best(cvs):
    """Indices of the candidates whose cross-validated error is within one standard error of
    the best's (the one-standard-error rule, Hastie, Tibshirani & Friedman, *The Elements of
    Statistical Learning*, §7.10): the paired per-fold differences of the mean squared error,
    their mean at most their standard error. The data cannot rank these by prediction."""
    have = [i for i, cv in enumerate(cvs) if "folds" in cv]       # skipped: not tied
    mse = np.full((len(cvs), len(cvs[have[0]]["folds"])), np.inf)
    for i in have:
        mse[i] = [f["mse_px2"] for f in cvs[i]["folds"]]
    b = int(np.argmin(mse.mean(1)))
    out = []
    for i in have:
        d = mse[i] - mse[b]
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0
        if i == b or d.mean() <= se:
            out.append(i)
    return out


def surface_predictive_rms(convert, views, R, t, weights, fold_models, *, central, min_support,
                           prior_sigma, loss="huber", loss_scale=2.0, reject=True,
                           outlier_p=1e-4, max_iter=50) -> dict:
    """Cross-validated prediction error over views of the whole surface pipeline from one start
    (same folds and protocol as :func:`predictive_rms`): per fold the start's refit on the other
    views (``fold_models``, from :func:`predictive_rms`) is converted to the surface grid
    (``convert(model)``) and the adjustment (:mod:`.ba`) with the prior toward it (strength
    ``weights``, :mod:`.shrinkage`) is repeated on those views from the poses ``R, t`` (plane
    frames); each held-out view is posed from its own points. A point the surface cannot project (or
    a view it cannot pose) is counted in ``misses`` / ``missed_views``, not in ``score_px`` (the
    RMS of the projected points); :func:`rank_surface_cvs` compares surfaces with the misses. Refitting the start per fold
    matters: a surface held at a start fitted on every view would predict a held-out view with
    what it saw. ``views``: ``(X_plane, pixels, cov)`` as the adjustment takes them."""
    from . import ba as _ba
    V = len(views)
    k = min(V, MAX_FOLDS)
    ssq, n, folds, missed, miss2 = 0.0, 0, [], {}, 0.0
    if len(fold_models) != k:
        return {"error": "the start's fold refits are missing"}
    for test, mf in zip(view_folds(V, k), fold_models):
        train = np.setdiff1d(np.arange(V), test)
        vt = [views[i] for i in train]
        ref = int(np.argmax([len(v[1]) for v in vt]))
        try:
            surf = convert(mf)
            miss2 = float(np.hypot(*surf.image_size)) ** 2
            prob = _ba.SurfaceBA(surf, vt, R[train], t[train], central=central, ref_view=ref,
                                 min_support=min_support, prior_sigma=prior_sigma)
            prob.set_prior(prob.ctrl0.copy(), weights)
            out = _ba.adjust(prob, loss=loss, loss_scale=loss_scale, reject=reject,
                             outlier_p=outlier_p, max_iter=max_iter)
        except (DegenerateError, np.linalg.LinAlgError, RuntimeError, ValueError) as e:
            return {"error": f"surface refit without views {test.tolist()} failed: {e}"}
        m = surf.with_params(out.ctrl.reshape(-1))
        sq = held_out_points(
            m, [(np.concatenate([views[i][0], np.zeros((len(views[i][0]), 1))], 1), views[i][1])
                for i in test])
        for i, s_ in zip(test, sq):
            if np.isnan(s_).any():
                missed[int(i)] = int(np.isnan(s_).sum())
        f = np.concatenate(sq)
        fin = np.isfinite(f)
        ssq += float(f[fin].sum())
        n += int(fin.sum())
        folds.append({"test_views": np.asarray(test).tolist(), "point_sq": sq,
                      "rms_px": float(np.sqrt(f[fin].mean())) if fin.any() else float("nan"),
                      "misses": int((~fin).sum()),
                      "mse_px2": float(f[fin].mean()) if fin.any() else float("nan")})
    return {"score_px": float(np.sqrt(ssq / n)) if n else float("nan"),
            "rms_px": float(np.sqrt(ssq / n)) if n else float("nan"), "points": n,
            "misses": sum(missed.values()), "missed_views": missed, "k": k, "folds": folds,
            "miss_px2": miss2}


def rank_surface_cvs(cvs) -> dict:
    """Rank surfaces by their cross-validation (:func:`surface_predictive_rms` each, or
    ``{"error": ...}``) on the held-out points that at least one surface projects and poses.
    A point that *no* surface can project (outside every grid or mask, a view none can pose)
    carries no ranking information: it is reported (``excluded``), not scored — counted as a
    miss by the image diagonal, four border corners of 8 086 scored every surface ≈ 28 px at
    0.1 px noise and decided nothing. A point only some surfaces miss is evidence against
    them and costs each a miss by the image diagonal (as :func:`predictive_rms`). Returns
    ``{"scores_px", "misses", "points", "excluded", "tied", "ranked", "pick", "note"}``: ``tied`` by the one-standard-error rule over folds
    (:func:`tied_with_best`); ``ranked`` False when no surface could be scored or the data
    cannot separate the best from another (then ``note`` says so). ``pick``: the lowest score
    (a tie is reported, not broken by a rule the data do not support)."""
    C = len(cvs)
    have = [i for i, cv in enumerate(cvs) if "folds" in cv]
    scores = [float("inf")] * C
    misses = [cv.get("misses") for cv in cvs]
    if not have:
        return {"scores_px": scores, "misses": misses, "points": 0, "excluded": 0,
                "tied": list(range(C)), "ranked": False, "pick": 0,
                "note": "no surface could be cross-validated (" + "; ".join(
                    cv.get("error", "") for cv in cvs) + "): cannot rank"}
    k = len(cvs[have[0]]["folds"])
    sizes = {tuple(tuple(len(x) for x in f["point_sq"]) for f in cvs[i]["folds"]) for i in have}
    if len(sizes) > 1:
        for i in have:
            scores[i] = cvs[i]["score_px"]
        return {"scores_px": scores, "misses": misses, "points": 0, "excluded": 0,
                "tied": have, "ranked": False, "pick": min(have, key=lambda i: scores[i]),
                "note": "the surfaces were fitted on different views, their held-out points "
                        "differ: cannot rank"}
    fold_mse = np.full((C, k), np.inf)
    points = excluded = 0
    pooled = {i: [] for i in have}
    miss2 = max(cvs[i].get("miss_px2", 0.0) for i in have)
    for j in range(k):
        per = [np.concatenate([np.zeros(0)] + list(cvs[i]["folds"][j]["point_sq"]))
               for i in have]
        scored = np.any([np.isfinite(p) for p in per], 0)
        points += int(scored.sum())
        excluded += int((~scored).sum())
        for i, p in zip(have, per):
            e = np.where(np.isfinite(p), p, miss2)[scored]
            fold_mse[i, j] = float(e.mean()) if len(e) else np.nan
            pooled[i].append(e)
    for i in have:
        a = np.concatenate(pooled[i])
        scores[i] = float(np.sqrt(a.mean())) if len(a) else float("nan")
    if not points or not np.all(np.isfinite(fold_mse[have])):
        return {"scores_px": scores, "misses": misses, "points": points, "excluded": excluded,
                "tied": have, "ranked": False, "pick": have[0],
                "note": "no held-out point is projected by any surface: cannot rank"}
    tied = tied_with_best([{"folds": [{"mse_px2": m} for m in fold_mse[i]]} if i in have
                           else {} for i in range(C)])
    pick = min(have, key=lambda i: scores[i])
    note = (f"scored on {points} held-out points"
            + (f" ({excluded} that no surface can project: reported, not scored)"
               if excluded else ""))
    if len(tied) > 1:
        note += ("; the surfaces are within one standard error of each other: the data cannot "
                 "rank them by prediction, the lowest score is kept")
    return {"scores_px": scores, "misses": misses, "points": points, "excluded": excluded,
            "tied": tied, "ranked": len(tied) == 1, "pick": pick, "note": note}


__all__ = ["predictive_rms", "surface_predictive_rms", "tied_with_best", "view_folds",
           "MAX_FOLDS", "cross_validate_starts", "rank_surface_cvs", "held_out_points", "in_sample_fold_mse", "cannot_tie"]
