"""Least-squares B-spline approximation with the covariance of the control points
(000 §2.3.3 (2.3.27)–(2.3.29), §4.2.2 (4.2.8)–(4.2.24); brief C8–C10).

Curve: data ``Q (n_q, D)`` at the uniform parameters ``ū_k = k/(n_q-1)``, design matrix
``A (n_q, n_c)``, ``P = A_I Q`` with the smoother ``A_I = (AᵀA)⁻¹Aᵀ`` (unweighted: "all Q have
the same accuracy", L1976). Surface: data on a full ``(n_qv, n_qu)`` grid; the normal equations
separate, ``P_k = A_I^v Q_k A_I^uᵀ`` per coordinate ``k``, i.e. ``vec P = (A_I^v ⊗ A_I^u) vec Q``.

Uncertainty. With independent data points of covariance ``Σ_Q,q (D×D)`` the control points are
linear in the data, ``P_a = Σ_q M_aq Q_q`` with ``M = A_I`` (curve) or ``A_I^v ⊗ A_I^u``
(surface), so

* ``Σ_PP[(a,k),(b,l)] = Σ_q M_aq M_bq Σ_Q,q[k,l]`` (the thesis's (4.2.17) and its surface form,
  which the thesis does not list, L2039; here stacked point-major: index ``a·D + k``);
* a spline point ``C(u) = Σ_a N_a(u) P_a = Σ_q w_q(u) Q_q`` with ``w(u) = N(u) M``, hence
  ``Σ_C(u) = Σ_q w_q(u)² Σ_Q,q`` — exactly (4.2.20)–(4.2.24) (``N_C Σ_PcPc N_Cᵀ`` over the active
  control points) but without forming ``Σ_PP``. The surface factorises: ``w = w^v ⊗ w^u``.

Numerics: the normal matrix of a clamped cubic B-spline basis on uniform data is banded and
well-conditioned for ``n_q > n_c``; it is solved by Cholesky-free ``lstsq`` for robustness.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from .basis import design_matrix, uniform_clamped_knots, uniform_parameters
from .tensor import BSplineCurve, BSplineSurface


def smoother(n_data: int, n_ctrl: int, p: int = 3, params=None) -> np.ndarray:
    """``A_I = (AᵀA)⁻¹Aᵀ`` (``n_ctrl × n_data``) for uniform data parameters and knots."""
    if n_data < n_ctrl:
        raise InputError(f"spline fit: {n_data} data points cannot determine {n_ctrl} control "
                         "points; use fewer control points or a smaller data spacing")
    knots = uniform_clamped_knots(n_ctrl, p)
    u = uniform_parameters(n_data) if params is None else np.asarray(params, float)
    A = design_matrix(u, knots, p)
    return np.linalg.lstsq(A, np.eye(n_data), rcond=None)[0]


def _data_cov(cov, shape, D):
    """Broadcast a data covariance spec to ``shape + (D, D)``: scalar variance, ``(D,)``
    variances, ``(D, D)``, or per point."""
    c = np.asarray(cov, dtype=np.float64)
    if c.ndim == 0:
        c = c * np.eye(D)
    elif c.shape == (D,):
        c = np.diag(c)
    return np.broadcast_to(c, tuple(shape) + (D, D))


class UncertainCurve(BSplineCurve):
    """A curve fitted by least squares, with its data covariance for propagation."""

    def __init__(self, ctrl, smoother_u, data_cov, p=3):
        super().__init__(ctrl, p=p)
        self.A_I = smoother_u
        self.data_cov = data_cov

    def control_cov(self) -> np.ndarray:
        """Full ``Σ_PP`` (``n_c·D`` square, point-major stacking)."""
        M = self.A_I
        S = np.einsum("aq,bq,qkl->akbl", M, M, self.data_cov)
        n, D = self.ctrl.shape
        return S.reshape(n * D, n * D)

    def point_cov(self, u) -> np.ndarray:
        """``Σ_C(u)`` ``(…, D, D)`` (C10)."""
        u = np.asarray(u, float)
        N = design_matrix(u.reshape(-1), self.knots, self.p)
        w = N @ self.A_I
        out = np.einsum("nq,qkl->nkl", w * w, self.data_cov)
        return out.reshape(u.shape + (self.dim, self.dim))

    def point_cov_active(self, u) -> np.ndarray:
        """The same by the thesis's literal (4.2.20)–(4.2.24): ``N_C Σ_PcPc N_Cᵀ`` with the
        active control points' block of ``Σ_PP`` (for cross-checks; slower)."""
        from .basis import ders_basis
        u = np.asarray(u, float).reshape(-1)
        span, B = ders_basis(u, self.knots, self.p)
        S = self.control_cov()
        D = self.dim
        out = np.zeros((u.size, D, D))
        for n in range(u.size):
            idx = np.concatenate([np.arange(D) + D * a for a in range(span[n] - self.p, span[n] + 1)])
            Nc = np.kron(B[n, 0], np.eye(D))
            out[n] = Nc @ S[np.ix_(idx, idx)] @ Nc.T
        return out


