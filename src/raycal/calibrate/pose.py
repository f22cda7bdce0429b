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


def pose_from_bearings(d, X, *, ransac=True, thresh_rad=None, planar=None):
    """Pose ``(rvec, tvec)`` with ``d ∝ R X + t`` from unit bearings ``d (K,3)`` and object points.

    Returns ``(rvec, tvec, inlier mask)``; raises :class:`DegenerateError` if it cannot."""
    import cv2
    d = np.asarray(d, float)
    X = np.asarray(X, float)
    ok = np.all(np.isfinite(d), axis=1)
    if ok.sum() < 4:
        raise DegenerateError("fewer than 4 points with valid rays in the view")
    m = d[ok].mean(axis=0)
    if np.linalg.norm(m) < 1e-6:
        raise DegenerateError("view rays span the whole sphere; cannot seed its pose")
    Q = _rotation_to_axis(m / np.linalg.norm(m))
    e = d @ Q.T
    use = ok & (e[:, 2] > 0.05)
    if use.sum() < 4:
        raise DegenerateError("too few rays in front of the view's mean direction")
    xy = e[use, :2] / e[use, 2:3]
    Xu = X[use]
    if thresh_rad is None:
        thresh_rad = 0.004
    K = np.eye(3)
    inl_mask = np.zeros(len(d), bool)
    success = False
    if ransac and use.sum() >= 6:
        try:
            success, rv, tv, inl = cv2.solvePnPRansac(
                Xu.reshape(-1, 1, 3), xy.reshape(-1, 1, 2), K, None, iterationsCount=200,
                reprojectionError=float(thresh_rad), confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        except cv2.error:
            success = False
        if success and inl is not None and len(inl) >= 4:
            idx = np.flatnonzero(use)[inl.ravel()]
            inl_mask[idx] = True
            try:
                success, rv, tv = cv2.solvePnP(X[inl_mask].reshape(-1, 1, 3),
                                               (e[inl_mask, :2] / e[inl_mask, 2:3]).reshape(-1, 1, 2),
                                               K, None, rv, tv, useExtrinsicGuess=True,
                                               flags=cv2.SOLVEPNP_ITERATIVE)
            except cv2.error:
                pass
        else:
            success = False
    if not success:
        flags = cv2.SOLVEPNP_SQPNP if hasattr(cv2, "SOLVEPNP_SQPNP") else cv2.SOLVEPNP_EPNP
        try:
            success, rv, tv = cv2.solvePnP(Xu.reshape(-1, 1, 3), xy.reshape(-1, 1, 2), K, None,
                                           flags=flags)
        except cv2.error:
            success = False
        inl_mask = use.copy()
        if not success:
            raise DegenerateError("no pose found for the view (PnP failed)")
    Rp = so3.exp(np.asarray(rv, float).ravel())
    R = Q.T @ Rp
    t = Q.T @ np.asarray(tv, float).ravel()
    return so3.log(R), t, inl_mask


def refine_pose(model, X, q, rvec, tvec, cov=None, robust=True):
    """LM refinement of one pose with fixed intrinsics (Huber loss + outlier rejection).

    Returns the solver :class:`~raycal.solver.Solution` (``g`` = [r | t])."""
    from ..solver import solve
    from .problem import FixedModelPoseProblem
    prob = FixedModelPoseProblem(model, X, q, cov)
    return solve(prob, np.concatenate([rvec, tvec]), None, loss="huber" if robust else "linear",
                 reject=robust, covariance=False)


def estimate_pose(model, X, q, cov=None, *, robust=True):
    """Robust pose of one view: ``(pose (6,), inliers (K,), residuals (K,2))``.

    Works for any model whose ``backproject`` gives directions (central or not; for a
    non-central model the seed ignores the small ray offsets and LM removes their effect)."""
    X = np.asarray(X, float)
    q = np.asarray(q, float)
    L = model.backproject(q)
    d = L[:, :3]
    rv, tv, _ = pose_from_bearings(d, X, ransac=robust)
    sol = refine_pose(model, X, q, rv, tv, cov, robust=robust)
    return sol.g, sol.inliers[0], sol.residuals[0]
