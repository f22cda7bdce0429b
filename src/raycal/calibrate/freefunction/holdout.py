"""Held-out checks of the joint field (:mod:`.joint`): k-fold over whole views and over points."""
from __future__ import annotations

import numpy as np

from ...models.freefunction import FreeFunctionModel
from ...tables import build_tables
from ..pose import refine_pose
from .joint import joint_field
from .views import predict

def joint_cv_views(base, data, poses, image_size, folds=3, spacing=None):
    """View-wise k-fold check of the joint field: per-point RMS of held-out views (poses
    re-estimated from their own points) with and without the field fitted on the other views."""
    act = [i for i in range(len(data)) if np.all(np.isfinite(poses[i]))]
    ssw, ssn, cnt = 0.0, 0.0, 0
    for k in range(folds):
        test = act[k::folds]
        use = [i in act and i not in test for i in range(len(data))]
        P = poses.copy()
        P[[i for i in range(len(data)) if not use[i]]] = np.nan
        f, _ = joint_field(base, data, P, image_size, spacing=spacing)
        u2d, d2u, _ = build_tables(f, image_size, n=16, step=8)
        m = FreeFunctionModel.wrap(base, u2d, d2u)
        for i in test:
            X, q, cov = data[i]
            for mod, acc in ((m, 0), (base, 1)):
                sol = refine_pose(mod, X, q, poses[i, :3], poses[i, 3:], cov, robust=True)
                r = q - predict(mod, sol.g, X)
                ok = np.all(np.isfinite(r), 1)      # every point scores (rejection would hide the field)
                if acc == 0:
                    ssw += float(np.sum(r[ok] ** 2)); cnt += int(ok.sum())
                else:
                    ssn += float(np.sum(r[ok] ** 2))
    cnt = max(cnt, 1)
    return float(np.sqrt(ssw / cnt)), float(np.sqrt(ssn / cnt))


def joint_cv_points(base, data, poses, image_size, spacing, folds=3, seed=0):
    """Point-wise k-fold check of the joint field at the calibration's own coverage: each fold
    holds out a random 1/k of every view's points, field and poses are fitted jointly on the
    rest (``joint_field(use=...)``), and the held-out points are scored with those poses.
    Returns the held-out per-point RMS (px). Whole held-out views (:func:`joint_cv_views`) also lose
    the coverage of a third of the views, which favours over-smooth fields; this criterion
    measures the interpolation error where the calibration has data."""
    rng = np.random.default_rng(seed)
    lab = [rng.permutation(len(d[1])) % folds for d in data]
    ss, cnt = 0.0, 0
    for k in range(folds):
        use = [lb != k for lb in lab]
        f, P = joint_field(base, data, poses, image_size, spacing=spacing, use=use)
        for i, (X, q, _) in enumerate(data):
            te = ~use[i]
            if not te.any() or not np.all(np.isfinite(P[i])):
                continue
            u = predict(base, P[i], X[te])
            r = q[te] - u - f(u)
            ok = np.all(np.isfinite(r), 1)
            ss += float(np.sum(r[ok] ** 2)); cnt += int(ok.sum())
    return float(np.sqrt(ss / max(cnt, 1)))