def fit_curve(Q, n_ctrl: int, p: int = 3, cov=0.0) -> UncertainCurve:
    """Approximate data ``Q (n_q, D)`` at uniform parameters by ``n_ctrl`` control points;
    ``cov`` is the data covariance (scalar, ``(D,)``, ``(D, D)`` or ``(n_q, D, D)``)."""
    Q = np.asarray(Q, dtype=np.float64)
    if Q.ndim == 1:
        Q = Q[:, None]
    A_I = smoother(len(Q), n_ctrl, p)
    return UncertainCurve(A_I @ Q, A_I, _data_cov(cov, Q.shape[:1], Q.shape[1]), p)


class UncertainSurface(BSplineSurface):
    """A tensor-product surface fitted by least squares to a full data grid, with the data
    covariance kept for exact propagation (see the module docstring)."""

    def __init__(self, ctrl, smoother_u, smoother_v, data_cov, p=3):
        super().__init__(ctrl, p=p)
        self.A_Iu = smoother_u
        self.A_Iv = smoother_v
        self.data_cov = data_cov           # (n_qv, n_qu, D, D)

    def control_cov(self) -> np.ndarray:
        """Full ``Σ_PP`` (``n_v·n_u·D`` square, index ``(j·n_u + i)·D + k``). Only for small
        grids: it is dense."""
        M = np.kron(self.A_Iv, self.A_Iu)                  # (nv*nu, nqv*nqu)
        C = self.data_cov.reshape(-1, self.dim, self.dim)
        S = np.einsum("aq,bq,qkl->akbl", M, M, C)
        n = M.shape[0] * self.dim
        return S.reshape(n, n)

    def data_weights(self, u, v):
        """``w^u (…, n_qu)`` and ``w^v (…, n_qv)``: a spline point as a combination of the data."""
        u, v = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
        Nu = design_matrix(u.reshape(-1), self.knots_u, self.p)
        Nv = design_matrix(v.reshape(-1), self.knots_v, self.p)
        return Nu @ self.A_Iu, Nv @ self.A_Iv

    def point_cov(self, u, v, du: int = 0, dv: int = 0) -> np.ndarray:
        """``Σ`` of ``∂^(du+dv)S(u, v)`` ``(…, D, D)`` (C10), from the data covariance."""
        u, v = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
        Nu = design_matrix(u.reshape(-1), self.knots_u, self.p, du)
        Nv = design_matrix(v.reshape(-1), self.knots_v, self.p, dv)
        wu = Nu @ self.A_Iu                 # (n, n_qu)
        wv = Nv @ self.A_Iv                 # (n, n_qv)
        T = np.einsum("na,bakl->nbkl", wu * wu, self.data_cov)
        out = np.einsum("nb,nbkl->nkl", wv * wv, T)
        return out.reshape(u.shape + (self.dim, self.dim))

    def point_cov_active(self, u, v) -> np.ndarray:
        """The same by the literal (4.2.20)–(4.2.24) with the active block of ``Σ_PP``."""
        u, v = np.broadcast_arrays(np.asarray(u, float).reshape(-1), np.asarray(v, float).reshape(-1))
        idx, w = self.weights(u, v)
        S = self.control_cov()
        D = self.dim
        out = np.zeros((u.size, D, D))
        for n in range(u.size):
            full = (idx[n][:, None] * D + np.arange(D)[None, :]).reshape(-1)
            Nc = np.kron(w[n], np.eye(D))
            out[n] = Nc @ S[np.ix_(full, full)] @ Nc.T
        return out


def fit_surface(Q, n_ctrl, p: int = 3, cov=0.0) -> UncertainSurface:
    """Approximate a data grid ``Q (n_qv, n_qu, D)`` (uniform parameters in u and v) by
    ``n_ctrl = (n_v, n_u)`` control points, separably (L778)."""
    Q = np.asarray(Q, dtype=np.float64)
    if Q.ndim == 2:
        Q = Q[..., None]
    nv, nu = n_ctrl
    A_Iu = smoother(Q.shape[1], nu, p)
    A_Iv = smoother(Q.shape[0], nv, p)
    if not np.all(np.isfinite(Q)):
        raise InputError("spline fit: the data grid has missing values; fill gaps first")
    P = np.einsum("ja,abd,ib->jid", A_Iv, Q, A_Iu)
    return UncertainSurface(P, A_Iu, A_Iv, _data_cov(cov, Q.shape[:2], Q.shape[2]), p)
