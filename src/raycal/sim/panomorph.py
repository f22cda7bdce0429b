"""A panomorph-like wide-angle lens (000 §3.2.1.1, L1353–1380; §6.2): ~182° field of view, an
elliptical image, locally varying angular resolution and no rotational symmetry.

Registered as ``panomorph`` (a central model; origin = the projection centre). For a camera-frame
point ``P = (X, Y, Z)``, ``n = √(X² + Y²)``, ``θ = atan2(n, Z)`` (angle off the axis),
``(c, s) = (X, Y)/n`` (the azimuth's cosine and sine)::

    ρ(θ) = θ (1 + k1 θ² + k2 θ⁴)                       radial profile (rad-like units)
    g(θ, φ) = 1 + (θ/θ_max) (e1 c + 2 e2 c s)          azimuthal asymmetry, growing outwards
    h = ρ(θ) g(θ, φ)
    x = cx + fx h c,   y = cy + fy h s                 elliptical image (fx ≠ fy)

With ``k1 > 0 > k2`` the resolution ``dh/dθ`` peaks at an intermediate angle (the thesis's lens
has its IFOV⁻¹ maximum ≈ 750 px from the centre, Fig. 3.2.3), the ``e1`` term shifts the image
circle sideways with growing θ and the ``e2`` term (``sin 2φ``) skews it — neither is rotationally
symmetric. Valid domain: ``θ < θ_max`` (``config["theta_max_deg"]``, default 91°, FOV 182°)
where ``∂h/∂θ > 0`` (checked on a fine grid at construction; parameters violating it are
rejected). The inverse is exact: ``φ`` follows from ``atan2((y − cy)/fy, (x − cx)/fx)``
(``g > 0``), then ``h(θ, φ) = |((x − cx)/fx, (y − cy)/fy)|`` is solved for θ by a bracketed
Newton iteration to round-off; pixels beyond ``h(θ_max, φ)`` are NaN. Jacobians are analytic.
"""
from __future__ import annotations

import numpy as np

from ..models.base import FOCAL_CENTRE, CentralModel, Param
from ..models.registry import register


