"""``eucm``: the enhanced (extended) unified camera model of Khomutenko, Garcia and Martinet
(RA-L 2016), in the parametrisation of basalt / Usenko et al. 2018.

Maths (parameters ``fx fy cx cy alpha beta``)::

    ρ = √(beta (X² + Y²) + Z²),  den = alpha ρ + (1 − alpha) Z
    u = fx X / den + cx,  v = fy Y / den + cy

Valid domain: ``Z > −w ρ`` with ``w = alpha/(1 − alpha)`` for ``alpha ≤ 0.5`` (i.e. ``den > 0``)
and ``w = (1 − alpha)/alpha`` for ``alpha > 0.5`` (where the map stops being one-to-one).

Closed-form back projection, ``m = ((u − cx)/fx, (v − cy)/fy)``, ``r² = |m|²`` (requires
``r² ≤ 1/(beta (2 alpha − 1))`` when ``alpha > 0.5``)::

    m_z = (1 − beta alpha² r²) / (alpha √(1 − (2 alpha − 1) beta r²) + 1 − alpha)
    d = (m_x, m_y, m_z) / |(m_x, m_y, m_z)|

Pixels whose ray falls outside the valid domain are NaN, and so are pixels outside the field disc
(one image diagonal about the image centre, ``base.py``) and the points that project there.
Bounds: ``alpha ∈ [0, 1]``, ``beta ≥ 1e-9``, ``fx, fy > 0``.
"""
from __future__ import annotations

import numpy as np

from .base import FOCAL_CENTRE, CentralModel, Param
from .brown import MIN_FOCAL
from .double_sphere import finish_ratio_projection
from .registry import register


@register("eucm")
class EUCM(CentralModel):
    """Enhanced unified camera model; see the module docstring."""

    # α = ½, β = 1 is the unit sphere (unified model with ξ = 1) of near-axis focal fx
    params_spec = FOCAL_CENTRE + (Param("alpha", "mirror", "1", start=0.5),
                                  Param("beta", "mirror", "1", start=1.0))
    # close to the TUM-VI fisheye values reported by Usenko et al. 2018 (512x512)
    example = {"params": [157.23, 157.16, 254.88, 256.95, 0.601, 1.082],
               "image_size": [512, 512]}

    def bounds(self):
        lo = np.array([MIN_FOCAL, MIN_FOCAL, -np.inf, -np.inf, 0.0, 1e-9])
        hi = np.array([np.inf, np.inf, np.inf, np.inf, 1.0, np.inf])
        return lo, hi

    def w(self) -> float:
        a = self.params[4]
        return float(a / (1 - a) if a <= 0.5 else (1 - a) / a)

    def _project(self, P, want_jac):
        fx, fy, cx, cy, a, b = self.params
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        r2 = X * X + Y * Y
        rho = np.sqrt(b * r2 + Z * Z)
        den = a * rho + (1 - a) * Z
        valid = (Z > -self.w() * rho) & (den > 0)
        den = np.where(valid, den, np.nan)
        uv = np.stack([fx * X / den + cx, fy * Y / den + cy], -1)
        if not want_jac:
            return uv, None, None
        with np.errstate(divide="ignore", invalid="ignore"):
            drho = np.stack([b * X, b * Y, Z], -1) / rho[:, None]
            dden = a * drho
            dden[:, 2] += 1 - a
            dden_da = rho - Z
            dden_db = a * r2 / (2 * rho)
        JP, Jt = finish_ratio_projection(P, den, dden, np.stack([dden_da, dden_db], -1),
                                         (fx, fy), valid, 6, [4, 5])
        return uv, JP, Jt

    def _unproject(self, uv):
        fx, fy, cx, cy, a, b = self.params
        mx = (uv[:, 0] - cx) / fx
        my = (uv[:, 1] - cy) / fy
        r2 = mx * mx + my * my
        with np.errstate(divide="ignore", invalid="ignore"):
            q = 1 - (2 * a - 1) * b * r2
            q = np.where(q >= 0, q, np.nan)
            mz = (1 - b * a * a * r2) / (a * np.sqrt(q) + 1 - a)
            D = np.stack([mx, my, mz], -1)
            D /= np.linalg.norm(D, axis=-1, keepdims=True)
            rho = np.sqrt(b * (D[:, 0] ** 2 + D[:, 1] ** 2) + D[:, 2] ** 2)
            ok = D[:, 2] > -self.w() * rho + 1e-12
        D[~ok] = np.nan
        return D
