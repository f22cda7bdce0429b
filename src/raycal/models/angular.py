"""Radially symmetric angular projections (001 §2.4.2, App. 13; 000 §3.2):

* ``equidistant``    ``r = f θ``                  (001 Eq 2.4)
* ``stereographic``  ``r = 2 f tan(θ/2)``          (001 Eq 2.5 with α = ½ and c = 2f; App. 13 prints
  ``r = c tan(Φ/2)``. 000 erratum E4: its (3.2.1) writes ``f tan(θ/2)`` and calls it both
  "pinhole" and "stereographic" — perspective is ``f tan θ``, stereographic ``2 f tan(θ/2)``;
  we implement the latter)
* ``equisolid``      ``r = 2 f sin(θ/2)``
* ``orthographic``   ``r = f sin θ``
* ``modified-orthogonal``  ``r = c sin(α θ) + B θ² + C θ⁴`` (001 Eq 2.6, extension Eq 2.7; with
  ``config["extended"] = False`` the 2-parameter ``c sin(α θ)`` of Eq 2.6)

For a camera-frame point ``P = (X, Y, Z)``, ``n = √(X² + Y²)``, ``θ = atan2(n, Z)`` (the thesis's
``atan(R_p/Z_p)`` extended beyond 90°)::

    x = c_x + k_x r(θ) X/n,   y = c_y + k_y r(θ) Y/n

with ``(k_x, k_y) = (f_x, f_y)`` and ``r`` for unit focal length for the four classical
projections (parameters ``fx, fy, cx, cy``), and ``(k_x, k_y) = (S_xy, 1)`` with ``r`` in pixels
for the modified orthogonal model (parameters ``c, Sxy, xh, yh, alpha[, B, C]``; ``S_xy`` the
aspect ratio of Eq 2.4–2.6). On the axis (``n = 0``) the pixel is the centre and the Jacobian the
limit ``k r'(0)/Z``.

Valid domain: ``θ < θ_max`` where ``r`` is strictly increasing — equidistant, stereographic and
equisolid up to ``θ < π`` (fields of view up to 360°), orthographic ``θ < π/2``; the modified
orthogonal model up to the first zero of ``r'(θ)`` (at most ``π``). ``config["theta_max_deg"]``
may lower the limit. Back projection is closed form for the four classical projections and a
bracketed (bisection-safeguarded) Newton iteration for the modified orthogonal one; pixels whose
radius exceeds ``r(θ_max)`` are NaN, and so are pixels outside the field disc (one image diagonal
about the image centre, ``base.py``; the stereographic radius grows without bound towards π) and
the points that project there. Bounds: focal lengths and ``c`` ≥ 1e-6,
``0.2 ≤ S_xy ≤ 5``, ``0.05 ≤ α ≤ 2``.
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np

from .base import FOCAL_CENTRE, CentralModel, Param
from .registry import register


class _RadialModel(CentralModel):
    """``pixel = centre + (k_x, k_y) r(θ) (X, Y)/n`` with ``θ = atan2(n, Z)``."""

    #: default limit of θ (degrees); the domain is open at this value
    theta_limit_deg: ClassVar[float] = 180.0

    @classmethod
    def default_config(cls) -> dict:
        return {"theta_max_deg": None}

    def _params_changed(self) -> None:
        self._tmax = None

    # subclasses: r(θ), r'(θ), ∂r/∂θ-params; scale/centre indices
    def _radial(self, t, want_jac):
        raise NotImplementedError

    def _scales(self):
        """``(k_x, k_y, c_x, c_y)`` and the parameter Jacobian layout."""
        raise NotImplementedError

    def _model_theta_max(self) -> float:
        return np.radians(self.theta_limit_deg)

    @property
    def theta_max(self) -> float:
        if getattr(self, "_tmax", None) is None:
            t = self._model_theta_max()
            cfg = self.config.get("theta_max_deg")
            if cfg is not None:
                t = min(t, np.radians(float(cfg)))
            self._tmax = float(t)
        return self._tmax

    def _project(self, P, want_jac):
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        n = np.hypot(X, Y)
        norm = np.sqrt(n * n + Z * Z)
        t = np.arctan2(n, Z)
        ok = (t < self.theta_max) & (norm > 0)
        axis = n <= 1e-300
        tt = np.where(ok, t, 0.0)
        r, dr, drp = self._radial(tt, want_jac)
        with np.errstate(divide="ignore", invalid="ignore"):
            cx_, cy_ = np.where(axis, 0.0, X / n), np.where(axis, 0.0, Y / n)
        kx, ky, cx, cy, layout = self._scales()
        uv = np.stack([cx + kx * r * cx_, cy + ky * r * cy_], -1)
        uv[~ok] = np.nan
        if not want_jac:
            return uv, None, None
        N = len(P)
        # ∂θ/∂P = (Z X/n, Z Y/n, −n)/|P|²;  ∂(X/n)/∂P = (Y²/n³, −XY/n³, 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            n2 = norm * norm
            dt = np.stack([Z * cx_, Z * cy_, -n], -1) / n2[:, None]
            dcx = np.stack([cy_ * cy_ / n, -cx_ * cy_ / n, 0 * n], -1)
            dcy = np.stack([-cx_ * cy_ / n, cx_ * cx_ / n, 0 * n], -1)
        JP = np.empty((N, 2, 3))
        JP[:, 0] = kx * (dr[:, None] * cx_[:, None] * dt + r[:, None] * dcx)
        JP[:, 1] = ky * (dr[:, None] * cy_[:, None] * dt + r[:, None] * dcy)
        if axis.any():
            d0 = self._radial(np.zeros(1), False)[1][0]
            JP[axis] = 0.0
            JP[axis, 0, 0] = kx * d0 / Z[axis]
            JP[axis, 1, 1] = ky * d0 / Z[axis]
        Jt = np.zeros((N, 2, self.n_params))
        ikx, iky, icx, icy = layout
        if ikx is not None:
            Jt[:, 0, ikx] += r * cx_
        if iky is not None:
            Jt[:, 1, iky] += r * cy_
        Jt[:, 0, icx] = 1.0
        Jt[:, 1, icy] = 1.0
        for j, col in drp:
            Jt[:, 0, j] += kx * col * cx_
            Jt[:, 1, j] += ky * col * cy_
        JP[~ok] = np.nan
        Jt[~ok] = np.nan
        return uv, JP, Jt

    def _inverse_radius(self, r):
        """θ for radii ``r`` (NaN where ``r ≥ r(θ_max)``)."""
        raise NotImplementedError

    def _unproject(self, uv):
        kx, ky, cx, cy, _ = self._scales()
        mx = (uv[:, 0] - cx) / kx
        my = (uv[:, 1] - cy) / ky
        r = np.hypot(mx, my)
        t = self._inverse_radius(r)
        t[~(t < self.theta_max)] = np.nan
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.where(r > 0, np.sin(t) / r, 1.0 / self._radial(np.zeros(1), False)[1][0])
        return np.stack([mx * k, my * k, np.cos(t)], -1) * np.where(np.isfinite(t), 1.0, np.nan)[:, None]


class _FocalAngular(_RadialModel):
    params_spec = FOCAL_CENTRE

    def bounds(self):
        return np.array([1e-6, 1e-6, -np.inf, -np.inf]), np.full(4, np.inf)

    def _scales(self):
        fx, fy, cx, cy = self.params
        return fx, fy, cx, cy, (0, 1, 2, 3)


@register("equidistant")
class Equidistant(_FocalAngular):
    """``r = f θ`` (001 Eq 2.4), valid for ``θ < π``."""

    example: ClassVar[dict] = {"params": [310.0, 309.2, 640.3, 479.6], "image_size": [1280, 960]}

    def _radial(self, t, want_jac):
        return t, np.ones_like(t), []

    def _inverse_radius(self, r):
        return np.array(r, dtype=np.float64)


@register("stereographic")
class Stereographic(_FocalAngular):
    """``r = 2 f tan(θ/2)`` (see the erratum note in the module docstring), valid for ``θ < π``."""

    example: ClassVar[dict] = {"params": [280.0, 280.6, 641.2, 478.9], "image_size": [1280, 960]}

    def _radial(self, t, want_jac):
        h = np.tan(t / 2)
        return 2 * h, 1 + h * h, []

    def _inverse_radius(self, r):
        return 2 * np.arctan(r / 2)


@register("equisolid")
class Equisolid(_FocalAngular):
    """``r = 2 f sin(θ/2)``, valid for ``θ < π``."""

    example: ClassVar[dict] = {"params": [340.0, 339.1, 640.8, 480.4], "image_size": [1280, 960]}

    def _radial(self, t, want_jac):
        return 2 * np.sin(t / 2), np.cos(t / 2), []

    def _inverse_radius(self, r):
        with np.errstate(invalid="ignore"):
            return np.where(r < 2, 2 * np.arcsin(np.minimum(r, 2) / 2), np.nan)


@register("orthographic")
class Orthographic(_FocalAngular):
    """``r = f sin θ``, valid for ``θ < π/2``."""

    theta_limit_deg = 90.0
    example: ClassVar[dict] = {"params": [620.0, 619.0, 640.1, 480.2], "image_size": [1280, 960]}

    def _radial(self, t, want_jac):
        return np.sin(t), np.cos(t), []

    def _inverse_radius(self, r):
        with np.errstate(invalid="ignore"):
            return np.where(r < 1, np.arcsin(np.minimum(r, 1)), np.nan)


@register("modified-orthogonal")
class ModifiedOrthogonal(_RadialModel):
    """(Extended) modified orthogonal projection ``r = c sin(α θ) + B θ² + C θ⁴`` (001 Eq 2.6/2.7);
    ``x = x_h + S_xy r X/n``, ``y = y_h + r Y/n``."""

    example: ClassVar[dict] = {
        "params": [560.0, 1.001, 640.7, 479.3, 0.5, 2.5, 0.05],     # 360° within r ≈ 590 px
        "image_size": [1280, 960],
        "config": {"extended": True},
    }

    @classmethod
    def default_config(cls) -> dict:
        return {"theta_max_deg": None, "extended": True}

    @classmethod
    def _param_specs(cls, config):
        # α starts at ½, where the near-axis focal length c α is half of c
        base = (Param("c", "focal", "px", scale=2.0), Param("Sxy", "aspect", "1"),
                Param("xh", "centre_x", "px"), Param("yh", "centre_y", "px"),
                Param("alpha", "mirror", "1", start=0.5))
        if not config["extended"]:
            return base
        return base + (Param("B", "distortion", "px rad^-2"), Param("C", "distortion", "px rad^-4"))

    def bounds(self):
        n = self.n_params
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        lo[0] = 1e-6
        lo[1], hi[1] = 0.2, 5.0
        lo[4], hi[4] = 0.05, 2.0
        return lo, hi

    def _coef(self):
        p = self.params
        B, Cc = (p[5], p[6]) if self.config["extended"] else (0.0, 0.0)
        return p[0], p[4], B, Cc

    def _radial(self, t, want_jac):
        c, a, B, Cc = self._coef()
        r = c * np.sin(a * t) + B * t ** 2 + Cc * t ** 4
        dr = c * a * np.cos(a * t) + 2 * B * t + 4 * Cc * t ** 3
        cols = []
        if want_jac:
            cols = [(0, np.sin(a * t)), (4, c * t * np.cos(a * t))]
            if self.config["extended"]:
                cols += [(5, t ** 2), (6, t ** 4)]
        return r, dr, cols

    def _scales(self):
        p = self.params
        return p[1], 1.0, p[2], p[3], (1, None, 2, 3)

    def _model_theta_max(self) -> float:
        t = np.linspace(0.0, np.pi, 4097)[1:]
        dr = self._radial(t, False)[1]
        neg = np.nonzero(dr <= 0)[0]
        if neg.size == 0:
            return np.pi
        k = neg[0]
        lo, hi = (t[k - 1] if k > 0 else 0.0), t[k]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if self._radial(np.array([mid]), False)[1][0] > 0:
                lo = mid
            else:
                hi = mid
        return lo

    def _inverse_radius(self, r):
        tmax = self.theta_max
        rmax = self._radial(np.array([tmax]), False)[0][0]
        r = np.asarray(r, dtype=np.float64)
        ok = (r >= 0) & (r < rmax)
        lo = np.zeros_like(r)
        hi = np.full_like(r, tmax)
        c, a = self.params[0], self.params[4]
        t = np.clip(r / (c * a), 0, tmax)
        for _ in range(100):
            f, d, _ = self._radial(t, False)
            g = f - r
            lo = np.where(g < 0, t, lo)
            hi = np.where(g > 0, t, hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                tn = t - g / d
            inside = (tn > lo) & (tn < hi) & np.isfinite(tn)
            tn = np.where(inside, tn, 0.5 * (lo + hi))
            done = np.abs(tn - t) <= 1e-15 * np.maximum(1.0, t)
            t = tn
            if np.all(done | ~ok):
                break
        f = self._radial(t, False)[0]
        t[~ok | ~(np.abs(f - r) <= 1e-9 * max(1.0, rmax) * 1e-3)] = np.nan
        return t
