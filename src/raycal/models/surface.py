"""The surface model (000 ch. 4): a camera as a cubic, uniform, clamped B-spline surface
``S(u, v)`` in 6-D Plücker space over an image rectangle, ``u = (x − x0)/(x1 − x0)``,
``v = (y − y0)/(y1 − y0)`` (4.2.1)–(4.2.2).

Construction (F1): sample the rays of an oracle (any camera model) or take given uncertain rays
on a pixel grid of spacing ``d_d`` over the rectangle, Euclidean-normalise them, fill gaps
(F2: linear extrapolation along x outside the visible area (4.2.5), linear interpolation across
holes (4.2.6); artificial points are never constrained or normalised) and fit ``(n_v, n_u)``
control points by least squares (:func:`raycal.spline.fit_surface`). A validity mask (sampled
from the oracle, or the data grid's validity) marks where back projection is defined.

Valid domain: the pixels of the rectangle ``config["region"]`` where the mask is set (no
extrapolation beyond the data: NaN outside), and the points whose projection lands there; the
rectangle (the image or a part of it) bounds the domain as the field disc of ``base.py`` does for
the formula models.

Back projection (F3): ``L' = S(u, v)``, then the Plücker constraint is enforced by the
minimum-norm correction in conditioned coordinates ``[d, m/ρ]`` (:func:`plucker.nearest_valid`,
``ρ`` = RMS moment of the data) and the line is Euclidean-normalised. Decision (brief F4/§4.2-3):
Förstner's symmetric rotation (:func:`plucker.enforce_constraint`) turns ``d`` by half the angular
violation of ``d·m = 0`` however small ``|m|`` is, which both costs accuracy on nearly central rays
and is not differentiable at ``m = 0``; the metric correction is smooth, exact on valid lines and
differs from Förstner's to second order when ``|m| ≈ ρ``. ``benchmarks/bench_surface.py`` reports
both.

Covariance of a back-projected ray (F4): the spline point ``S(u, v)`` is linear in the data, so
``Σ_S = Σ_q w_q² Σ_Q,q`` exactly (C10); it is carried through the correction and normalisation by
the correction's Jacobian, ``Σ_L = J Σ_S Jᵀ`` (rank 4: tangent to the Plücker quadric and the
normalisation). Pixel covariances add ``J_q Σ_q J_qᵀ``. Tested against Monte Carlo.

Forward projection (F5, replacing multi-start Nelder–Mead): in the C++ core, damped Gauss–Newton on
``(u, v)`` for the point–line incidence ``X × d − m = 0`` (4.3.8), started from a precomputed
inverse grid (directions seen from the caustic centre → seeds), with the wrong-direction guard
(L2148) and a count of distinct solutions (non-injective cameras): :meth:`project_all`.
Uncertain points are projected by the unscented transform (F6, ``κ`` configurable; the thesis's
``κ = 0``: ``W0 = 0``, ``Wi = 1/6``), the covariance taken about the projection of the mean.

Parameters: the control points (``P{j}_{i}_{c}``, row ``j`` along v, column ``i`` along u,
``c`` ∈ d0 d1 d2 m0 m1 m2). Sidecar arrays: knots, mask, and — for an uncertain surface — the
data covariances and the two smoothers that define the control-point covariance exactly
(``Σ_PP = (A_Iv ⊗ A_Iu ⊗ I) Σ_QQ (…)ᵀ``).
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..geometry import plucker
from ..spline import fit_surface, uniform_clamped_knots
from ..spline.basis import design_matrix
from ..spline.fit import UncertainSurface
from .base import CameraModel, Param, _as_pixels, _as_points
from .registry import register

_COORD = ("d0", "d1", "d2", "m0", "m1", "m2")


def _core():
    from ..core import _spline
    return _spline


def _fill_row(L, ok):
    """F2 along one row: linear extrapolation beyond the valid span, interpolation across holes.
    Returns the filled row and the weights ``(i, j, a, b)`` meaning ``L_k = a L_i + b L_j``."""
    n = len(L)
    idx = np.flatnonzero(ok)
    out = L.copy()
    rules = []
    if idx.size == 0:
        return out, None
    if idx.size == 1:
        for k in range(n):
            if not ok[k]:
                out[k] = L[idx[0]]
                rules.append((k, idx[0], idx[0], 1.0, 0.0))
        return out, rules
    first, last = idx[0], idx[-1]
    for k in range(first):                       # left of the visible area (4.2.5)
        xd = first - k
        out[k] = L[first] + xd * (L[first] - L[idx[1]])
        rules.append((k, first, idx[1], 1.0 + xd, -float(xd)))
    for k in range(last + 1, n):
        xd = k - last
        out[k] = L[last] + xd * (L[last] - L[idx[-2]])
        rules.append((k, last, idx[-2], 1.0 + xd, -float(xd)))
    for a, b in zip(idx[:-1], idx[1:]):          # holes (4.2.6)
        for k in range(a + 1, b):
            t = (k - a) / (b - a)
            out[k] = L[a] + t * (L[b] - L[a])
            rules.append((k, a, b, 1.0 - t, t))
    return out, rules


def fill_gaps(Q, ok, cov=None):
    """Fill a data grid ``Q (n_v, n_u, D)`` where ``ok`` is False (brief F2): rows first (along
    x), then columns for rows without any valid point. Covariances ``(n_v, n_u, D, D)`` of filled
    points follow the same linear combinations. Raises if nothing is valid."""
    Q = np.array(Q, dtype=np.float64)
    ok = np.asarray(ok, bool).copy()
    if not ok.any():
        raise InputError("surface model: no valid ray in the data grid; choose a region the "
                         "camera sees")
    C = None if cov is None else np.array(cov, dtype=np.float64)
    Q[~ok] = 0.0
    if C is not None:
        C[~ok] = 0.0

    def apply(Qline, Cline, okline):
        out, rules = _fill_row(Qline, okline)
        if rules is None:
            return out, Cline, False
        if Cline is not None:
            Cl = Cline.copy()
            for k, i, j, a, b in rules:
                Cl[k] = a * a * Cline[i] + b * b * Cline[j]
            Cline = Cl
        return out, Cline, True

    row_done = np.zeros(len(Q), bool)
    for r in range(len(Q)):
        Q[r], cr, row_done[r] = apply(Q[r], None if C is None else C[r], ok[r])
        if C is not None:
            C[r] = cr
    if not row_done.all():
        for c in range(Q.shape[1]):
            qc, cc, _ = apply(Q[:, c], None if C is None else C[:, c], row_done)
            Q[:, c] = qc
            if C is not None:
                C[:, c] = cc
    return Q, C


@register("surface")
class SurfaceModel(CameraModel):
    """The Plücker B-spline surface camera (see the module docstring)."""

    central = False

    @classmethod
    def default_config(cls) -> dict:
        return {"region": [0.0, 0.0, 1.0, 1.0], "control": [4, 4], "spacing": 0.0, "degree": 3,
                "rho": 1.0, "mask_step": 0.0, "kappa": 0.0, "data_shape": [0, 0]}

    def _configure(self) -> None:
        nv, nu = (int(c) for c in self.config["control"])
        p = int(self.config["degree"])
        if nv < p + 1 or nu < p + 1:
            raise InputError(f"surface model: control grid {nv}x{nu} too small for degree {p}")
        x0, y0, x1, y1 = (float(c) for c in self.config["region"])
        if not (x1 > x0 and y1 > y0):
            raise InputError(f"surface model: region {self.config['region']} must have x1 > x0, y1 > y0")
        self._knots_u = uniform_clamped_knots(nu, p)
        self._knots_v = uniform_clamped_knots(nv, p)

    @classmethod
    def _param_specs(cls, config):
        # control points of the Plücker surface: direction d (dimensionless), moment m = P × d (m)
        nv, nu = (int(c) for c in config["control"])
        return tuple(Param(f"P{j}_{i}_{c}", "control", "1" if c[0] == "d" else "m")
                     for j in range(nv) for i in range(nu) for c in _COORD)

    def __init__(self, params, image_size, config=None, covariance=None, metadata=None, *,
                 mask=None, data_cov=None, smoothers=None, knots=None):
        super().__init__(params, image_size, config=config, covariance=covariance, metadata=metadata)
        if knots is not None:
            self._knots_u = np.asarray(knots[0], float)
            self._knots_v = np.asarray(knots[1], float)
        self.mask = None if mask is None else np.asarray(mask, bool)
        self.data_cov = None if data_cov is None else np.asarray(data_cov, float)
        self.smoothers = None if smoothers is None else tuple(np.asarray(s, float) for s in smoothers)
        self._seeds = None
        self._params_changed()

    # -- geometry of the parameterisation ------------------------------------------------------
    @property
    def ctrl(self) -> np.ndarray:
        nv, nu = (int(c) for c in self.config["control"])
        return self.params.reshape(nv, nu, 6)

    def _params_changed(self) -> None:
        self._ctrl = np.ascontiguousarray(self.ctrl)
        self._region_arr = np.ascontiguousarray(self.region, dtype=np.float64)
        m = getattr(self, "mask", None)
        self._mask_u8 = (np.zeros((0, 0), np.uint8) if m is None
                         else np.ascontiguousarray(m, dtype=np.uint8))
        # seeds are only start values: they stay valid for nearby parameters (with_params in an
        # optimiser); call rebuild_seeds() after large changes

    @property
    def region(self):
        return tuple(float(c) for c in self.config["region"])

    def to_uv(self, pixels):
        x0, y0, x1, y1 = self.region
        q = np.asarray(pixels, float)
        return np.stack([(q[..., 0] - x0) / (x1 - x0), (q[..., 1] - y0) / (y1 - y0)], -1)

    def to_pixels(self, uv):
        x0, y0, x1, y1 = self.region
        uv = np.asarray(uv, float)
        return np.stack([x0 + uv[..., 0] * (x1 - x0), y0 + uv[..., 1] * (y1 - y0)], -1)

    def _valid_uv(self, uv):
        eps = 1e-12
        ok = np.all((uv >= -eps) & (uv <= 1 + eps), axis=-1) & np.all(np.isfinite(uv), -1)
        if self.mask is not None:
            step = float(self.config["mask_step"])
            x0, y0, _, _ = self.region
            q = self.to_pixels(np.where(ok[..., None], uv, 0.0))
            ix = np.clip(np.rint((q[..., 0] - x0) / step).astype(int), 0, self.mask.shape[1] - 1)
            iy = np.clip(np.rint((q[..., 1] - y0) / step).astype(int), 0, self.mask.shape[0] - 1)
            ok &= self.mask[iy, ix]
        return ok

    def surface(self) -> UncertainSurface:
        """The 6-D spline (with its data covariance when the model is uncertain)."""
        s = UncertainSurface(self.ctrl, *(self.smoothers or (None, None)), self.data_cov,
                             int(self.config["degree"]))
        s.knots_u, s.knots_v = self._knots_u, self._knots_v
        return s

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_rays(cls, lines, image_size, region, control, cov=None, valid=None, spacing=0.0,
                  mask=None, mask_step=0.0, metadata=None):
        """Fit to rays ``lines (n_qv, n_qu, 6)`` on the uniform grid over ``region`` (pixel
        ``(x0 + k (x1−x0)/(n_qu−1), …)``), optional covariances ``cov (n_qv, n_qu, 6, 6)``, and a
        validity grid (default: finite rays). ``mask`` (``mask_step`` px over the region) defaults
        to the data grid's validity."""
        Q = np.asarray(lines, dtype=np.float64)
        if Q.ndim != 3 or Q.shape[-1] != 6:
            raise InputError(f"surface model: rays must be an (n_v, n_u, 6) grid, got {Q.shape}")
        ok = np.all(np.isfinite(Q), -1) if valid is None else np.asarray(valid, bool) & np.all(np.isfinite(Q), -1)
        if cov is not None:
            cov = np.asarray(cov, float)
            if cov.shape != Q.shape[:2] + (6, 6):
                raise InputError(f"surface model: ray covariances must be (n_v, n_u, 6, 6), got {cov.shape}")
            ok &= np.all(np.isfinite(cov), axis=(-1, -2))
        Qv = Q.copy()
        Qv[ok] = plucker.euclidean_normalise(plucker.nearest_valid(Q[ok])) if ok.any() else Q[ok]
        mnorm = np.linalg.norm(Qv[ok][:, 3:], axis=-1) if ok.any() else np.zeros(1)
        rms = float(np.sqrt(np.mean(mnorm ** 2))) if mnorm.size else 0.0
        rho = rms if rms > 1e-9 else 1.0
        Qf, Cf = fill_gaps(Qv, ok, cov)
        nv, nu = (int(c) for c in control)
        if Qf.shape[0] < nv or Qf.shape[1] < nu:
            raise InputError(f"surface model: {Qf.shape[1]}x{Qf.shape[0]} data points cannot "
                             f"determine {nu}x{nv} control points; use a smaller --spacing or "
                             "fewer control points")
        s = fit_surface(Qf, (nv, nu), cov=0.0 if Cf is None else Cf)
        if mask is None and not ok.all():
            mask, mask_step = ok, None
        if mask is not None and not mask_step:
            x0, y0, x1, y1 = region
            mask_step = (x1 - x0) / (Q.shape[1] - 1)
            if abs((y1 - y0) / (Q.shape[0] - 1) - mask_step) > 1e-9 * mask_step:
                raise InputError("surface model: a data-grid mask needs equal spacing in x and y")
        config = {"region": [float(c) for c in region], "control": [nv, nu],
                  "spacing": float(spacing), "degree": 3, "rho": rho,
                  "mask_step": float(mask_step or 0.0), "kappa": 0.0,
                  "data_shape": [int(Q.shape[0]), int(Q.shape[1])]}
        return cls(s.ctrl.reshape(-1), image_size, config=config, metadata=metadata,
                   mask=mask, data_cov=None if Cf is None else s.data_cov,
                   smoothers=None if Cf is None else (s.A_Iu, s.A_Iv))

    @staticmethod
    def data_grid(region, spacing):
        """The pixel grid of spacing ``≤ spacing`` spanning ``region`` exactly:
        ``(xs, ys)`` with ``ceil(width/spacing) + 1`` samples in x (likewise y)."""
        x0, y0, x1, y1 = region
        nx = int(math.ceil((x1 - x0) / spacing - 1e-9)) + 1
        ny = int(math.ceil((y1 - y0) / spacing - 1e-9)) + 1
        return np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)

    @classmethod
    def from_model(cls, model, region=None, spacing=42.0, control=(8, 8), mask_step=2.0,
                   metadata=None):
        """Surface model of any ray oracle ``model`` (a :class:`CameraModel`): rays on the
        ``spacing`` grid over ``region`` (default: the bounding box of the valid pixels),
        validity mask sampled every ``mask_step`` px. ``control = (n_v, n_u)``."""
        w, h = model.image_size
        if region is None:
            region = valid_bounding_box(model)
        x0, y0, x1, y1 = (float(c) for c in region)
        if spacing <= 0:
            raise InputError("surface model: --spacing must be positive")
        xs, ys = cls.data_grid((x0, y0, x1, y1), spacing)
        X, Y = np.meshgrid(xs, ys)
        L = model.backproject(np.stack([X, Y], -1))
        mask = None
        if mask_step:
            mx = np.arange(x0, x1 + 1e-9, mask_step)
            my = np.arange(y0, y1 + 1e-9, mask_step)
            MX, MY = np.meshgrid(mx, my)
            mask = model.valid_pixels(np.stack([MX, MY], -1))
            if mask.all():
                mask = None
        meta = {"source": model.kind}
        meta.update(metadata or {})
        return cls.from_rays(L, (w, h), (x0, y0, x1, y1), control, spacing=spacing, mask=mask,
                             mask_step=mask_step if mask is not None else 0.0, metadata=meta)

    # -- back projection ---------------------------------------------------------------------
    def _eval_lines(self, uv, jac=False):
        core = _core()
        uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
        return core.backproject(self._ctrl, self._knots_u, self._knots_v,
                                int(self.config["degree"]), float(self.config["rho"]), uv, jac)

    def backproject(self, pixels, jacobians: bool = False):
        q, shape = _as_pixels(pixels)
        if not jacobians:
            # one C++ pass (pixel -> (u, v), _valid_uv, clamp, per-span power-basis spline,
            # constraint correction); identical to the path below to round-off (tested ≤ 1e-12)
            return _core().backproject_pixels(
                self._ctrl, self._knots_u, self._knots_v, int(self.config["degree"]),
                float(self.config["rho"]), np.ascontiguousarray(q, dtype=np.float64),
                self._region_arr, self._mask_u8, float(self.config["mask_step"] or 0.0)
            ).reshape(shape + (6,))
        uv = self.to_uv(q)
        ok = self._valid_uv(uv)
        uvc = np.where(ok[:, None], np.clip(uv, 0.0, 1.0), np.nan)
        L, JL = self._eval_lines(uvc, jacobians)
        if not jacobians:
            return L.reshape(shape + (6,))
        x0, y0, x1, y1 = self.region
        Jq = JL / np.array([x1 - x0, y1 - y0])
        Jt = self._param_jacobian(uvc)
        return L.reshape(shape + (6,)), Jq.reshape(shape + (6, 2)), Jt.reshape(shape + (6, self.n_params))

    def _corr_jacobian(self, uv):
        """Raw spline values ``S (n, 6)`` and ``J = ∂L/∂S (n, 6, 6)`` at ``uv``."""
        core = _core()
        S = core.surface_eval(self._ctrl, self._knots_u, self._knots_v, int(self.config["degree"]),
                              np.ascontiguousarray(np.nan_to_num(uv), dtype=np.float64), 0)[:, 0]
        _, J = plucker.nearest_valid(S, float(self.config["rho"]), jacobian=True)
        return S, J

    def _param_jacobian(self, uv):
        n = len(uv)
        Jt = np.zeros((n, 6, self.n_params))
        ok = np.all(np.isfinite(uv), -1)
        if ok.any():
            _, J = self._corr_jacobian(uv[ok])
            idx, w = self.surface().weights(uv[ok, 0], uv[ok, 1])      # (k, 16)
            blk = J[:, :, None, :] * w[:, None, :, None]                # (k, 6, 16, 6)
            cols = (idx[:, :, None] * 6 + np.arange(6)).reshape(len(idx), -1)
            sub = np.zeros((ok.sum(), 6, self.n_params))
            rows = np.arange(len(idx))[:, None, None]
            sub[rows, np.arange(6)[None, :, None], cols[:, None, :]] = blk.reshape(len(idx), 6, -1)
            Jt[ok] = sub
        Jt[~ok] = np.nan
        return Jt

    def backproject_cov(self, pixels, pixel_cov=None):
        """Lines and their covariance ``(…, 6, 6)``: the exact spline-point covariance from the
        data covariances (or, failing those, from ``self.covariance`` of the control points),
        pushed through the constraint correction's Jacobian; plus pixel covariances."""
        q, shape = _as_pixels(pixels)
        uv = self.to_uv(q)
        ok = self._valid_uv(uv)
        uvc = np.where(ok[:, None], np.clip(uv, 0.0, 1.0), np.nan)
        L, JL = self._eval_lines(uvc, True)
        C = np.zeros((len(q), 6, 6))
        if ok.any():
            if self.data_cov is not None:
                _, J = self._corr_jacobian(uvc[ok])
                SS = self.surface().point_cov(uvc[ok, 0], uvc[ok, 1])
                C[ok] += J @ SS @ np.swapaxes(J, -1, -2)
            elif self.covariance is not None:
                Jt = self._param_jacobian(uvc[ok])
                C[ok] += Jt @ self.covariance @ np.swapaxes(Jt, -1, -2)
        if pixel_cov is not None:
            x0, y0, x1, y1 = self.region
            Jq = JL / np.array([x1 - x0, y1 - y0])
            S = np.broadcast_to(np.asarray(pixel_cov, float), shape + (2, 2)).reshape(-1, 2, 2)
            C += Jq @ S @ np.swapaxes(Jq, -1, -2)
        C[~ok] = np.nan
        return L.reshape(shape + (6,)), C.reshape(shape + (6, 6))

    # -- forward projection ------------------------------------------------------------------
    def rebuild_seeds(self, grid: int = 96, per_span: int = 8, max_seeds: int = 4):
        """Precompute the inverse grid (start values of the forward projection).

        Samples the surface densely in ``(u, v)``, maps each valid ray direction ``d`` to the
        plane by the azimuthal equidistant projection about the mean direction, and stores for each
        of ``grid × grid`` cells the ``(u, v)`` of the nearest sample plus up to ``max_seeds − 1``
        more from distant parts of the ``(u, v)`` domain whose rays point into the same cell
        (non-injective cameras)."""
        from scipy.spatial import cKDTree
        nv, nu = (int(c) for c in self.config["control"])
        ns_u = int(np.clip(per_span * (nu - 3), 48, 400))
        ns_v = int(np.clip(per_span * (nv - 3), 48, 400))
        U, V = np.meshgrid(np.linspace(0, 1, ns_u), np.linspace(0, 1, ns_v))
        uv_all = np.stack([U.ravel(), V.ravel()], -1)
        ok_all = self._valid_uv(uv_all)
        L_all, _ = self._eval_lines(uv_all, False)
        ok_all &= np.all(np.isfinite(L_all), -1)
        if not ok_all.any():
            raise InputError("surface model: no valid ray to build the projection table from")
        L = L_all[ok_all]
        d = L[:, :3]
        try:
            C = plucker.closest_point(L)
            if not np.all(np.isfinite(C)):
                raise np.linalg.LinAlgError
        except np.linalg.LinAlgError:
            C = np.zeros(3)
        a = d.mean(0)
        a = a / np.linalg.norm(a) if np.linalg.norm(a) > 1e-6 else np.array([0.0, 0.0, 1.0])
        e1 = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        R = np.stack([e1, e2, a])
        y = L_all[:, :3] @ R.T
        rxy = np.hypot(y[:, 0], y[:, 1])
        th = np.arctan2(rxy, y[:, 2])
        with np.errstate(invalid="ignore", divide="ignore"):
            w_all = np.where(rxy[:, None] > 0, th[:, None] * y[:, :2] / np.maximum(rxy, 1e-300)[:, None], 0.0)
        w_all[~ok_all] = np.nan
        # local inverse Jacobian d(u, v)/dw of every sample (first-order seed correction)
        Wg = w_all.reshape(ns_v, ns_u, 2)
        dWu = np.gradient(Wg, 1.0 / (ns_u - 1), axis=1)
        dWv = np.gradient(Wg, 1.0 / (ns_v - 1), axis=0)
        Jw = np.stack([dWu, dWv], -1).reshape(-1, 2, 2)           # dw/d(u, v)
        det = Jw[:, 0, 0] * Jw[:, 1, 1] - Jw[:, 0, 1] * Jw[:, 1, 0]
        good = np.isfinite(det) & (np.abs(det) > 1e-12)
        Ji = np.zeros_like(Jw)
        with np.errstate(invalid="ignore", divide="ignore"):
            Ji[good] = np.linalg.inv(Jw[good])
        uv, w, Ji = uv_all[ok_all], w_all[ok_all], Ji[ok_all]
        lo, hi = w.min(0), w.max(0)
        ext = float(max(hi - lo)) * 1.04 + 1e-9
        dw = ext / grid
        w0 = (lo + hi) / 2 - ext / 2
        cx = w0[0] + (np.arange(grid) + 0.5) * dw
        cy = w0[1] + (np.arange(grid) + 0.5) * dw
        CX, CY = np.meshgrid(cx, cy)
        centres = np.stack([CX.ravel(), CY.ravel()], -1)
        tree = cKDTree(w)
        _, nearest = tree.query(centres)
        chosen_idx = np.full((grid * grid, max_seeds), -1)
        chosen_idx[:, 0] = nearest
        if max_seeds > 1:
            # another sheet: a sample pointing into the cell whose (u, v) the nearest sample's
            # local linearisation does not predict (the map folds or wraps there)
            sep = 4.0 / min(ns_u, ns_v)
            groups = tree.query_ball_point(centres, r=1.5 * dw)
            for c, g in enumerate(groups):
                if len(g) < 2:
                    continue
                g = np.asarray(g)
                n0 = nearest[c]
                pred = uv[n0] + (w[g] - w[n0]) @ Ji[n0].T
                far = np.abs(uv[g] - pred).max(-1) > sep
                if not far.any():
                    continue
                chosen = [n0]
                for k in g[far]:
                    if all(np.abs(uv[k] - uv[j]).max() > sep for j in chosen):
                        chosen.append(k)
                        if len(chosen) == max_seeds:
                            break
                chosen_idx[c, :len(chosen)] = chosen
        # per seed: u, v, w_x, w_y, d(u,v)/dw (row-major); the C++ core starts at
        # uv + J (w(X) − w_s)
        seeds = np.full((grid * grid, max_seeds, 8), np.nan)
        used = chosen_idx >= 0
        j = chosen_idx[used]
        seeds[used] = np.concatenate([uv[j], w[j], Ji[j].reshape(-1, 4)], -1)
        self._seeds = dict(R=np.ascontiguousarray(R), C=np.ascontiguousarray(C, dtype=float),
                           w0=np.ascontiguousarray(w0, dtype=float), dw=float(dw),
                           seeds=np.ascontiguousarray(seeds.reshape(grid, grid, max_seeds, 8)))
        return self._seeds

    def caustic_centre(self) -> np.ndarray:
        """Least-squares point closest to the model's rays (the origin used by the seed table)."""
        if self._seeds is None:
            self.rebuild_seeds()
        return self._seeds["C"].copy()

    def project_uv(self, points, threads: int = 0, max_iter: int = 40, fallback: int = 6,
                   max_all: int = 0):
        """Forward projection in spline coordinates: ``(uv (n, 2), n_solutions (n,))`` and,
        with ``max_all > 0``, all distinct solutions ``(n, max_all, 2)`` (NaN-padded)."""
        P, shape = _as_points(points)
        if self._seeds is None:
            self.rebuild_seeds()
        s = self._seeds
        uv, ns, allv = _core().project(self._ctrl, self._knots_u, self._knots_v,
                                       int(self.config["degree"]), float(self.config["rho"]),
                                       s["R"], s["C"], s["w0"], s["dw"], s["seeds"],
                                       np.ascontiguousarray(P), max_iter, 1e-13, 1e-9, 1e-7,
                                       fallback, threads, max_all)
        ok = self._valid_uv(uv)
        uv[~ok] = np.nan
        ns = np.where(ok, ns, 0)
        if max_all > 0:
            bad = ~self._valid_uv(allv)
            allv[bad] = np.nan
            return uv.reshape(shape + (2,)), ns.reshape(shape), allv.reshape(shape + (max_all, 2))
        return uv.reshape(shape + (2,)), ns.reshape(shape)

    def project_all(self, points, threads: int = 0, max_solutions: int = 4):
        """Every distinct projection found: ``(pixels (n, max_solutions, 2), count (n,))``,
        the first being :meth:`project`'s answer. ``count > 1`` where the model is not injective
        (a point seen twice through a mirror, or folds of an under-resolved surface)."""
        _, ns, allv = self.project_uv(points, threads, max_all=max_solutions)
        return self.to_pixels(allv), ns

    def project(self, points, jacobians: bool = False):
        P, shape = _as_points(points)
        uv, _ = self.project_uv(P)
        q = self.to_pixels(uv)
        if not jacobians:
            return q.reshape(shape + (2,))
        JP, Jt = self._project_jacobians(P, uv)
        return (q.reshape(shape + (2,)), JP.reshape(shape + (2, 3)),
                Jt.reshape(shape + (2, self.n_params)))

    def _project_jacobians(self, P, uv):
        """Implicit-function Jacobians of the forward projection: at a solution the residual
        ``r = X × d − m = S(X) d − m`` vanishes (and stays in the plane ⟂ d), so
        ``∂uv = −(J_uvᵀJ_uv)⁻¹J_uvᵀ (∂r/∂X δX + ∂r/∂θ δθ)`` with ``∂r/∂X = −S(d)``,
        ``∂r/∂L = [S(X), −I]``."""
        from ..geometry.so3 import skew
        n = len(P)
        JP = np.full((n, 2, 3), np.nan)
        Jt = np.full((n, 2, self.n_params), np.nan)
        ok = np.all(np.isfinite(uv), -1)
        if not ok.any():
            return JP, Jt
        L, JL = self._eval_lines(uv[ok], True)
        X = P[ok]
        G = np.concatenate([skew(X), -np.broadcast_to(np.eye(3), (len(X), 3, 3))], -1)  # ∂r/∂L
        Juv = G @ JL
        pinv = np.linalg.solve(np.swapaxes(Juv, 1, 2) @ Juv, np.swapaxes(Juv, 1, 2))   # (k, 2, 3)
        x0, y0, x1, y1 = self.region
        scale = np.array([x1 - x0, y1 - y0])[None, :, None]
        JP[ok] = -scale * (pinv @ (-skew(L[:, :3])))
        Jl = self._param_jacobian(uv[ok])                                            # (k, 6, P)
        Jt[ok] = -scale * (pinv @ (G @ Jl))
        return JP, Jt

    def project_cov(self, points, point_cov=None, kappa=None):
        """Pixels and their covariance. Point covariances go through the unscented transform
        (000 (2.2.25)–(2.2.33), F6): sigma points ``X ± √(3+κ) s_i`` (``s_i`` the columns of the
        Cholesky factor), weights ``W0 = κ/(3+κ)``, ``Wi = 1/(2(3+κ))``, covariance about the
        projection of the mean (L2191); ``κ`` from ``config['kappa']`` unless given. The model's
        own uncertainty (data or control covariance) adds ``G Σ_L Gᵀ`` to first order, ``G`` the
        implicit derivative of the pixel with respect to the ray."""
        P, shape = _as_points(points)
        q = self.project(P)
        C = np.zeros((len(P), 2, 2))
        if point_cov is not None:
            k = float(self.config["kappa"] if kappa is None else kappa)
            if 3 + k <= 0:
                raise InputError("surface model: kappa must exceed -3")
            S = np.broadcast_to(np.asarray(point_cov, float), (len(P), 3, 3))
            Lc = np.linalg.cholesky(S) * math.sqrt(3 + k)          # columns s_i
            sig = np.concatenate([P[:, None, :] + np.swapaxes(Lc, 1, 2),
                                  P[:, None, :] - np.swapaxes(Lc, 1, 2)], 1)   # (n, 6, 3)
            qs = self.project(sig.reshape(-1, 3)).reshape(len(P), 6, 2)
            dq = qs - q[:, None, :]
            Wi = 1.0 / (2 * (3 + k))
            C += Wi * np.einsum("nsi,nsj->nij", dq, dq)
            # the W0 term vanishes: the centre sigma point is the projected mean itself
        if self.data_cov is not None or self.covariance is not None:
            uv = self.to_uv(q)
            ok = np.all(np.isfinite(uv), -1)
            if ok.any():
                from ..geometry.so3 import skew
                L, CL = self.backproject_cov(q[ok])
                _, JL = self._eval_lines(np.clip(uv[ok], 0, 1), True)
                G = np.concatenate([skew(P[ok]), -np.broadcast_to(np.eye(3), (ok.sum(), 3, 3))], -1)
                Juv = G @ JL
                pinv = np.linalg.solve(np.swapaxes(Juv, 1, 2) @ Juv, np.swapaxes(Juv, 1, 2))
                x0, y0, x1, y1 = self.region
                H = -np.array([x1 - x0, y1 - y0])[None, :, None] * (pinv @ G)
                C[ok] += H @ CL @ np.swapaxes(H, 1, 2)
        C[~np.all(np.isfinite(q), -1)] = np.nan
        return q.reshape(shape + (2,)), C.reshape(shape + (2, 2))

    # -- serialisation -------------------------------------------------------------------------
    #: a control-point covariance with more parameters than this goes to the binary sidecar
    #: (its non-zero rows/columns only) instead of the JSON file
    COV_JSON_MAX = 600

    def _cov_in_sidecar(self):
        return self.covariance is not None and self.n_params > self.COV_JSON_MAX

    def json_covariance(self):
        """The covariance for the JSON model file, ``None`` when it is kept in the sidecar."""
        return None if self._cov_in_sidecar() else self.covariance

    def arrays(self):
        out = {"knots_u": self._knots_u, "knots_v": self._knots_v}
        if self._cov_in_sidecar():
            idx = np.flatnonzero(np.any(self.covariance != 0, axis=1))
            out["cov_index"] = idx
            out["cov_block"] = self.covariance[np.ix_(idx, idx)]
        if self.mask is not None:
            out["mask"] = self.mask
        if self.data_cov is not None:
            out["data_cov"] = self.data_cov
            out["smoother_u"], out["smoother_v"] = self.smoothers
        return out

    @classmethod
    def from_parts(cls, params, image_size, config, covariance, arrays, metadata):
        a = dict(arrays or {})
        unknown = set(a) - {"knots_u", "knots_v", "mask", "data_cov", "smoother_u", "smoother_v",
                            "cov_index", "cov_block"}
        if unknown:
            raise InputError(f"surface model: unexpected sidecar arrays {sorted(unknown)}")
        if "cov_block" in a:
            if covariance is not None:
                raise InputError("surface model: covariance given both in the file and the sidecar")
            idx = np.asarray(a["cov_index"], int)
            n = len(params)
            blk = np.asarray(a["cov_block"], float)
            if blk.shape != (len(idx), len(idx)) or (len(idx) and (idx.min() < 0 or idx.max() >= n)):
                raise InputError("surface model: sidecar covariance does not match the parameters")
            covariance = np.zeros((n, n))
            covariance[np.ix_(idx, idx)] = blk
        knots = (a["knots_u"], a["knots_v"]) if "knots_u" in a else None
        sm = (a["smoother_u"], a["smoother_v"]) if "data_cov" in a else None
        return cls(params, image_size, config=config, covariance=covariance, metadata=metadata,
                   mask=a.get("mask"), data_cov=a.get("data_cov"), smoothers=sm, knots=knots)

    @classmethod
    def example_model(cls) -> "SurfaceModel":
        """A small non-central camera: rays of a 320×240 pinhole (f = 300 px) whose origins are
        displaced radially by 2 mm per 100 px, 5×5 control points, d_d = 20 px."""
        return cls.from_model(_ExampleOracle(), region=(0.0, 0.0, 319.0, 239.0), spacing=20.0,
                              control=(5, 5), mask_step=0.0)


