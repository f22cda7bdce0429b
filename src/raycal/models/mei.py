"""``mei``: the unified (sphere) model with radial-tangential distortion, exactly OpenCV's
``cv2.omnidir`` (C. Mei and P. Rives, ICRA 2007).

Maths (parameters ``xi fx fy s cx cy k1 k2 p1 p2``)::

    ρ = |X|,  m = (X, Y) / (Z + xi ρ)                      (sphere, then pinhole from −xi e_z)
    s_ = |m|²,  R = 1 + k1 s_ + k2 s_²
    x_d = m_x R + 2 p1 m_x m_y + p2 (s_ + 2 m_x²)
    y_d = m_y R + p1 (s_ + 2 m_y²) + 2 p2 m_x m_y
    u = fx x_d + s y_d + cx,  v = fy y_d + cy

Valid domain: ``Z + xi ρ > 0`` and, for the map to be one-to-one, ``Z > −w ρ`` with
``w = min(xi, 1/xi)`` (equal to the first condition when ``xi ≤ 1``; for ``xi > 1`` a ray with
``−ρ/xi ≥ Z`` would meet the sphere's far side, equivalently ``|m|² ≥ 1/(xi² − 1)``), and ``|m|``
below the radius where ``r ↦ r (1 + k1 r² + k2 r⁴)`` stops increasing (cached per parameter vector),
where also the distortion's Jacobian determinant must be positive (tangential terms can fold it),
and the pixel inside the field disc (one image diagonal about the image centre, ``base.py``).

Back projection: invert the affine part, undistort by the safeguarded Newton iteration of
:func:`raycal.models.brown.newton_undistort`, then lift to the sphere in closed form::

    r² = |m|²,  f = (xi + √(1 + (1 − xi²) r²)) / (1 + r²),  d = (f m_x, f m_y, f − xi)

NaN where Newton does not converge inside the monotonic disc or the lifted ray is outside the
valid domain. ``xi ≥ 0``, ``fx, fy > 0`` are enforced by the bounds.

Projection and back projection without Jacobians run in the compiled kernels of
``cpp/include/raycal/central_models.hpp`` (``raycal.core._models``, via :mod:`._native`) when
they are built; this NumPy code is the reference implementation, used for every Jacobian and
when the kernels are absent or disabled (``RAYCAL_NATIVE=0``); the two agree to round-off with
the same NaN pattern (``tests/test_native_models.py``).
"""
from __future__ import annotations

import numpy as np

from . import _native
from .base import CentralModel, Param
from .brown import MIN_FOCAL, distort_brown, newton_undistort, radial_limit_s
from .registry import register


