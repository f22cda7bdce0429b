"""``X+ff``: the free-function refinement of any model X (001 chapter 4).

Maths (001 Eq 4.1, 4.9, 4.16–4.17)::

    u = X.project(P)                      base model pixel ("undistorted" w.r.t. the FF layer)
    p = u + Δ_U2D(u)                      Δ_U2D: separable tables (raycal.tables)
    back projection: solve u + Δ_U2D(u) = p by Newton's method, started at u₀ = p + Δ_D2U(p)
                     (the D2U tables), then X.backproject(u)

so the round trip is exact to Newton precision (≤ 1e-9 px), not limited by the D2U fit.

Valid domain: X's, with the final pixel ``p`` inside the field disc (``base.py``); back
projection accepts a Newton solution only if its residual is ≤ ``ACCEPT_PX`` and
``det(I + ∂Δ/∂u) > 0`` there (the tables do not fold the image); anything else is NaN.
Jacobians by the chain rule: ``∂p/∂P = (I + ∂Δ/∂u) ∂u/∂P``, ``∂p/∂θ = (I + ∂Δ/∂u) ∂u/∂θ``;
back projection ``∂L/∂p = ∂L/∂u (I + ∂Δ/∂u)⁻¹`` and ``∂L/∂θ = ∂L/∂θ|_u`` (u does not depend on θ
because the tables are fixed). The parameter vector is the base model's; the tables are fixed
arrays estimated a posteriori from the base model's residuals (``raycal.calibrate.freefunction``),
as the thesis prescribes (001 L1389: the FF cannot enter the adjustment directly).

The tables are piecewise-linear between their nodes, so the map is continuous with kinks on the
node lines; Jacobians are the one-sided derivatives there.

Model file: ``"model": "X+ff"``; ``parameters`` = X's; ``config`` = ``{"base": <X's model dict as
raycal.models.description.to_dict gives>, "step", "n", "basis", "d2u": {"step", "n"}}``; sidecar arrays
``u2d_lhx``, ``u2d_lhy``, ``u2d_lv``, ``d2u_*`` (float32, as stored on a device) and X's own
arrays prefixed ``base__``.
"""
from __future__ import annotations

import copy

import numpy as np

from ..tables import SeparableTables, d2u_tables, fit_field
from .base import CameraModel, _as_pixels, _as_points
from .description import to_dict
from .registry import register

NEWTON_ITERS = 20
#: largest residual |u + Δ(u) − p| (px) of an accepted back projection (the round-trip promise)
ACCEPT_PX = 1e-9


def _base_from_dict(d: dict, params=None, arrays=None):
    from . import registry
    cls = registry.get(d["model"])
    p = np.array([float(v) for v in d["parameters"].values()]) if params is None else params
    size = tuple(d["image_size"])
    cov = d.get("covariance")
    cov = None if cov is None else np.array(cov, dtype=np.float64)
    return cls.from_parts(p, size, d.get("config", {}), cov, arrays or {}, d.get("metadata", {}))


def _base_specs(d: dict):
    from . import registry
    return registry.get(d["model"]).specs_for(d.get("config", {}))