class _ExampleOracle(CameraModel):
    """A smooth non-central ray field (used only to build the example)."""

    def __init__(self):
        super().__init__([], (320, 240))

    def backproject(self, pixels, jacobians=False):
        q = np.asarray(pixels, float)
        x = (q[..., 0] - 160.0) / 300.0
        y = (q[..., 1] - 120.0) / 300.0
        d = np.stack([x + 0.05 * x * (x * x + y * y), y + 0.05 * y * (x * x + y * y), np.ones_like(x)], -1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        P = np.stack([0.006 * x, 0.006 * y, 0.004 * (x * x + y * y)], -1)
        return np.concatenate([d, np.cross(P, d)], -1)


def valid_bounding_box(model, step: float = 4.0):
    """Pixel rectangle ``(x0, y0, x1, y1)`` enclosing the model's valid pixels (sampled every
    ``step`` px, rounded outwards to the image)."""
    w, h = model.image_size
    xs = np.arange(0.0, w, step)
    ys = np.arange(0.0, h, step)
    X, Y = np.meshgrid(xs, ys)
    ok = model.valid_pixels(np.stack([X, Y], -1))
    if not ok.any():
        raise InputError(f"{model.kind}: no valid pixel in the image; nothing to fit")
    iy, ix = np.nonzero(ok)
    x0 = max(0.0, xs[ix.min()] - step)
    x1 = min(w - 1.0, xs[ix.max()] + step)
    y0 = max(0.0, ys[iy.min()] - step)
    y1 = min(h - 1.0, ys[iy.max()] + step)
    return (float(x0), float(y0), float(x1), float(y1))
