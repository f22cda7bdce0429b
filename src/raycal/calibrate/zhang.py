"""The perspective start of planar-target calibration (Zhang 2000, as OpenCV's calibrateCamera).

Per view a homography ``H ∝ K [r₁ r₂ t]`` from the board plane to the pixels (normalised DLT).
With the principal point at the image centre (OpenCV's ``initIntrinsicParams2D``), the two
orthogonality constraints of the image of the absolute conic ``ω = diag(1/fx², 1/fy², 1)``,
``h₁ᵀ ω h₂ = 0`` and ``h₁ᵀ ω h₁ = h₂ᵀ ω h₂``, are linear in ``(1/fx², 1/fy²)`` and are solved over
all views; then ``[r₁ r₂ t] = K⁻¹ H / |K⁻¹ h₁|`` (sign: board in front), ``R`` orthonormalised,
and each pose refined by plain least squares over all its points (as OpenCV's
``findExtrinsicCameraParams2``; the joint refinement takes these poses as they are).

This is the start OpenCV's pinhole-family fit descends from; :func:`raycal.calibrate.calibrate`
runs it beside the generic (any field of view) start and keeps the better final fit, so a
perspective model converges at least to the minimum OpenCV's own procedure reaches.
"""
from __future__ import annotations

import numpy as np

from ..geometry import so3
from .init import plane_frame


def _normalizer(p):
    """Similarity ``T`` moving points ``p (K, 2)`` to zero mean and RMS distance √2."""
    m = p.mean(axis=0)
    s = np.sqrt(2.0) / max(float(np.sqrt(np.mean(np.sum((p - m) ** 2, axis=1)))), 1e-300)
    return np.array([[s, 0.0, -s * m[0]], [0.0, s, -s * m[1]], [0.0, 0.0, 1.0]])


def homography(xy, q):
    """Plane points ``xy (K, 2)`` → pixels ``q (K, 2)`` by the normalised DLT; ``None`` if the
    points do not determine it (fewer than 4, collinear)."""
    if len(xy) < 4:
        return None
    Ta, Tb = _normalizer(xy), _normalizer(q)
    a = np.c_[xy, np.ones(len(xy))] @ Ta.T
    b = np.c_[q, np.ones(len(q))] @ Tb.T
    z = np.zeros_like(a)
    M = np.concatenate([np.c_[a, z, -b[:, :1] * a], np.c_[z, a, -b[:, 1:2] * a]])
    _, s, Vt = np.linalg.svd(M, full_matrices=False)
    if s[-2] <= 1e-9 * s[0]:                   # not a unique null vector: degenerate points
        return None
    H = np.linalg.solve(Tb, Vt[-1].reshape(3, 3) @ Ta)
    return H / H[2, 2] if abs(H[2, 2]) > 1e-300 else H


def _focals(Hs, c):
    """``(fx, fy)`` from the homographies with the principal point ``c`` (OpenCV's
    ``initIntrinsicParams2D``); one common focal if the two-focal system is not positive;
    ``None`` if neither is."""
    T = np.array([[1.0, 0.0, -c[0]], [0.0, 1.0, -c[1]], [0.0, 0.0, 1.0]])
    rows, rhs = [], []
    for H in Hs:
        G = T @ H
        h1, h2 = G[:, 0], G[:, 1]
        rows.append([h1[0] * h2[0], h1[1] * h2[1]])
        rhs.append(-h1[2] * h2[2])
        rows.append([h1[0] ** 2 - h2[0] ** 2, h1[1] ** 2 - h2[1] ** 2])
        rhs.append(-(h1[2] ** 2 - h2[2] ** 2))
    A, b = np.array(rows), np.array(rhs)
    sc = np.maximum(np.linalg.norm(A, axis=0), 1e-300)
    ab = np.linalg.lstsq(A / sc, b, rcond=None)[0] / sc
    if np.all(ab > 0) and np.all(np.isfinite(ab)):
        return 1.0 / np.sqrt(ab)
    a1 = A.sum(axis=1)
    w = float(a1 @ b) / max(float(a1 @ a1), 1e-300)
    if w > 0 and np.isfinite(w):
        f = 1.0 / np.sqrt(w)
        return np.array([f, f])
    return None


