"""``double-sphere``: the double sphere model of Usenko, Demmel and Cremers (3DV 2018).

Maths (parameters ``fx fy cx cy xi alpha``)::

    d1 = |X|,  ζ = xi d1 + Z,  d2 = √(X² + Y² + ζ²)
    den = alpha d2 + (1 − alpha) ζ
    u = fx X / den + cx,  v = fy Y / den + cy

Valid domain (paper, Eq. 43): ``Z > −w2 d1`` with ``w1 = alpha/(1 − alpha)`` for
``alpha ≤ 0.5``, else ``(1 − alpha)/alpha``, and ``w2 = (w1 + xi)/√(2 w1 xi + xi² + 1)``.

Closed-form back projection (paper, Eq. 47–50), ``m = ((u − cx)/fx, (v − cy)/fy)``, ``r² = |m|²``
(requires ``r² ≤ 1/(2 alpha − 1)`` when ``alpha > 0.5``)::

    m_z = (1 − alpha² r²) / (alpha √(1 − (2 alpha − 1) r²) + 1 − alpha)
    k = (m_z xi + √(m_z² + (1 − xi²) r²)) / (m_z² + r²)
    d = (k m_x, k m_y, k m_z − xi)                  (a unit vector)

Pixels whose ray falls outside the valid domain are NaN, and so are pixels outside the field disc
(one image diagonal about the image centre, ``base.py``) and the points that project there.
Bounds: ``xi ∈ [−1, 1]``, ``alpha ∈ [0, 1]``, ``fx, fy > 0``.
"""
from __future__ import annotations

import numpy as np

from .base import FOCAL_CENTRE, CentralModel, Param
from .brown import MIN_FOCAL
from .registry import register


def finish_ratio_projection(P, den, dden_dP, dden_dth, f, valid, n_params, th_cols):
    """Shared tail of models ``u = fx X/den + cx, v = fy Y/den + cy``: pixels' Jacobians from the
    Jacobians of ``den`` w.r.t. the point ``(n, 3)`` and the model's shape parameters
    ``(n, k)`` (placed in parameter columns ``th_cols``; fx fy cx cy are columns 0–3)."""
    fx, fy = f
    n = len(P)
    mx, my = P[:, 0] / den, P[:, 1] / den
    JP = np.zeros((n, 2, 3))
    JP[:, 0, 0] = fx / den
    JP[:, 1, 1] = fy / den
    JP[:, 0] -= (fx * mx / den)[:, None] * dden_dP
    JP[:, 1] -= (fy * my / den)[:, None] * dden_dP
    Jt = np.zeros((n, 2, n_params))
    Jt[:, 0, 0] = mx
    Jt[:, 1, 1] = my
    Jt[:, 0, 2] = 1.0
    Jt[:, 1, 3] = 1.0
    Jt[:, 0, th_cols] = -(fx * mx / den)[:, None] * dden_dth
    Jt[:, 1, th_cols] = -(fy * my / den)[:, None] * dden_dth
    JP[~valid] = np.nan
    Jt[~valid] = np.nan
    return JP, Jt


@register("double-sphere")
class DoubleSphere(CentralModel):
    """Double sphere model (Usenko et al. 2018); see the module docstring."""

    # ξ = 0, α = ½ is the unit sphere (unified model with ξ = 1) of near-axis focal fx
    params_spec = FOCAL_CENTRE + (Param("xi", "mirror", "1", start=0.0),
                                  Param("alpha", "mirror", "1", start=0.5))
    # close to the paper's TUM-VI fisheye (195° lens, 512x512)
    example = {"params": [156.82, 156.71, 254.93, 256.90, -0.175, 0.591],
               "image_size": [512, 512]}

    def bounds(self):
        lo = np.array([MIN_FOCAL, MIN_FOCAL, -np.inf, -np.inf, -1.0, 0.0])
        hi = np.array([np.inf, np.inf, np.inf, np.inf, 1.0, 1.0])
        return lo, hi

    def w2(self) -> float:
        xi, a = self.params[4], self.params[5]
        w1 = a / (1 - a) if a <= 0.5 else (1 - a) / a
        return float((w1 + xi) / np.sqrt(2 * w1 * xi + xi * xi + 1))

    def _project(self, P, want_jac):
        fx, fy, cx, cy, xi, a = self.params
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        d1 = np.sqrt(X * X + Y * Y + Z * Z)
        zeta = xi * d1 + Z
        d2 = np.sqrt(X * X + Y * Y + zeta * zeta)
        den = a * d2 + (1 - a) * zeta
        valid = (Z > -self.w2() * d1) & (den > 0)
        den = np.where(valid, den, np.nan)
        uv = np.stack([fx * X / den + cx, fy * Y / den + cy], -1)
        if not want_jac:
            return uv, None, None
        with np.errstate(divide="ignore", invalid="ignore"):
            dd1 = P / d1[:, None]
            dzeta = xi * dd1
            dzeta[:, 2] += 1.0
            dd2 = (np.stack([X, Y, np.zeros_like(X)], -1) + zeta[:, None] * dzeta) / d2[:, None]
            dden = a * dd2 + (1 - a) * dzeta
            dden_dxi = a * zeta * d1 / d2 + (1 - a) * d1
            dden_da = d2 - zeta
        JP, Jt = finish_ratio_projection(P, den, dden, np.stack([dden_dxi, dden_da], -1),
                                         (fx, fy), valid, 6, [4, 5])
        return uv, JP, Jt

    def _unproject(self, uv):
        fx, fy, cx, cy, xi, a = self.params
        mx = (uv[:, 0] - cx) / fx
        my = (uv[:, 1] - cy) / fy
        r2 = mx * mx + my * my
        with np.errstate(divide="ignore", invalid="ignore"):
            q = 1 - (2 * a - 1) * r2
            q = np.where(q >= 0, q, np.nan)
            mz = (1 - a * a * r2) / (a * np.sqrt(q) + 1 - a)
            t = mz * mz + (1 - xi * xi) * r2
            k = (mz * xi + np.sqrt(np.where(t >= 0, t, np.nan))) / (mz * mz + r2)
            D = np.stack([k * mx, k * my, k * mz - xi], -1)
            ok = D[:, 2] > -self.w2() + 1e-12
        D[~ok] = np.nan
        return D
