"""Cubic (any degree) B-spline curves ``C(u) = Σ_i N_i(u) P_i`` and tensor-product surfaces
``S(u, v) = Σ_j Σ_i N_i(u) N_j(v) P_ji`` with control points of any dimension ``D``
(000 (2.3.2), (2.3.4); derivatives (2.3.8), (2.3.13)).

Control points of a curve have shape ``(n_u, D)``; of a surface ``(n_v, n_u, D)`` (rows follow v,
like image rows, columns follow u). Parameters live on ``[0, 1]``; outside, the end polynomial
pieces are extrapolated (callers that need a domain check do it themselves).
"""
from __future__ import annotations

import numpy as np

from .basis import ders_basis, uniform_clamped_knots


class BSplineCurve:
    """A B-spline curve with clamped knots ``knots`` and control points ``ctrl (n, D)``."""

    def __init__(self, ctrl, knots=None, p: int = 3):
        self.ctrl = np.asarray(ctrl, dtype=np.float64)
        if self.ctrl.ndim == 1:
            self.ctrl = self.ctrl[:, None]
        self.p = int(p)
        self.knots = (uniform_clamped_knots(len(self.ctrl), p) if knots is None
                      else np.asarray(knots, dtype=np.float64))
        if len(self.knots) != len(self.ctrl) + p + 1:
            raise ValueError("knot vector length must be n_ctrl + p + 1")

    @property
    def dim(self) -> int:
        return self.ctrl.shape[-1]

    def __call__(self, u, der: int = 0) -> np.ndarray:
        """``d^der C / du^der`` at ``u`` (any shape) → ``u.shape + (D,)``."""
        return self.derivatives(u, der)[der]

    def derivatives(self, u, nder: int = 0) -> list[np.ndarray]:
        """``[C, C', …, C^(nder)]`` at ``u``."""
        u = np.asarray(u, dtype=np.float64)
        span, B = ders_basis(u, self.knots, self.p, nder)
        idx = span[..., None] - self.p + np.arange(self.p + 1)       # (..., p+1)
        P = self.ctrl[idx]                                           # (..., p+1, D)
        return [np.einsum("...r,...rd->...d", B[..., k, :], P) for k in range(nder + 1)]


class BSplineSurface:
    """A tensor-product B-spline surface, control grid ``ctrl (n_v, n_u, D)``."""

    def __init__(self, ctrl, knots_u=None, knots_v=None, p: int = 3):
        self.ctrl = np.asarray(ctrl, dtype=np.float64)
        if self.ctrl.ndim == 2:
            self.ctrl = self.ctrl[..., None]
        self.p = int(p)
        nv, nu = self.ctrl.shape[:2]
        self.knots_u = uniform_clamped_knots(nu, p) if knots_u is None else np.asarray(knots_u, float)
        self.knots_v = uniform_clamped_knots(nv, p) if knots_v is None else np.asarray(knots_v, float)
        if len(self.knots_u) != nu + p + 1 or len(self.knots_v) != nv + p + 1:
            raise ValueError("knot vector lengths must be n_ctrl + p + 1 in u and v")

    @property
    def dim(self) -> int:
        return self.ctrl.shape[-1]

    @property
    def shape(self) -> tuple[int, int]:
        """Control grid ``(n_v, n_u)``."""
        return self.ctrl.shape[:2]

    def active(self, u, v, nder: int = 0):
        """Active control points and basis values: ``(iu, iv, Bu, Bv)`` with ``iu (..., p+1)``
        the control columns, ``iv`` the rows, ``Bu (..., nder+1, p+1)``, ``Bv`` likewise."""
        su, Bu = ders_basis(u, self.knots_u, self.p, nder)
        sv, Bv = ders_basis(v, self.knots_v, self.p, nder)
        r = np.arange(self.p + 1)
        return su[..., None] - self.p + r, sv[..., None] - self.p + r, Bu, Bv

    def __call__(self, u, v, du: int = 0, dv: int = 0) -> np.ndarray:
        """``∂^(du+dv) S / ∂u^du ∂v^dv`` at ``(u, v)`` (broadcast) → ``shape + (D,)``."""
        u, v = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
        iu, iv, Bu, Bv = self.active(u, v, max(du, dv))
        P = self.ctrl[iv[..., :, None], iu[..., None, :]]          # (..., p+1, p+1, D)
        return np.einsum("...j,...i,...jid->...d", Bv[..., dv, :], Bu[..., du, :], P)

    def derivatives(self, u, v, nder: int = 1) -> dict[tuple[int, int], np.ndarray]:
        """All partial derivatives with ``du + dv ≤ nder``, keyed by ``(du, dv)``."""
        u, v = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
        iu, iv, Bu, Bv = self.active(u, v, nder)
        P = self.ctrl[iv[..., :, None], iu[..., None, :]]
        out = {}
        for a in range(nder + 1):
            for b in range(nder + 1 - a):
                out[(a, b)] = np.einsum("...j,...i,...jid->...d", Bv[..., b, :], Bu[..., a, :], P)
        return out

    def weights(self, u, v, du: int = 0, dv: int = 0):
        """Flat control-point indices ``(..., (p+1)²)`` (``j * n_u + i``) and their weights
        ``∂N_i(u)N_j(v)`` — the row of the design matrix at ``(u, v)``."""
        u, v = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
        iu, iv, Bu, Bv = self.active(u, v, max(du, dv))
        nu = self.shape[1]
        idx = (iv[..., :, None] * nu + iu[..., None, :]).reshape(u.shape + (-1,))
        w = (Bv[..., dv, :, None] * Bu[..., du, None, :]).reshape(u.shape + (-1,))
        return idx, w
