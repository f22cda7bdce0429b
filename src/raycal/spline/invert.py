"""Point inversion (closest parameter) of B-spline curves and surfaces by Newton's method, with
its covariance (000 (2.3.5)–(2.3.18), (5.1.2)–(5.1.7), App. A.1; brief C4, C5, C11).

Curve: the root of ``f(u) = (C(u) − P)ᵀ C'(u)``, Newton step ``Δu = −f / f'`` with
``f' = |C'|² + (C − P)ᵀ C''`` (2.3.9). Surface: the root of ``f = (S − P)ᵀS_u``,
``g = (S − P)ᵀS_v``, Newton on the 2×2 Jacobian (2.3.15)
``B = [[|S_u|² + rᵀS_uu, S_uᵀS_v + rᵀS_uv], [S_uᵀS_v + rᵀS_uv, |S_v|² + rᵀS_vv]]``, ``r = S − P``.

Start values: the best of a dense sample (a few per knot span; the thesis uses span midpoints,
L679). Parameters are clamped to ``[0, 1]`` (the brief's [Inf] on (2.3.18)). Stopping: ``|r|``
below ``eps1`` (the cosines (2.3.10)/(2.3.18) are undefined there), or both cosines
``|S_uᵀr|/(|S_u||r|)`` and ``|S_vᵀr|/(|S_v||r|)`` below ``eps2``, or a step below ``eps_step``.

Covariance (implicit functions, (2.2.13)–(2.2.15)): ``Σ_uv = B⁻¹ A Σ Aᵀ B⁻ᵀ`` where ``A`` holds
the derivatives of ``(f, g)`` with respect to the uncertain quantities. For an active control
point ``P_ji`` (basis weight ``N_iN_j``), coordinate ``k`` — the corrected (A.1.10):
``∂f/∂P_ji,k = N_iN_j·S_u,k + N'_iN_j·r_k`` and ``∂g/∂P_ji,k = N_iN_j·S_v,k + N_iN'_j·r_k``.
For the query point: ``∂f/∂P = −S_u``, ``∂g/∂P = −S_v``.
"""
from __future__ import annotations

import numpy as np

from .basis import ders_basis


def _starts_1d(n_ctrl, p, per_span=8):
    n_spans = n_ctrl - p
    return np.linspace(0.0, 1.0, n_spans * per_span + 1)


def invert_curve(curve, P, eps1=1e-12, eps2=1e-12, eps_step=1e-15, max_iter=50):
    """Parameters ``u`` of the curve points closest to ``P (n, D)``; returns ``(u, distance)``."""
    P = np.asarray(P, dtype=np.float64).reshape(-1, curve.dim)
    us = _starts_1d(len(curve.ctrl), curve.p)
    Cs = curve(us)
    d2 = np.sum((P[:, None, :] - Cs[None]) ** 2, axis=-1)
    u = us[np.argmin(d2, axis=1)]
    active = np.ones(len(P), bool)
    for _ in range(max_iter):
        if not active.any():
            break
        C, C1, C2 = curve.derivatives(u[active], 2)
        r = C - P[active]
        f = np.sum(r * C1, -1)
        fp = np.sum(C1 * C1, -1) + np.sum(r * C2, -1)
        nr = np.linalg.norm(r, axis=-1)
        cos = np.abs(f) / np.maximum(np.linalg.norm(C1, axis=-1) * nr, 1e-300)
        step = np.where(fp > 0, -f / np.where(fp > 0, fp, 1.0), -np.sign(f) * 1e-3)
        unew = np.clip(u[active] + step, 0.0, 1.0)
        moved = np.abs(unew - u[active])
        u[active] = unew
        done = (nr < eps1) | (cos < eps2) | (moved < eps_step)
        idx = np.flatnonzero(active)
        active[idx[done]] = False
    dist = np.linalg.norm(curve(u) - P, axis=-1)
    return u, dist


def curve_inversion_cov(curve, u, P, ctrl_cov=None, point_cov=None):
    """``σ_u²`` of the inversion at the solutions ``u`` for a control-point covariance
    (full ``Σ_PP``, point-major) and/or query-point covariances ``(n, D, D)``."""
    P = np.asarray(P, float).reshape(-1, curve.dim)
    u = np.asarray(u, float).reshape(-1)
    C, C1, C2 = curve.derivatives(u, 2)
    r = C - P
    B = np.sum(C1 * C1, -1) + np.sum(r * C2, -1)
    span, Bs = ders_basis(u, curve.knots, curve.p, 1)
    D = curve.dim
    var = np.zeros(len(u))
    if ctrl_cov is not None:
        for n in range(len(u)):
            a = np.arange(span[n] - curve.p, span[n] + 1)
            A = (Bs[n, 0][:, None] * C1[n][None, :] + Bs[n, 1][:, None] * r[n][None, :]).reshape(-1)
            idx = (a[:, None] * D + np.arange(D)).reshape(-1)
            var[n] += A @ ctrl_cov[np.ix_(idx, idx)] @ A
    if point_cov is not None:
        S = np.broadcast_to(np.asarray(point_cov, float), (len(u), D, D))
        var += np.einsum("nk,nkl,nl->n", C1, S, C1)
    return var / B ** 2


