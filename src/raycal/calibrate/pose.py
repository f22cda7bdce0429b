"""Robust pose of a target in one view for a known camera model (any field of view).

1. Back-project the pixels to unit bearing vectors ``d`` (any model, central or not: the
   direction of its back-projected Plücker line).
2. Rotate the bearings so that their mean direction is the optical axis of a virtual pinhole
   (``Q``), which keeps every bearing of a view spanning less than ~170° finite in normalised
   coordinates; run ``cv2.solvePnPRansac`` with ``K = I`` on ``(x/z, y/z)`` of the rotated bearings
   (threshold as an angle), so rays beyond 90° from the optical axis are handled.
3. Undo the rotation (``X_cam = Qᵀ(R' X + t')``) and refine the pose by Levenberg–Marquardt on the
   pixel reprojection error (raycal's solver, Huber loss, outlier rejection).
"""
from __future__ import annotations

import numpy as np

from ..errors import DegenerateError
from ..geometry import so3


def _rotation_to_axis(m):
    """A rotation ``Q`` with ``Q m = e_z`` (m unit)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(m, z)
    s = np.linalg.norm(v)
    c = float(m @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return so3.exp(v / s * np.arctan2(s, c))


def _pnp_candidates(d, X, ransac=True, thresh_rad=None, plain=True):
    """Pose hypotheses ``(rvec, tvec)`` from bearings ``d`` by PnP in a rotated virtual pinhole:
    on all points (``plain``) and by RANSAC (``ransac``)."""
    import cv2
    ok = np.all(np.isfinite(d), axis=1)
    if ok.sum() < 4:
        return []
    m = d[ok].mean(axis=0)
    if np.linalg.norm(m) < 1e-6:
        return []
    Q = _rotation_to_axis(m / np.linalg.norm(m))
    e = d @ Q.T
    use = ok & (e[:, 2] > 0.05)
    if use.sum() < 4:
        return []
    xy = e[use, :2] / e[use, 2:3]
    Xu = X[use]
    K = np.eye(3)
    out = []

    def add(rv, tv):
        Rp = so3.exp(np.asarray(rv, float).ravel())
        out.append((so3.log(Q.T @ Rp), Q.T @ np.asarray(tv, float).ravel()))

    flags = [cv2.SOLVEPNP_SQPNP] if hasattr(cv2, "SOLVEPNP_SQPNP") else []
    flags += [cv2.SOLVEPNP_EPNP, cv2.SOLVEPNP_ITERATIVE]
    for fl in (flags if plain else []):
        try:
            okk, rv, tv = cv2.solvePnP(Xu.reshape(-1, 1, 3), xy.reshape(-1, 1, 2), K, None, flags=fl)
            if okk:
                add(rv, tv)
                break
        except cv2.error:
            continue
    if ransac and use.sum() >= 6:
        # threshold: an angle, widened by the stretch of the tangent plane at the widest ray
        cosmax = float(np.min(e[use, 2]))
        th = (thresh_rad if thresh_rad is not None else 0.01) / max(cosmax, 0.1) ** 2
        try:
            okk, rv, tv, inl = cv2.solvePnPRansac(
                Xu.reshape(-1, 1, 3), xy.reshape(-1, 1, 2), K, None, iterationsCount=300,
                reprojectionError=float(th), confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
            if okk and inl is not None and len(inl) >= 6:
                ii = inl.ravel()
                okk, rv, tv = cv2.solvePnP(Xu[ii].reshape(-1, 1, 3), xy[ii].reshape(-1, 1, 2), K, None,
                                           rv, tv, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
                if okk:
                    add(rv, tv)
        except cv2.error:
            pass
    return out


def _median_error(model, X, q, pose):
    Y = so3.transform(pose[:3], pose[3:], X)
    uv = model.project(Y)
    e = np.linalg.norm(uv - q, axis=1)
    e[~np.isfinite(e)] = 1e9
    return float(np.median(e))


def _median_errors(model, X, q, poses):
    """:func:`_median_error` of each of ``poses`` (the views' points ``X``/``q`` per pose, or
    one ``(X, q)`` for all), with one projection of all their points (the projection is per
    point, so each value is the one of :func:`_median_error`)."""
    if not len(poses):
        return []
    Xs = X if isinstance(X, list) else [X] * len(poses)
    qs = q if isinstance(q, list) else [q] * len(poses)
    Y = np.concatenate([so3.transform(p[:3], p[3:], Xi) for p, Xi in zip(poses, Xs)])
    e = np.linalg.norm(model.project(Y) - np.concatenate(qs), axis=1)
    e[~np.isfinite(e)] = 1e9
    ends = np.cumsum([len(qi) for qi in qs])
    return [float(np.median(e[s1 - len(qi):s1])) for qi, s1 in zip(qs, ends)]


def refine_pose(model, X, q, rvec, tvec, cov=None, robust=True):
    """LM refinement of one pose with fixed intrinsics (Huber loss + outlier rejection).

    Returns the solver :class:`~raycal.solver.Solution` (``g`` = [r | t])."""
    from ..solver import solve
    from .problem import FixedModelPoseProblem
    prob = FixedModelPoseProblem(model, X, q, cov)
    return solve(prob, np.concatenate([rvec, tvec]), None, loss="huber" if robust else "linear",
                 reject=robust, covariance=False)


def _best_hypothesis(model, X, q, *, robust=True, candidates=(), ransac_skip_px=None):
    """The pose hypothesis of :func:`estimate_pose` with the smallest median pixel error:
    ``(pose (6,), its median error)``."""
    X = np.asarray(X, float)
    q = np.asarray(q, float)
    d = model.backproject(q)[:, :3]
    if robust and ransac_skip_px is not None:
        hyps = [np.concatenate(h) for h in _pnp_candidates(d, X, ransac=False)]
        hyps += [np.asarray(c, float) for c in candidates if np.all(np.isfinite(c))]
        errs = _median_errors(model, X, q, hyps)
        if not (errs and min(errs) <= ransac_skip_px):
            hr = [np.concatenate(h) for h in _pnp_candidates(d, X, ransac=True, plain=False)]
            hyps += hr
            errs += _median_errors(model, X, q, hr)
    else:
        hyps = [np.concatenate(h) for h in _pnp_candidates(d, X, ransac=robust)]
        hyps += [np.asarray(c, float) for c in candidates if np.all(np.isfinite(c))]
        errs = _median_errors(model, X, q, hyps)
    if not hyps:
        raise DegenerateError("no pose hypothesis for the view (too few valid rays)")
    i = int(np.argmin(errs))
    return hyps[i], float(errs[i])


def estimate_pose(model, X, q, cov=None, *, robust=True, candidates=(), ransac_skip_px=None):
    """Robust pose of one view: ``(pose (6,), inliers (K,), residuals (K,2))``.

    Hypotheses: PnP on the model's bearing vectors (plain and RANSAC) and any given
    ``candidates`` (6-vectors); the one with the smallest median pixel error is refined by LM.
    ``ransac_skip_px``: no RANSAC if a plain hypothesis or a candidate already has a median
    error at most this (pixels): such a start lies in the basin of the robust refinement, which
    reaches the same pose (``None``: always RANSAC, for a final pose as in held-out evaluation).
    Works for any model whose ``backproject`` gives directions (for a non-central model the seed
    ignores the small ray offsets and LM removes their effect)."""
    X = np.asarray(X, float)
    q = np.asarray(q, float)
    best, err = _best_hypothesis(model, X, q, robust=robust, candidates=candidates,
                                 ransac_skip_px=ransac_skip_px)
    sol = refine_pose(model, X, q, best[:3], best[3:], cov, robust=robust)
    if not np.all(np.isfinite(sol.g)) or _median_error(model, X, q, sol.g) > 2.0 * err + 0.5:
        sol = refine_pose(model, X, q, best[:3], best[3:], cov, robust=False)
    return sol.g, sol.inliers[0], sol.residuals[0]


def estimate_poses(model, views, used, candidates, *, ransac_skip_px=None):
    """Robust poses of all ``used`` views at once with fixed intrinsics: the hypothesis of
    :func:`estimate_pose` per view, then ONE joint robust refinement of all poses (the blocks of
    one sparse problem, Huber + outlier rejection; per-view solver runs cost a Python solve per
    view). A view whose refined pose is clearly worse than its hypothesis (median error above
    ``2 e + 0.5`` px, as in :func:`estimate_pose`) gets the plain least-squares pose of
    :func:`refine_pose`. ``views``: ``(X, q, cov)`` per view; ``candidates``: ``(V, 6)`` start
    poses (NaN rows: none). Returns ``(poses (V, 6), posed (V,) bool)``; views without a
    hypothesis are not posed (their candidate kept if finite)."""
    from ..solver import solve
    from .problem import ReprojectionProblem
    V = len(views)
    P = np.array(candidates, dtype=np.float64).reshape(V, 6)
    errs = np.full(V, np.inf)
    hyp = np.zeros(V, bool)
    for i in np.flatnonzero(used):
        X, q, _ = views[i]
        try:
            P[i], errs[i] = _best_hypothesis(model, X, q, candidates=[P[i]],
                                             ransac_skip_px=ransac_skip_px)
            hyp[i] = True
        except (DegenerateError, np.linalg.LinAlgError):
            pass
    act = hyp & np.all(np.isfinite(P), axis=1)
    if act.any():
        prob = ReprojectionProblem(model, views)
        free = np.zeros(model.n_params, bool)
        sol = solve(prob, model.params, np.where(np.isfinite(P), P, 0.0), free=free, active=act.copy(),
                    loss="huber", reject=True, covariance=False, min_block_inliers=1)
        # the refined poses' median errors, one projection for all views
        chk = [i for i in np.flatnonzero(act) if sol.active[i] and np.all(np.isfinite(sol.L[i]))]
        med = dict(zip(chk, _median_errors(model, [views[i][0] for i in chk],
                                           [np.asarray(views[i][1], float) for i in chk],
                                           [sol.L[i] for i in chk])))
        for i in np.flatnonzero(act):
            X, q, cov = views[i]
            g = sol.L[i]
            if i not in med or med[i] > 2.0 * errs[i] + 0.5:
                g = refine_pose(model, X, q, P[i, :3], P[i, 3:], cov, robust=False).g
            if np.all(np.isfinite(g)):
                P[i] = g
    return P, np.all(np.isfinite(P), axis=1) & np.asarray(used, bool)