@register("mei")
class Mei(_native.NativeCentral, CentralModel):
    """OpenCV omnidir (unified model + radial-tangential distortion); see the module docstring."""

    # ξ starts at the unit sphere (represents rays beyond 90°), where the near-axis focal
    # length is fx / (1 + ξ): fx starts at twice the initial focal
    params_spec = (Param("xi", "mirror", "1", start=1.0), Param("fx", "focal", "px", scale=2.0),
                   Param("fy", "focal", "px", scale=2.0), Param("s", "skew", "px"),
                   Param("cx", "centre_x", "px"), Param("cy", "centre_y", "px"),
                   Param("k1", "distortion", "1"), Param("k2", "distortion", "1"),
                   Param("p1", "distortion", "1"), Param("p2", "distortion", "1"))
    example = {"params": [1.12, 735.4, 734.9, 0.21, 639.6, 401.3, -0.262, 0.0715, 4.1e-4, -2.7e-4],
               "image_size": [1280, 800]}

    def bounds(self):
        lo, hi = np.full(10, -np.inf), np.full(10, np.inf)
        lo[0] = 0.0
        lo[1:3] = MIN_FOCAL
        return lo, hi

    def _params_changed(self) -> None:
        self._cache = None

    def _derived(self):
        key = self.params.tobytes()
        c = getattr(self, "_cache", None)
        if c is None or c[0] != key:
            xi, k1, k2 = self.params[0], self.params[6], self.params[7]
            s_dist = radial_limit_s((k1, k2, 0, 0, 0, 0))
            s_xi = 1.0 / (xi * xi - 1.0) if xi > 1 else np.inf
            w = min(xi, 1.0 / xi) if xi > 0 else 0.0
            c = (key, min(s_dist, s_xi), w)
            self._cache = c
        return c[1], c[2]

    def _d12(self):
        d = np.zeros(12)
        d[:4] = self.params[6:10]
        return d

    def _project(self, P, want_jac):
        xi, fx, fy, sk, cx, cy = self.params[:6]
        s_max, w = self._derived()
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        rho = np.sqrt(X * X + Y * Y + Z * Z)
        den = Z + xi * rho
        with np.errstate(divide="ignore", invalid="ignore"):
            mx, my = X / den, Y / den
            valid = (den > 0) & (Z > -w * rho) & (mx * mx + my * my < s_max)
            mx = np.where(valid, mx, np.nan)
            my = np.where(valid, my, np.nan)
            xd, yd, Jm, Jd = distort_brown(mx, my, self._d12(), want_jac)
            fold = Jm[:, 0, 0] * Jm[:, 1, 1] - Jm[:, 0, 1] * Jm[:, 1, 0] <= 0
            valid &= ~fold
            xd = np.where(fold, np.nan, xd)
            yd = np.where(fold, np.nan, yd)
            uv = np.stack([fx * xd + sk * yd + cx, fy * yd + cy], -1)
        if not want_jac:
            return uv, None, None
        n = len(P)
        with np.errstate(divide="ignore", invalid="ignore"):
            dden = np.stack([xi * X / rho, xi * Y / rho, 1.0 + xi * Z / rho], -1)   # (n, 3)
            JmP = np.zeros((n, 2, 3))
            JmP[:, 0, 0] = 1.0 / den
            JmP[:, 1, 1] = 1.0 / den
            JmP[:, 0] -= (mx / den)[:, None] * dden
            JmP[:, 1] -= (my / den)[:, None] * dden
            A = np.array([[fx, sk], [0.0, fy]])
            AJ = A @ Jm                                          # (n, 2, 2)
            JP = AJ @ JmP
            Jt = np.zeros((n, 2, 10))
            dm_dxi = -np.stack([mx, my], -1) * (rho / den)[:, None]
            Jt[:, :, 0] = np.einsum("nij,nj->ni", AJ, dm_dxi)
            Jt[:, 0, 1] = xd
            Jt[:, 1, 2] = yd
            Jt[:, 0, 3] = yd
            Jt[:, 0, 4] = 1.0
            Jt[:, 1, 5] = 1.0
            Jt[:, :, 6:10] = A @ Jd[:, :, :4]
        JP[~valid] = np.nan
        Jt[~valid] = np.nan
        return uv, JP, Jt

    def _unproject(self, uv):
        xi, fx, fy, sk, cx, cy = self.params[:6]
        s_max, w = self._derived()
        yd = (uv[:, 1] - cy) / fy
        xd = (uv[:, 0] - cx - sk * yd) / fx
        d = self._d12()

        def f(p):
            a, b, J, _ = distort_brown(p[:, 0], p[:, 1], d)
            return np.stack([a, b], -1), J

        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            m = newton_undistort(np.stack([xd, yd], -1), f, s_max, radial=(d[0], d[1], 0, 0, 0, 0))
            r2 = np.sum(m * m, -1)
            disc = 1.0 + (1.0 - xi * xi) * r2
            fac = (xi + np.sqrt(np.where(disc >= 0, disc, np.nan))) / (1.0 + r2)
            D = np.stack([fac * m[:, 0], fac * m[:, 1], fac - xi], -1)
            ok = D[:, 2] > -w + 1e-12          # |D| = 1: the projection's validity, with margin
        D[~ok] = np.nan
        return D

    # -- compiled fast path (cpp/include/raycal/central_models.hpp), no Jacobians ---------------
    def _native_project(self, nat, P):
        return nat.mei_project(self.params, self._derived()[0], P, _native.field(self),
                               _native.threads)

    def _native_backproject(self, nat, q):
        return nat.mei_backproject(self.params, self._derived()[0], q, _native.field(self),
                                   _native.threads)

    def to_opencv(self) -> dict:
        xi, fx, fy, sk, cx, cy = (float(v) for v in self.params[:6])
        return {"kind": "omnidir",
                "K": np.array([[fx, sk, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
                "dist": self.params[6:10].copy(),
                "image_size": tuple(self.image_size),
                "xi": xi}