@register("free-function")
class FreeFunctionModel(CameraModel):
    """A base model followed by free-function distortion tables (``kind = base.kind + "+ff"``)."""

    def __init__(self, params, image_size, config=None, covariance=None, metadata=None,
                 base: CameraModel | None = None, u2d: SeparableTables | None = None,
                 d2u: SeparableTables | None = None):
        super().__init__(params, image_size, config=config, covariance=covariance, metadata=metadata)
        if base is None:
            base = _base_from_dict(self.config["base"], self.params)
        self.base = base
        self.kind = base.kind + "+ff"
        self.central = base.central
        if u2d is None or d2u is None:
            raise ValueError("free-function model needs its U2D and D2U tables")
        self.u2d, self.d2u = u2d, d2u
        self._sync_config()

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def default_config(cls) -> dict:
        return {"base": None, "step": 4, "n": 16, "basis": "svd", "d2u": None}

    @classmethod
    def _param_specs(cls, config):
        b = config.get("base")
        if not isinstance(b, dict) or "model" not in b or "parameters" not in b:
            raise ValueError("config 'base' must be the base model's dict (raycal.models.description.to_dict)")
        return _base_specs(b)

    def bounds(self):
        return self.base.bounds()

    @classmethod
    def wrap(cls, base: CameraModel, u2d: SeparableTables, d2u: SeparableTables | None = None,
             metadata: dict | None = None) -> "FreeFunctionModel":
        """``base`` followed by the U2D tables (D2U computed from them when not given)."""
        if tuple(base.image_size) != (u2d.width, u2d.height):
            raise ValueError(f"tables cover {u2d.width}x{u2d.height}, the base model's image is "
                             f"{base.image_size[0]}x{base.image_size[1]}")
        if d2u is None:
            d2u = d2u_tables(u2d)
        cfg = {"base": to_dict(base), "step": u2d.step, "n": u2d.n, "basis": u2d.basis,
               "d2u": {"step": d2u.step, "n": d2u.n, "basis": d2u.basis}}
        return cls(base.params, base.image_size, config=cfg, covariance=base.covariance,
                   metadata=metadata, base=base, u2d=u2d, d2u=d2u)

    @classmethod
    def from_parts(cls, params, image_size, config, covariance, arrays, metadata):
        cfg = dict(cls.default_config())
        cfg.update(config or {})
        missing = [k for k in ("u2d_lhx", "u2d_lhy", "u2d_lv", "d2u_lhx", "d2u_lhy", "d2u_lv")
                   if k not in arrays]
        if missing:
            raise ValueError(f"free-function tables missing from the sidecar: {missing}")
        b = cfg["base"]
        base_arrays = {k[len("base__"):]: v for k, v in arrays.items() if k.startswith("base__")}
        base = _base_from_dict(b, np.asarray(params, dtype=np.float64), base_arrays)
        w, h = b["image_size"]
        u2d = SeparableTables.from_arrays(arrays, "u2d_", w, h, cfg["step"], cfg["basis"])
        dc = cfg.get("d2u") or {"step": cfg["step"], "basis": cfg["basis"]}
        d2u = SeparableTables.from_arrays(arrays, "d2u_", w, h, dc["step"], dc.get("basis", cfg["basis"]))
        return cls(params, image_size, config=cfg, covariance=covariance, metadata=metadata,
                   base=base, u2d=u2d, d2u=d2u)

    def arrays(self):
        out = {}
        out.update(self.u2d.arrays("u2d_"))
        out.update(self.d2u.arrays("d2u_"))
        for k, v in self.base.arrays().items():
            out["base__" + k] = v
        return out

    def _sync_config(self):
        self.config["base"] = to_dict(self.base)

    def _params_changed(self):
        self.base = self.base.with_params(self.params)
        self._sync_config()

    def with_params(self, params, covariance=None):
        m = super().with_params(params, covariance)
        return m

    def copy(self):
        return copy.deepcopy(self)

    @classmethod
    def example_model(cls) -> "FreeFunctionModel":
        """The pinhole example followed by a smooth local field of two bumps (≈1.5 px) and a
        gentle wave, fitted at n = 8, step 8."""
        from . import registry
        base = registry.get("pinhole").example_model()
        w, h = base.image_size

        def field(q):
            x, y = q[..., 0], q[..., 1]
            g1 = np.exp(-((x - 0.3 * w) ** 2 + (y - 0.6 * h) ** 2) / (2 * (0.08 * w) ** 2))
            g2 = np.exp(-((x - 0.7 * w) ** 2 + (y - 0.35 * h) ** 2) / (2 * (0.06 * w) ** 2))
            return np.stack([1.2 * g1 - 0.8 * g2 + 0.3 * np.sin(x / w * 5),
                             -0.6 * g1 + 1.5 * g2 + 0.2 * np.cos(y / h * 4)], -1)

        u2d = fit_field(field, w, h, 8, 8, "svd")
        return cls.wrap(base, u2d)

    # -- the interface -------------------------------------------------------------------------
    def _distort(self, u, jac=False):
        u = np.asarray(u, dtype=np.float64)
        ok = np.all(np.isfinite(u), -1)
        D = np.full(u.shape, np.nan)
        J = np.full(u.shape + (2,), np.nan) if jac else None
        if ok.any():
            if jac:
                D[ok], J[ok] = self.u2d(u[ok], jacobian=True)
            else:
                D[ok] = self.u2d(u[ok])
        return (D, J) if jac else D

    def project(self, points, jacobians: bool = False):
        P, shape = _as_points(points)
        if not jacobians:
            u = self.base.project(P)
            p = u + self._distort(u)
            p[~self.in_field(p)] = np.nan
            return p.reshape(shape + (2,))
        u, JP, Jt = self.base.project(P, jacobians=True)
        D, JD = self._distort(u, True)
        A = np.eye(2) + JD
        n = self.n_params
        p, JP, Jt = u + D, A @ JP, A @ Jt
        out = ~self.in_field(p)
        p[out], JP[out], Jt[out] = np.nan, np.nan, np.nan
        return p.reshape(shape + (2,)), JP.reshape(shape + (2, 3)), Jt.reshape(shape + (2, n))

    def undistort_pixels(self, pixels) -> np.ndarray:
        """Base-model pixels ``u`` with ``u + Δ_U2D(u) = p`` (Newton, D2U start), NaN where
        the input is not finite or outside the field, or where no orientation-preserving
        solution within ``ACCEPT_PX`` was found."""
        q, shape = _as_pixels(pixels)
        u = np.full(q.shape, np.nan)
        ok = np.all(np.isfinite(q), -1) & self.in_field(q)
        if ok.any():
            p = q[ok]
            x = p + self.d2u(p)
            for _ in range(NEWTON_ITERS):
                D, J = self.u2d(x, jacobian=True)
                r = x + D - p
                with np.errstate(invalid="ignore", divide="ignore"):
                    step = np.linalg.solve(np.eye(2) + J, r[..., None])[..., 0]
                step[~np.isfinite(step)] = 0.0
                x = x - step
                if np.max(np.abs(step)) < 1e-13:
                    break
            D, J = self.u2d(x, jacobian=True)
            A = np.eye(2) + J
            good = ((np.linalg.norm(x + D - p, axis=-1) <= ACCEPT_PX)
                    & (A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0] > 0))
            u[np.flatnonzero(ok)[good]] = x[good]
        return u.reshape(shape + (2,))

    def distort_pixels(self, pixels) -> np.ndarray:
        """``u + Δ_U2D(u)`` for base-model pixels ``u``."""
        q, shape = _as_pixels(pixels)
        return (q + self._distort(q)).reshape(shape + (2,))

    def backproject(self, pixels, jacobians: bool = False):
        q, shape = _as_pixels(pixels)
        u = self.undistort_pixels(q)
        if not jacobians:
            return self.base.backproject(u).reshape(shape + (6,))
        L, Ju, Jt = self.base.backproject(u, jacobians=True)
        ok = np.all(np.isfinite(u), -1)
        Jq = np.full((len(q), 6, 2), np.nan)
        if ok.any():
            _, JD = self.u2d(u[ok], jacobian=True)
            Jq[ok] = Ju[ok] @ np.linalg.inv(np.eye(2) + JD)
        n = self.n_params
        return L.reshape(shape + (6,)), Jq.reshape(shape + (6, 2)), Jt.reshape(shape + (6, n))

    def valid_region(self):
        return self.base.valid_region()

    def __repr__(self):
        return (f"<{self.kind} {self.image_size[0]}x{self.image_size[1]} n={self.u2d.n} "
                f"step={self.u2d.step} over {self.base!r}>")