def _pose(H, K, o, Q):
    """Pose ``[rotation vector | t]`` of the object frame from ``H`` (plane frame ``o, Q``)."""
    B = np.linalg.solve(K, H)
    lam = 1.0 / max(np.linalg.norm(B[:, 0]), 1e-300)
    if B[2, 2] * lam < 0:                      # the board in front of the camera
        lam = -lam
    r1, r2, t = B[:, 0] * lam, B[:, 1] * lam, B[:, 2] * lam
    U, _, Vt = np.linalg.svd(np.stack([r1, r2, np.cross(r1, r2)], 1))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    Rw = R @ Q.T                               # X_plane = Qᵀ (X − o)
    return np.concatenate([so3.log(Rw), t - Rw @ o])


def zhang_init(views, image_size):
    """Pinhole start from planar views ``[(X_obj (K,3), pixels (K,2)), ...]``: ``(K (3,3),
    poses (V, 6))`` (NaN rows for views without a homography), or ``None`` when the targets
    are not planar or fewer than 2 views give a homography."""
    w, h = image_size
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    frames, Hs = [], []
    for X, q in views:
        pf = plane_frame(np.asarray(X, float))
        if pf is None:
            return None
        H = homography(pf[2], np.asarray(q, float))
        frames.append(pf)
        Hs.append(H)
    good = [H for H in Hs if H is not None]
    if len(good) < 2:
        return None
    f = _focals(good, c)
    if f is None:
        return None
    K = np.array([[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]])
    P = np.full((len(views), 6), np.nan)
    for i, (H, (o, Q, _)) in enumerate(zip(Hs, frames)):
        if H is not None:
            P[i] = _pose(H, K, o, Q)
    return K, P


#: a model "contains" the start pinhole when it reproduces its rays to this many pixels (an
#: exact fit, at round-off level; a fisheye model's approximation of a pinhole is far coarser)
EXACT_PX = 1e-6


def perspective_start(cls, views, image_size, *, config=None, fixed=()):
    """The requested model fitted to the rays of the :func:`zhang_init` pinhole:
    ``(model, poses (V, 6) refined by plain least squares, ray-fit RMS px)``, or ``None`` where there is no such start
    (non-planar targets, no positive focal) or the model does not contain that pinhole exactly
    (it is not of the perspective family; its own generic start is the one to use)."""
    from ..errors import DegenerateError
    from .init import fit_model_to_rays
    z = zhang_init(views, image_size)
    if z is None:
        return None
    K, P = z
    q = np.concatenate([np.asarray(q, float) for _, q in views])
    d = np.c_[q, np.ones(len(q))] @ np.linalg.inv(K).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    try:
        m0, rms = fit_model_to_rays(cls, image_size, q, d, centre=K[:2, 2],
                                    focal=float(np.sqrt(K[0, 0] * K[1, 1])), config=config,
                                    fixed=fixed, good_px=EXACT_PX)
    except (DegenerateError, ValueError, np.linalg.LinAlgError):
        return None
    if not rms <= EXACT_PX:
        return None
    return m0, _ls_poses(m0, views, P), rms


def _ls_poses(m0, views, P):
    """Every view's homography pose refined by plain least squares on all its points with the
    start model's formula (OpenCV's ``findExtrinsicCameraParams2`` step): the joint refinement
    then starts where OpenCV's does. (A robust pose would discount exactly the points a
    distortion-free start cannot explain — the wide-angle border — and start elsewhere.)"""
    from .pose import refine_pose
    mu = m0.unrestricted()
    out = P.copy()
    for i, (X, q) in enumerate(views):
        if not np.all(np.isfinite(P[i])):
            continue
        try:
            g = refine_pose(mu, X, q, P[i, :3], P[i, 3:], robust=False).g
        except (np.linalg.LinAlgError, ValueError):
            continue
        if np.all(np.isfinite(g)):
            out[i] = g
    return out
