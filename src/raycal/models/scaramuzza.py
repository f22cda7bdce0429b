"""``scaramuzza``: the OCamCalib omnidirectional model (Scaramuzza et al. 2006; 001 Eq 2.8/2.9).

OCamCalib's own conventions (MATLAB, ``ocam_model``)::

    sensor point (u, v):  u along image ROWS, v along image COLUMNS (u is OCamCalib's "x"!)
    cam2world:   [u; v] = A⁻¹ ([row; col] − [xc; yc]),  A = [[c, d], [e, 1]]
                 ray_oc = (u, v, f(ρ)),  ρ = √(u² + v²),  f(ρ) = a0 + a2 ρ² + … + aN ρᴺ  (a1 = 0)
    world2cam:   solve f(ρ) = m ρ,  m = z_oc / √(x_oc² + y_oc²), for the real root ρ > 0;
                 u = ρ x_oc/√(·), v = ρ y_oc/√(·);  row = c u + d v + xc,  col = e u + v + yc

with ``row, col`` 1-based MATLAB pixel coordinates, ``xc`` the centre ROW and ``yc`` the centre
COLUMN, and ``a0 < 0`` so that the optical axis is ``−z_oc``.

raycal conventions (CONVENTIONS.md §1: ``x = col − 1``, ``y = row − 1``; camera x right, y down,
z forward). The OCamCalib camera frame (x_oc down the rows, y_oc along the columns, z_oc backwards)
is the raycal frame under the proper rotation ``(X, Y, Z) = (y_oc, x_oc, −z_oc)``, so in raycal
terms, for a point ``P = (X, Y, Z)``, ``n = √(X² + Y²)``::

    f(ρ) + (Z / n) ρ = 0,  ρ ∈ [0, ρ_lim]              (the polynomial root, as world2cam)
    s = ρ / n,  u = s Y (row offset),  v = s X (column offset)
    x = e u + v + cx,     y = c u + d v + cy,     cx = yc − 1,  cy = xc − 1

and back projection (cam2world, closed form) is ``u = ((y − cy) − d (x − cx)) / (c − d e)``,
``v = (x − cx) − e u``, ray ``(v, u, −f(ρ))``. Parameters, in order:
``cx, cy`` (raycal pixels of the centre), ``c, d, e`` (OCamCalib's affine, unchanged),
``p0, p2, …, pN`` — OCamCalib's ``ss`` without the fixed ``a1 = 0``, conditioned as
``p_k = a_k Rᵏ`` with the fixed radius ``R = config["rho_scale"]`` (default half the image
diagonal), so ``f(ρ) = Σ p_k (ρ/R)ᵏ`` and all coefficients are O(100 px) instead of spanning
10 orders of magnitude; ``config["degree"] = N``.
:func:`from_ocamcalib` / :meth:`Scaramuzza.to_ocamcalib` convert exactly.

Root selection and valid domain: ``ρ_lim`` is the first radius where the ray angle
``ψ(ρ) = atan2(ρ, −f(ρ))`` stops increasing — the first positive root of
``ρ f'(ρ) − f(ρ) = −a0 + Σ (k − 1) a_k ρᵏ`` — capped at ``config["rho_max"]`` (default: 1.5 × the
largest sensor radius of the image corners). On ``[0, ρ_lim]`` the map is injective, so the
polynomial ``aN ρᴺ + … + a2 ρ² + (Z/n) ρ + a0`` has at most one root there: the projection takes
the real roots (batched companion-matrix eigenvalues, as MATLAB's ``roots``), keeps the one in
``[0, ρ_lim]`` and polishes it by Newton steps on ``f(s n) + Z s = 0`` (well conditioned even on
the axis). OCamCalib instead returns NaN whenever more than one positive real root exists
anywhere; both agree inside the image. Rays beyond 90° (``f(ρ) > 0``) — and hence fields of view
beyond 180° — are supported wherever ``ψ`` keeps increasing. Pixels outside the field disc (one
image diagonal about the image centre, ``base.py``) are NaN, and so are points projecting there.

Inverse polynomial (OCamCalib's ``world2cam_fast``/``pol``): with ``config["projection"] =
"inverse-poly"`` the root is replaced by ``ρ(ψ)`` interpolated in a Chebyshev basis at
Chebyshev nodes of ``[0, ψ(ρ_lim)]`` (exact roots at the nodes); its degree rises (8 … 96) until
the max error against the exact root on 2001 check angles is below
``config["inverse_tol_px"]`` (pixels, default 1e-6); :attr:`Scaramuzza.inverse_poly_report` gives degree and
max/RMS error. Jacobians in that mode are those of the exact model at the fitted root.

Jacobians (implicit function theorem on ``G(s) = f(s n) + Z s``): ``G_s = n f'(ρ) + Z``
(``= (n/ρ)(ρ f' − f) > 0`` on the valid domain), ``∂s/∂q = −G_q / G_s`` with
``G_X = (f'(ρ)/ρ) s² X``, ``G_Y = (f'(ρ)/ρ) s² Y``, ``G_Z = s``, ``G_{p_k} = (ρ/R)ᵏ``.

Bounds (``with_params`` clamps): ``p0 ≤ −1e-9``, ``0.5 ≤ c ≤ 2``, ``|d|, |e| ≤ 0.5``, centre
inside the image.
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np
from numpy.polynomial import chebyshev as C

from ..errors import InputError
from .base import CentralModel, Param
from ._plane_ap import first_positive_root as _first_positive_root
from .registry import register


def _bracketed_root(ss, m, rho_lim, iters: int = 100):
    """The root in ``(0, ρ_lim]`` of ``G(ρ) = f(ρ) + m ρ`` per slope ``m`` (NaN where none).

    On ``(0, ρ_lim)`` the ray's cotangent ``−f(ρ)/ρ`` is strictly monotone (``ρ_lim`` is the first
    root of its derivative's numerator ``ρ f′ − f``), so ``G = ρ (m + f/ρ)`` changes sign there
    at most once: the root exists iff ``G(ρ_lim)`` differs in sign from ``G(0) = a0``, and is the
    only real root of the polynomial in the interval (the one the companion matrix's smallest
    admissible eigenvalue gives). Newton steps safeguarded by bisection on the bracket, for all
    slopes at once; each step costs two polynomial evaluations instead of an eigen-decomposition.
    """
    pv = np.polynomial.polynomial.polyval
    dss = np.arange(1, len(ss)) * np.asarray(ss[1:], dtype=np.float64)
    m = np.asarray(m, dtype=np.float64)
    sgn = np.sign(ss[0]) if ss[0] != 0 else -1.0
    g_hi = sgn * (pv(rho_lim, ss) + m * rho_lim)
    has = g_hi <= 0.0                       # sign change on (0, ρ_lim] (sgn·G(0) > 0)
    lo = np.zeros_like(m)
    hi = np.full_like(m, rho_lim)
    x = 0.5 * hi
    tol = 4.0 * np.finfo(float).eps * rho_lim
    for _ in range(iters):
        g = sgn * (pv(x, ss) + m * x)
        gp = sgn * (pv(x, dss) + m)
        lo = np.where(g > 0.0, x, lo)
        hi = np.where(g > 0.0, hi, x)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = x - g / gp
        # closed bracket: at an exact root (g = 0, so x is the new ``hi`` and ``xn = x``) the
        # Newton point is kept; an open bracket threw it away for ~50 bisection steps
        inside = np.isfinite(xn) & (xn >= lo) & (xn <= hi)
        x_new = np.where(inside, xn, 0.5 * (lo + hi))
        done = np.abs(x_new - x) <= tol
        x = x_new
        if np.all(done | ~has):
            break
    return np.where(has, x, np.nan)


@register("scaramuzza")
class Scaramuzza(CentralModel):
    """OCamCalib polynomial model with affine (c, d, e) and centre; see the module docstring."""

    example: ClassVar[dict] = {
        # Fisheye2-like values (748×480, ~185° diagonal), OCamCalib degree 4
        "params": [384.66, 239.70, 0.99996, -0.0285, 0.0290,
                   -209.144, 430.81, -424.44, 735.54],
        "image_size": [748, 480],
        "config": {"degree": 4},
    }

    @classmethod
    def default_config(cls) -> dict:
        return {"degree": 4, "projection": "roots", "inverse_tol_px": 1e-6, "rho_max": None,
                "rho_scale": None}

    def _configure(self) -> None:
        N = int(self.config["degree"])
        if N < 2:
            raise ValueError("scaramuzza: config 'degree' must be ≥ 2")
        if self.config["projection"] not in ("roots", "inverse-poly"):
            raise ValueError("scaramuzza: config 'projection' must be 'roots' or 'inverse-poly'")
        self.config["degree"] = N
        self._cache = None

    @classmethod
    def _param_specs(cls, config):
        # f(ρ) = p0 + … is in pixels, p0 = a0 = −(near-axis focal length) (the axis is −z_oc)
        N = int(config["degree"])
        return ((Param("cx", "centre_x", "px"), Param("cy", "centre_y", "px"),
                 Param("c", "aspect", "1"), Param("d", "affine", "1"), Param("e", "affine", "1"),
                 Param("p0", "focal", "px", scale=-1.0))
                + tuple(Param(f"p{k}", "distortion", "px") for k in range(2, N + 1)))

    def bounds(self):
        w, h = self.image_size
        n = self.n_params
        lo = np.full(n, -np.inf)
        hi = np.full(n, np.inf)
        lo[:5] = [-0.5, -0.5, 0.5, -0.5, -0.5]
        hi[:5] = [w - 0.5, h - 0.5, 2.0, 0.5, 0.5]
        hi[5] = -1e-9
        return lo, hi

    def _params_changed(self) -> None:
        self._cache = None

    # -- polynomial helpers ---------------------------------------------------------------------
    @property
    def rho_scale(self) -> float:
        """The fixed radius ``R`` that conditions the coefficients (``config["rho_scale"]``,
        default half the image diagonal)."""
        r = self.config["rho_scale"]
        if r is None:
            w, h = self.image_size
            r = 0.5 * float(np.hypot(w, h))
        return float(r)

    @property
    def ss(self) -> np.ndarray:
        """OCamCalib's ``ss`` (ascending, with ``a1 = 0``): ``a_k = p_k / Rᵏ``."""
        p = self.params[5:]
        R = self.rho_scale
        N = len(p)
        a = p / R ** np.array([0] + list(range(2, N + 1)), dtype=np.float64)
        return np.concatenate([[a[0], 0.0], a[1:]])

    def _f(self, rho):
        return np.polynomial.polynomial.polyval(rho, self.ss)

    def _derived(self):
        if self._cache is not None:
            return self._cache
        cx, cy, c, d, e = self.params[:5]
        ss = self.ss
        N = len(ss) - 1
        h = np.array([-ss[0]] + [(k - 1) * ss[k] for k in range(1, N + 1)])
        lim = _first_positive_root(h)
        cap = self.config["rho_max"]
        if cap is None:
            w, hh = self.image_size
            corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, hh - 0.5], [w - 0.5, hh - 0.5]])
            u, v = self._sensor(corners, self.params[:5])
            cap = 1.5 * float(np.max(np.hypot(u, v)))
        self._cache = {"rho_lim": float(min(lim, cap)), "inv": None}
        return self._cache

    @staticmethod
    def _sensor(uv, p5):
        cx, cy, c, d, e = p5
        dx = uv[:, 0] - cx
        dy = uv[:, 1] - cy
        u = (dy - d * dx) / (c - d * e)
        v = dx - e * u
        return u, v

    @property
    def rho_lim(self) -> float:
        """Largest sensor radius of the valid domain (pixels)."""
        return self._derived()["rho_lim"]

    # -- exact root (world2cam) -------------------------------------------------------------------
    def _solve_s(self, P):
        """``s = ρ/n`` for each point (NaN where no root in ``[0, ρ_lim]``)."""
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        n = np.hypot(X, Y)
        norm = np.sqrt(n * n + Z * Z)
        ss = self.ss
        a = np.trim_zeros(ss, "b")
        N = len(a) - 1
        rho_lim = self.rho_lim
        s = np.full(len(P), np.nan)
        axis = n <= 1e-9 * norm
        # on (or numerically at) the axis: the linear term dominates, s = −a0/Z, then Newton
        with np.errstate(divide="ignore", invalid="ignore"):
            s[axis] = np.where(Z[axis] > 0, -ss[0] / Z[axis], np.nan)
        off = ~axis & (norm > 0)
        if off.any():
            m = Z[off] / n[off]
            if N <= 1:
                rho = -ss[0] / m
                rho = np.where((rho >= 0) & (rho <= rho_lim), rho, np.nan)
            else:
                rho = _bracketed_root(ss, m, rho_lim)
            s[off] = rho / n[off]
        # Newton polish on G(s) = f(s n) + Z s
        dss = np.array([k * ss[k] for k in range(1, len(ss))])
        for _ in range(3):
            rho = s * n
            G = np.polynomial.polynomial.polyval(rho, ss) + Z * s
            Gs = n * np.polynomial.polynomial.polyval(rho, dss) + Z
            with np.errstate(invalid="ignore", divide="ignore"):
                s = s - G / Gs
        rho = s * n
        bad = ~(s >= 0) | ~(rho <= rho_lim * (1 + 1e-12))
        s[bad] = np.nan
        return s

    # -- inverse polynomial (world2cam_fast) ------------------------------------------------------
    def _inverse_poly(self):
        cache = self._derived()
        if cache["inv"] is not None:
            return cache["inv"]
        rl = self.rho_lim
        psi_max = float(np.arctan2(rl, -self._f(rl)))

        def rho_of(x):                      # x ∈ [−1, 1] ↦ ψ ∈ [0, ψ_max] ↦ exact root ρ(ψ)
            psi = 0.5 * (np.asarray(x) + 1.0) * psi_max
            d = np.stack([np.sin(psi), np.zeros_like(psi), np.cos(psi)], -1)
            rho = self._solve_s(d) * np.sin(psi)
            return np.where(psi >= psi_max, rl, np.nan_to_num(rho, nan=rl))

        chk = np.linspace(-1.0, 1.0, 2001)
        ref = rho_of(chk)
        gain = 1.0 + float(np.max(np.abs(self.params[2:5])))
        tol = float(self.config["inverse_tol_px"])
        best = None
        for deg in (8, 12, 16, 24, 32, 48, 64, 96):
            coef = C.chebinterpolate(rho_of, deg)
            fit = C.Chebyshev(coef, domain=[0.0, psi_max])
            err = np.abs(C.chebval(chk, coef) - ref) * gain
            rep = {"degree": deg, "max_err_px": float(err.max()),
                   "rms_err_px": float(np.sqrt(np.mean(err ** 2))),
                   "psi_max_deg": float(np.degrees(psi_max))}
            if best is None or rep["max_err_px"] < best[1]["max_err_px"]:
                best = (fit, rep)
            if rep["max_err_px"] <= tol:
                break
        cache["inv"] = {"fit": best[0], "psi_max": psi_max, "report": best[1]}
        return cache["inv"]

    @property
    def inverse_poly_report(self) -> dict:
        """Degree and accuracy (max/RMS pixel error against the exact root) of the fitted
        Chebyshev inverse polynomial ``ρ(ψ)``."""
        return dict(self._inverse_poly()["report"])

    def _solve_s_poly(self, P):
        inv = self._inverse_poly()
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        n = np.hypot(X, Y)
        psi = np.arctan2(n, Z)
        ok = psi <= inv["psi_max"]
        rho = inv["fit"](np.where(ok, psi, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(n > 1e-9 * np.sqrt(n * n + Z * Z), rho / n, -self.params[5] / Z)
        s[~ok | ~(s >= 0)] = np.nan
        return s

    # -- the interface ----------------------------------------------------------------------------
    def _project(self, P, want_jac):
        cx, cy, c, d, e = self.params[:5]
        s = self._solve_s(P) if self.config["projection"] == "roots" else self._solve_s_poly(P)
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        A = e * Y + X
        B = c * Y + d * X
        uv = np.stack([s * A + cx, s * B + cy], -1)
        if not want_jac:
            return uv, None, None
        ss = self.ss
        n = np.hypot(X, Y)
        rho = s * n
        N = len(ss) - 1
        fp = np.polynomial.polynomial.polyval(rho, [k * ss[k] for k in range(1, N + 1)])
        fpr = np.polynomial.polynomial.polyval(rho, [k * ss[k] for k in range(2, N + 1)])  # f'/ρ
        Gs = n * fp + Z
        sX = -fpr * s * s * X / Gs
        sY = -fpr * s * s * Y / Gs
        sZ = -s / Gs
        JP = np.empty((len(P), 2, 3))
        JP[:, 0, 0] = s + A * sX
        JP[:, 0, 1] = e * s + A * sY
        JP[:, 0, 2] = A * sZ
        JP[:, 1, 0] = d * s + B * sX
        JP[:, 1, 1] = c * s + B * sY
        JP[:, 1, 2] = B * sZ
        Jt = np.zeros((len(P), 2, self.n_params))
        Jt[:, 0, 0] = 1.0
        Jt[:, 1, 1] = 1.0
        Jt[:, 1, 2] = Y * s
        Jt[:, 1, 3] = X * s
        Jt[:, 0, 4] = Y * s
        powers = [0] + list(range(2, N + 1))
        R = self.rho_scale
        for j, k in enumerate(powers):
            sa = -((rho / R) ** k) / Gs
            Jt[:, 0, 5 + j] = A * sa
            Jt[:, 1, 5 + j] = B * sa
        bad = ~np.isfinite(s)
        JP[bad] = np.nan
        Jt[bad] = np.nan
        return uv, JP, Jt

    def _unproject(self, uv):
        u, v = self._sensor(uv, self.params[:5])
        rho = np.hypot(u, v)
        d = np.stack([v, u, -self._f(rho)], -1)
        d[~(rho <= self.rho_lim)] = np.nan
        return d

    # -- OCamCalib interop ------------------------------------------------------------------------
    def to_ocamcalib(self) -> dict:
        """OCamCalib's ``ocam_model`` fields (``xc`` = centre row, ``yc`` = centre column, both
        1-based; ``ss`` ascending with ``a1 = 0``)."""
        cx, cy, c, d, e = (float(x) for x in self.params[:5])
        w, h = self.image_size
        return {"ss": [float(x) for x in self.ss], "xc": cy + 1.0, "yc": cx + 1.0,
                "c": c, "d": d, "e": e, "width": w, "height": h}


def from_ocamcalib(ss, xc, yc, c, d, e, image_size, **config) -> Scaramuzza:
    """Build a :class:`Scaramuzza` from OCamCalib's ``ocam_model`` values (``xc`` the centre ROW,
    ``yc`` the centre COLUMN, 1-based MATLAB; ``ss = [a0, a1, a2, …]`` ascending). Note that
    Urban's Improved OCamCalib stores ``xc``/``yc`` the other way round: pass them swapped."""
    ss = [float(x) for x in ss]
    if len(ss) < 3:
        raise InputError("OCamCalib 'ss' must hold at least a0, a1, a2")
    if ss[1] != 0.0:
        raise InputError(f"OCamCalib 'ss' has a1 = {ss[1]!r}; the model requires a1 = 0")
    cfg = {"degree": len(ss) - 1}
    cfg.update(config)
    m = Scaramuzza(np.zeros(5 + len(ss) - 1), image_size, config=cfg)
    R = m.rho_scale
    p = [ss[0]] + [a * R ** k for k, a in enumerate(ss) if k >= 2]
    m.params = np.array([float(yc) - 1.0, float(xc) - 1.0, c, d, e] + p, dtype=np.float64)
    m._params_changed()
    return m
