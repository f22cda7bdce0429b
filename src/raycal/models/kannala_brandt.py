"""``kannala-brandt``: the OpenCV fisheye model (``cv2.fisheye``), extended to rays beyond 90°.

Maths (parameters ``fx fy cx cy k1 k2 k3 k4``)::

    r = √(X² + Y²),  θ = atan2(r, Z)                    (the angle from the optical axis)
    θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)
    x_d = θ_d X / r,  y_d = θ_d Y / r
    u = fx x_d + cx,  v = fy y_d + cy

For ``Z > 0`` this is exactly ``cv2.fisheye.projectPoints`` (which uses ``θ = atan(r/Z)`` and so
cannot see behind the camera); using ``atan2`` the same formula covers ``θ ≥ 90°``.
OpenCV's skew ``alpha`` (``u = fx (x_d + alpha y_d) + cx``) is *not* a parameter: it is zero in
almost every calibration; :func:`raycal.from_opencv` refuses a non-zero ``alpha``.

Valid domain: ``0 ≤ θ < θ_max``, where ``θ_max`` is the first angle at which ``θ_d(θ)`` stops
increasing (the smallest positive root of ``1 + 3k1θ² + 5k2θ⁴ + 7k3θ⁶ + 9k4θ⁸``) or ``π``; the
points on the negative optical axis (``r = 0, Z < 0``) are excluded. ``θ_max`` is cached per
parameter vector. The domain ends at the field disc (one image diagonal about the image centre,
``base.py``): pixels beyond it, and points projecting there, are NaN.

Back projection: ``θ_d = |(x_d, y_d)|``; ``θ`` solves ``θ_d(θ) = θ_d`` by a bracketed
(safeguarded) Newton iteration on ``[0, θ_max]`` — Newton steps that leave the bracket are replaced
by bisection, so it always converges where a solution exists; pixels with
``θ_d ≥ θ_d(θ_max)`` are NaN. The ray is ``(sin θ x_d/θ_d, sin θ y_d/θ_d, cos θ)``.

Projection and back projection without Jacobians run in the compiled kernels of
``cpp/include/raycal/central_models.hpp`` (``raycal.core._models``, via :mod:`._native`) when
they are built; this NumPy code is the reference implementation, used for every Jacobian and
when the kernels are absent or disabled (``RAYCAL_NATIVE=0``); the two agree to round-off with
the same NaN pattern (``tests/test_native_models.py``).
"""
from __future__ import annotations

import numpy as np

from . import _native
from ._roots import bracketed_newton
from .base import FOCAL_CENTRE, CentralModel, Param
from .brown import MIN_FOCAL, smallest_positive_root
from .registry import register


def _poly(theta, k):
    """``θ_d`` and ``dθ_d/dθ``."""
    t2 = theta * theta
    D = 1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))
    dD = 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
    return theta * D, dD


