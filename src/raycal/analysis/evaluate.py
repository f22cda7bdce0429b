"""Held-out evaluation (CONVENTIONS §3 ``raycal evaluate``) and k-fold cross-validation over views.

Held-out protocol: the intrinsics stay fixed; every view's pose is re-estimated robustly from its
own points (:func:`raycal.calibrate.pose.estimate_pose`: PnP on bearing vectors + Huber LM with
outlier rejection); the reported ``rms_px`` is the per-point RMS over **all** points of the posed
views that the model can project (``rms_inliers_px`` over the points the robust pose kept).
Cross-validation: views are split into ``k`` folds; each fold is evaluated with the model
calibrated on the other folds; the pooled RMS is ``sqrt(Σ e² / Σ n)`` over all folds.
"""
from __future__ import annotations

import numpy as np

from ..errors import DegenerateError, InputError


def evaluate(model, obs, *, robust=True) -> dict:
    """``{"rms_px", "views", "points", ...}`` of ``model`` on ``obs`` (held-out protocol)."""
    from ..calibrate.pose import estimate_pose
    if tuple(model.image_size) != tuple(obs.image_size):
        raise InputError(f"model image size {list(model.image_size)} differs from the observations' "
                         f"{list(obs.image_size)}; evaluate on images of the same camera")
    ssq = ssq_in = 0.0
    n = n_in = 0
    n_bad = 0
    views = []
    failed = []
    for i, v in enumerate(obs.views):
        X = obs.object_points(v)
        if len(X) < 6:
            failed.append(i)
            continue
        try:
            pose, inl, r = estimate_pose(model, X, v.pixels, robust=robust)
        except (DegenerateError, np.linalg.LinAlgError):
            failed.append(i)
            continue
        fin = np.all(np.isfinite(r), axis=1)
        e2 = np.sum(r[fin] ** 2, axis=1)
        ssq += float(e2.sum())
        n += int(fin.sum())
        n_bad += int((~fin).sum())
        ii = inl & fin
        ssq_in += float(np.sum(r[ii] ** 2))
        n_in += int(ii.sum())
        views.append({"view": i, "image": v.image, "points": int(fin.sum()),
                      "rms_px": float(np.sqrt(e2.mean())) if fin.any() else float("nan"),
                      "pose": pose.tolist()})
    if not views:
        raise DegenerateError("no view of the observations could be posed with this model")
    return {"rms_px": float(np.sqrt(ssq / max(n, 1))), "views": len(views), "points": n,
            "rms_inliers_px": float(np.sqrt(ssq_in / max(n_in, 1))), "outliers": n - n_in,
            "unprojectable": n_bad, "failed_views": failed, "per_view": views}


def folds(n_views: int, k: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n_views)
    return [np.sort(perm[j::k]) for j in range(k)]


def cross_validate(obs, model, *, k=5, seed=0, **calib_kw) -> dict:
    """k-fold cross-validation over views: ``{"rms_px" (pooled held-out), "folds": [...]}``."""
    from ..calibrate import calibrate
    V = len(obs.views)
    if V < 4:
        raise DegenerateError(f"cross-validation needs ≥ 4 views, got {V}")
    k = int(min(k, V))
    ssq = 0.0
    n = 0
    out = []
    for test in folds(V, k, seed):
        train = np.setdiff1d(np.arange(V), test)
        res = calibrate(obs.subset(train), model, **calib_kw)
        ev = evaluate(res.model, obs.subset(test))
        ssq += ev["rms_px"] ** 2 * ev["points"]
        n += ev["points"]
        out.append({"test_views": test.tolist(), "train_rms_px": res.rms_px, "test_rms_px": ev["rms_px"],
                    "points": ev["points"]})
    return {"rms_px": float(np.sqrt(ssq / max(n, 1))), "points": n, "k": k, "folds": out}