def invert_surface(surf, P, eps1=1e-12, eps2=1e-12, eps_step=1e-15, max_iter=50, per_span=4):
    """Parameters ``(u, v)`` of the surface points closest to ``P (n, D)``; returns
    ``(uv (n, 2), distance (n,))``."""
    P = np.asarray(P, dtype=np.float64).reshape(-1, surf.dim)
    nv, nu = surf.shape
    gu = _starts_1d(nu, surf.p, per_span)
    gv = _starts_1d(nv, surf.p, per_span)
    GU, GV = np.meshgrid(gu, gv)
    Ss = surf(GU.ravel(), GV.ravel())
    best = np.empty(len(P), int)
    for s in range(0, len(P), 2048):            # bounded memory
        d2 = np.sum((P[s:s + 2048, None, :] - Ss[None]) ** 2, axis=-1)
        best[s:s + 2048] = np.argmin(d2, axis=1)
    uv = np.stack([GU.ravel()[best], GV.ravel()[best]], -1)
    active = np.ones(len(P), bool)
    for _ in range(max_iter):
        if not active.any():
            break
        a = np.flatnonzero(active)
        Dv = surf.derivatives(uv[a, 0], uv[a, 1], 2)
        r = Dv[(0, 0)] - P[a]
        Su, Sv = Dv[(1, 0)], Dv[(0, 1)]
        f = np.sum(r * Su, -1)
        g = np.sum(r * Sv, -1)
        nr = np.linalg.norm(r, axis=-1)
        c1 = np.abs(f) / np.maximum(np.linalg.norm(Su, axis=-1) * nr, 1e-300)
        c2 = np.abs(g) / np.maximum(np.linalg.norm(Sv, axis=-1) * nr, 1e-300)
        J = np.empty((len(a), 2, 2))
        J[:, 0, 0] = np.sum(Su * Su, -1) + np.sum(r * Dv[(2, 0)], -1)
        J[:, 0, 1] = J[:, 1, 0] = np.sum(Su * Sv, -1) + np.sum(r * Dv[(1, 1)], -1)
        J[:, 1, 1] = np.sum(Sv * Sv, -1) + np.sum(r * Dv[(0, 2)], -1)
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] ** 2
        good = np.abs(det) > 1e-300
        det = np.where(good, det, 1.0)
        du = -(J[:, 1, 1] * f - J[:, 0, 1] * g) / det
        dv = -(-J[:, 1, 0] * f + J[:, 0, 0] * g) / det
        step = np.stack([du, dv], -1)
        step[~good] = 0.0
        new = np.clip(uv[a] + step, 0.0, 1.0)
        moved = np.abs(new - uv[a]).max(-1)
        uv[a] = new
        done = (nr < eps1) | ((c1 < eps2) & (c2 < eps2)) | (moved < eps_step) | ~good
        active[a[done]] = False
    dist = np.linalg.norm(surf(uv[:, 0], uv[:, 1]) - P, axis=-1)
    return uv, dist


def surface_inversion_jacobians(surf, uv, P):
    """``B (n, 2, 2)`` = ∂(f, g)/∂(u, v), the active control indices ``(n, (p+1)²)`` (flat,
    ``j·n_u + i``), ``A_ctrl (n, 2, (p+1)², D)`` = ∂(f, g)/∂P_ji,k and ``A_pt (n, 2, D)``."""
    P = np.asarray(P, float).reshape(-1, surf.dim)
    uv = np.asarray(uv, float).reshape(-1, 2)
    Dv = surf.derivatives(uv[:, 0], uv[:, 1], 2)
    r = Dv[(0, 0)] - P
    Su, Sv = Dv[(1, 0)], Dv[(0, 1)]
    B = np.empty((len(P), 2, 2))
    B[:, 0, 0] = np.sum(Su * Su, -1) + np.sum(r * Dv[(2, 0)], -1)
    B[:, 0, 1] = B[:, 1, 0] = np.sum(Su * Sv, -1) + np.sum(r * Dv[(1, 1)], -1)
    B[:, 1, 1] = np.sum(Sv * Sv, -1) + np.sum(r * Dv[(0, 2)], -1)
    idx, w = surf.weights(uv[:, 0], uv[:, 1])
    _, wu = surf.weights(uv[:, 0], uv[:, 1], du=1)
    _, wv = surf.weights(uv[:, 0], uv[:, 1], dv=1)
    A = np.empty((len(P), 2, idx.shape[1], surf.dim))
    A[:, 0] = w[..., None] * Su[:, None, :] + wu[..., None] * r[:, None, :]
    A[:, 1] = w[..., None] * Sv[:, None, :] + wv[..., None] * r[:, None, :]
    return B, idx, A, np.stack([-Su, -Sv], 1)


def surface_inversion_cov(surf, uv, P, ctrl_cov=None, point_cov=None):
    """``Σ_uv (n, 2, 2)`` of the inversion (C11) from a full control covariance ``Σ_PP``
    (point-major) and/or query-point covariances ``(n, D, D)``."""
    B, idx, A, Ap = surface_inversion_jacobians(surf, uv, P)
    D = surf.dim
    n = len(B)
    M = np.zeros((n, 2, 2))
    if ctrl_cov is not None:
        for k in range(n):
            full = (idx[k][:, None] * D + np.arange(D)[None, :]).reshape(-1)
            Ak = A[k].reshape(2, -1)
            M[k] += Ak @ ctrl_cov[np.ix_(full, full)] @ Ak.T
    if point_cov is not None:
        S = np.broadcast_to(np.asarray(point_cov, float), (n, D, D))
        M += Ap @ S @ np.swapaxes(Ap, 1, 2)
    Bi = np.linalg.inv(B)
    return Bi @ M @ np.swapaxes(Bi, 1, 2)