@register("kannala-brandt")
class KannalaBrandt(_native.NativeCentral, CentralModel):
    """OpenCV fisheye (Kannala–Brandt, 4 radial coefficients); see the module docstring."""

    params_spec = FOCAL_CENTRE + tuple(Param(f"k{k}", "distortion", f"rad^-{2 * k}")
                                       for k in range(1, 5))
    # a fisheye on a 1280x1024 sensor whose corners see 100° off axis (200° diagonal field)
    example = {"params": [458.1, 457.6, 641.3, 511.8, 0.0181, -0.0052, 0.00087, -6.1e-5],
               "image_size": [1280, 1024]}

    def bounds(self):
        lo, hi = np.full(8, -np.inf), np.full(8, np.inf)
        lo[:2] = MIN_FOCAL
        return lo, hi

    def _params_changed(self) -> None:
        self._cache = None

    @property
    def theta_max(self) -> float:
        """End of the valid angle range (rad): where ``θ_d(θ)`` stops increasing, or π."""
        key = self.params.tobytes()
        c = getattr(self, "_cache", None)
        if c is None or c[0] != key:
            k = self.params[4:]
            t2 = smallest_positive_root([1.0, 3 * k[0], 5 * k[1], 7 * k[2], 9 * k[3]])
            c = (key, float(min(np.sqrt(t2), np.pi)))
            self._cache = c
        return c[1]

    def _project(self, P, want_jac):
        fx, fy, cx, cy = self.params[:4]
        k = self.params[4:]
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        r2 = X * X + Y * Y
        r = np.sqrt(r2)
        rho2 = r2 + Z * Z
        theta = np.arctan2(r, Z)
        valid = (theta < self.theta_max) & (rho2 > 0) & ((r > 0) | (Z > 0))
        th = np.where(valid, theta, np.nan)
        td, dtd = _poly(th, k)
        small = (r <= 1e-9 * np.sqrt(rho2)) & (Z > 0)     # on/near the forward optical axis
        with np.errstate(divide="ignore", invalid="ignore"):
            rs = np.where(small, 1.0, r)
            Zs = np.where(small, Z, 1.0)
            # g = θ_d / r, with its limit 1/Z on the axis
            g = np.where(small, 1.0 / Zs, td / rs)
            g = np.where(valid, g, np.nan)
            uv = np.stack([fx * g * X + cx, fy * g * Y + cy], -1)
        if not want_jac:
            return uv, None, None
        n = len(P)
        with np.errstate(divide="ignore", invalid="ignore"):
            # dg/dX = X c, dg/dY = Y c, c = (θ_d' Z/ρ² − θ_d/r) / r²  (limit (2k1 − 2/3)/Z³)
            c = np.where(small, (2 * k[0] - 2.0 / 3.0) / Zs ** 3,
                         (dtd * Z / rho2 - td / rs) / (rs * rs))
            gz = -dtd / rho2
            JP = np.empty((n, 2, 3))
            for i, (f, A) in enumerate(((fx, X), (fy, Y))):
                JP[:, i, 0] = f * ((g if i == 0 else 0.0) + A * X * c)
                JP[:, i, 1] = f * ((g if i == 1 else 0.0) + A * Y * c)
                JP[:, i, 2] = f * A * gz
            Jt = np.zeros((n, 2, 8))
            Jt[:, 0, 0] = g * X
            Jt[:, 1, 1] = g * Y
            Jt[:, 0, 2] = 1.0
            Jt[:, 1, 3] = 1.0
            # dg/dk_j = θ^(2j+1) / r  (→ θ^(2j)/Z on the axis)
            base = np.where(small, 1.0 / Zs, th / rs)
            t2 = th * th
            pw = t2.copy()
            for j in range(4):
                Jt[:, 0, 4 + j] = fx * X * base * pw
                Jt[:, 1, 4 + j] = fy * Y * base * pw
                pw = pw * t2
        JP[~valid] = np.nan
        Jt[~valid] = np.nan
        return uv, JP, Jt

    def solve_theta(self, td_target):
        """θ with ``θ_d(θ) = td_target`` in ``[0, θ_max)``, NaN where none exists."""
        k = self.params[4:]
        tmax = self.theta_max
        tdmax = _poly(np.array(tmax), k)[0]
        t = np.asarray(td_target, dtype=np.float64)
        ok = np.isfinite(t) & (t >= 0) & (t < tdmax * (1 - 1e-12))
        th = bracketed_newton(lambda x: _poly(x, k), t, np.clip(np.where(ok, t, 0.0), 0.0, tmax),
                              ok, tmax, 100, 1e-16)
        f = _poly(th, k)[0] - t
        ok &= np.abs(f) <= 1e-13 * (1 + t)
        return np.where(ok, th, np.nan)

    def _unproject(self, uv):
        fx, fy, cx, cy = self.params[:4]
        mx = (uv[:, 0] - cx) / fx
        my = (uv[:, 1] - cy) / fy
        td = np.hypot(mx, my)
        th = self.solve_theta(td)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(td > 0, np.sin(th) / np.where(td > 0, td, 1.0), 1.0)
        s = np.where(np.isfinite(th), s, np.nan)
        return np.stack([s * mx, s * my, np.cos(th)], -1)

    # -- compiled fast path (cpp/include/raycal/central_models.hpp), no Jacobians ---------------
    def _native_project(self, nat, P):
        return nat.kb_project(self.params, self.theta_max, P, _native.field(self),
                              _native.threads)

    def _native_reproject_kind(self):
        if not self.domain_enforced:  # (no unrestricted mode in the KB kernel)
            return None
        return 1, np.ascontiguousarray(self.params, dtype=np.float64)

    def _native_project_jac(self, nat, P):
        if not hasattr(nat, "kb_project_jac"):
            return None
        # theta_max = NaN: from the kernel's own root search (see BrownModel._native_project_jac)
        return nat.kb_project_jac(self.params, np.nan, P, _native.field(self), _native.threads)

    def _native_backproject(self, nat, q):
        return nat.kb_backproject(self.params, self.theta_max, q, _native.field(self),
                                  _native.threads)

    def to_opencv(self) -> dict:
        fx, fy, cx, cy = (float(v) for v in self.params[:4])
        return {"kind": "fisheye",
                "K": np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
                "dist": self.params[4:].copy(),
                "image_size": tuple(self.image_size)}