@register("panomorph")
class Panomorph(CentralModel):
    params_spec = FOCAL_CENTRE + (Param("k1", "distortion", "rad^-2"),
                                  Param("k2", "distortion", "rad^-4"),
                                  Param("e1", "distortion", "1"), Param("e2", "distortion", "1"))
    example = {"params": [684.0, 534.0, 1301.3, 968.2, 0.12, -0.035, 0.04, 0.03],
               "image_size": [2592, 1944], "config": {"theta_max_deg": 91.0}}

    @classmethod
    def default_config(cls) -> dict:
        return {"theta_max_deg": 91.0}

    def _configure(self) -> None:
        self._tm = np.radians(float(self.config["theta_max_deg"]))
        if not 0 < self._tm < np.pi:
            raise ValueError("panomorph: theta_max_deg must be in (0, 180)")

    def _params_changed(self) -> None:
        pass

    # -- profile ---------------------------------------------------------------------------
    def _h(self, th, c, s):
        fx, fy, cx, cy, k1, k2, e1, e2 = self.params
        t2 = th * th
        rho = th * (1 + k1 * t2 + k2 * t2 * t2)
        drho = 1 + 3 * k1 * t2 + 5 * k2 * t2 * t2
        a = e1 * c + 2 * e2 * c * s
        g = 1 + th / self._tm * a
        h = rho * g
        dh_dth = drho * g + rho * a / self._tm
        return h, dh_dth, rho, g, a

    def monotonic(self, n: int = 721) -> bool:
        th = np.linspace(0, self._tm, 200)[:, None]
        ph = np.linspace(-np.pi, np.pi, n)[None]
        _, d, _, g, _ = self._h(th, np.cos(ph), np.sin(ph))
        return bool(np.all(d > 0) and np.all(g > 0))

    # -- projection ------------------------------------------------------------------------
    def _project(self, P, want_jac):
        fx, fy, cx, cy, k1, k2, e1, e2 = self.params
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        n = np.hypot(X, Y)
        r2 = n * n + Z * Z
        th = np.arctan2(n, Z)
        safe = n > 1e-300
        nn = np.where(safe, n, 1.0)
        c = np.where(safe, X / nn, 1.0)
        s = np.where(safe, Y / nn, 0.0)
        h, dh_dth, rho, g, a = self._h(th, c, s)
        valid = (th < self._tm) & (dh_dth > 0) & (g > 0) & (r2 > 0)
        uv = np.stack([cx + fx * h * c, cy + fy * h * s], -1)
        uv[~valid] = np.nan
        if not want_jac:
            return uv, None, None
        N = len(P)
        # ∂θ/∂P, ∂c/∂P, ∂s/∂P
        with np.errstate(invalid="ignore", divide="ignore"):
            dth = np.stack([Z * X / nn, Z * Y / nn, -n], -1) / r2[:, None]
            n3 = nn ** 3
            dc = np.stack([Y * Y / n3, -X * Y / n3, np.zeros(N)], -1)
            ds = np.stack([-X * Y / n3, X * X / n3, np.zeros(N)], -1)
        dh_dc = rho * th / self._tm * (e1 + 2 * e2 * s)
        dh_ds = rho * th / self._tm * (2 * e2 * c)
        dh = dh_dth[:, None] * dth + dh_dc[:, None] * dc + dh_ds[:, None] * ds
        JP = np.empty((N, 2, 3))
        JP[:, 0] = fx * (dh * c[:, None] + h[:, None] * dc)
        JP[:, 1] = fy * (dh * s[:, None] + h[:, None] * ds)
        # on the axis: the pinhole limit (ρ ≈ θ ≈ n/Z, g ≈ 1)
        ax = ~safe
        if ax.any():
            Za = Z[ax]
            JP[ax] = 0.0
            JP[ax, 0, 0] = fx / Za
            JP[ax, 1, 1] = fy / Za
        Jt = np.zeros((N, 2, 8))
        Jt[:, 0, 0] = h * c
        Jt[:, 1, 1] = h * s
        Jt[:, 0, 2] = 1.0
        Jt[:, 1, 3] = 1.0
        t3 = th ** 3
        dh_k1 = t3 * g
        dh_k2 = t3 * th * th * g
        dh_e1 = rho * th / self._tm * c
        dh_e2 = rho * th / self._tm * 2 * c * s
        for j, dhp in ((4, dh_k1), (5, dh_k2), (6, dh_e1), (7, dh_e2)):
            Jt[:, 0, j] = fx * dhp * c
            Jt[:, 1, j] = fy * dhp * s
        JP[~valid] = np.nan
        Jt[~valid] = np.nan
        return uv, JP, Jt

    def _unproject(self, uv):
        fx, fy, cx, cy = self.params[:4]
        a = (uv[:, 0] - cx) / fx
        b = (uv[:, 1] - cy) / fy
        target = np.hypot(a, b)
        safe = target > 0
        c = np.where(safe, a / np.where(safe, target, 1.0), 1.0)
        s = np.where(safe, b / np.where(safe, target, 1.0), 0.0)
        hmax = self._h(np.full_like(target, self._tm), c, s)[0]
        ok = target < hmax
        lo = np.zeros_like(target)
        hi = np.full_like(target, self._tm)
        th = np.clip(target, 0, self._tm * 0.999)
        for _ in range(60):
            h, d, *_ = self._h(th, c, s)
            f = h - target
            lo = np.where(f < 0, th, lo)
            hi = np.where(f >= 0, th, hi)
            with np.errstate(invalid="ignore", divide="ignore"):
                step = th - f / d
            inside = (step > lo) & (step < hi) & np.isfinite(step)
            th_new = np.where(inside, step, 0.5 * (lo + hi))
            if np.all(np.abs(th_new - th) <= 1e-16 * np.maximum(1.0, th)):
                th = th_new
                break
            th = th_new
        st = np.sin(th)
        d = np.stack([st * c, st * s, np.cos(th)], -1)
        d[~ok] = np.nan
        return d


def thesis_like(image_size=(2592, 1944)) -> Panomorph:
    """The ``panomorph`` preset: 182° FOV in a 2592×1944 image (000 §6.2, L3262), resolution
    peak ≈ 750 px from the centre, ±7 % azimuthal asymmetry at the rim."""
    m = Panomorph([684.0, 534.0, 1301.3, 968.2, 0.12, -0.035, 0.04, 0.03], image_size,
                  config={"theta_max_deg": 91.0})
    assert m.monotonic()
    return m
