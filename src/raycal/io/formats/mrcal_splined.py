"""mrcal's ``LENSMODEL_SPLINED_STEREOGRAPHIC_order=O_Nx=NX_Ny=NY_fov_x_deg=F`` as a ray oracle,
so that ``raycal import`` can convert it to raycal's surface model (the conversion error is
reported); raycal does not calibrate this model itself.

The lens model (mrcal's documentation, "splined stereographic"; the knot layout and basis checked
against mrcal itself in ``tests/test_formats.py``)::

    u = 2 (x, y) / (|v| + z)                          (stereographic projection of v = (x, y, z))
    q = (fx, fy) ⊙ (u + Δu(u)) + (cx, cy)
    Δu(u) = Σ_ij B((u_x − x_i)/Δ) B((u_y − y_j)/Δ) c_ij

with control points ``c_ij`` (intrinsics ``4 + 2 (j Nx + i) + {0, 1}``) on knots
``x_i = (i − (Nx − 1)/2) Δ``, ``y_j = (j − (Ny − 1)/2) Δ``, ``Δ = 4 tan(F/4) / (Nx − O)``, and ``B``
the uniform B-spline of order ``O`` (2: quadratic, 3: cubic) centred on its knot.

Back projection solves ``u + Δu(u) = ((q − c) / f)`` by Newton's method (analytic Jacobian of the
spline), then ``θ = 2 atan(|u|/2)``. NaN where Newton does not converge or ``u`` leaves the part
of the grid where every contributing control point exists.
"""
from __future__ import annotations

import re

import numpy as np

from ...errors import InputError
from ...models.base import CentralModel

PATTERN = re.compile(r"LENSMODEL_SPLINED_STEREOGRAPHIC_order=(\d+)_Nx=(\d+)_Ny=(\d+)"
                     r"_fov_x_deg=([0-9.]+)$")


def parse(lensmodel: str, source):
    m = PATTERN.match(lensmodel)
    if not m:
        return None
    order, nx, ny, fov = int(m.group(1)), int(m.group(2)), int(m.group(3)), float(m.group(4))
    if order not in (2, 3) or nx <= order or ny <= order or not (0 < fov < 360):
        raise InputError(f"{source}: unsupported splined model {lensmodel!r} (order 2 or 3, "
                         "Nx, Ny > order)")
    return order, nx, ny, fov


def _basis(t, order):
    """Centred uniform B-spline of ``order`` (2, 3) at ``t`` (in knot spacings) and its
    derivative."""
    a = np.abs(t)
    s = np.sign(t)
    if order == 3:
        b = np.where(a < 1, 2 / 3 - a * a + a ** 3 / 2,
                     np.where(a < 2, (2 - a) ** 3 / 6, 0.0))
        db = np.where(a < 1, -2 * a + 1.5 * a * a, np.where(a < 2, -0.5 * (2 - a) ** 2, 0.0)) * s
    else:
        b = np.where(a < 0.5, 0.75 - a * a, np.where(a < 1.5, 0.5 * (1.5 - a) ** 2, 0.0))
        db = np.where(a < 0.5, -2 * a, np.where(a < 1.5, -(1.5 - a), 0.0)) * s
    return b, db


class SplinedStereographic(CentralModel):
    """mrcal's splined stereographic lens model (read-only ray oracle for conversion)."""

    kind = "mrcal-splined-stereographic"
    estimable = False
    #: ``raycal import`` converts this oracle to the named raycal model, reporting the error
    convert_to = "surface"

    def __init__(self, lensmodel, intrinsics, image_size, source="<cameramodel>"):
        self.order, self.nx, self.ny, self.fov = parse(lensmodel, source)
        self.lensmodel = lensmodel
        n = 4 + 2 * self.nx * self.ny
        p = np.asarray(intrinsics, float)
        if p.size != n:
            raise InputError(f"{source}: {lensmodel} needs {n} intrinsics, got {p.size}")
        # set up without CameraModel.__init__: the parameter list depends on the lens-model
        # string, and this oracle is never calibrated, saved or registered
        names = tuple(["fx", "fy", "cx", "cy"] + [f"c{k}" for k in range(n - 4)])
        self.param_names = names            # the names() of CameraModel read one of these two
        self._pnames = names
        self._specs = ()
        self.config = {}
        self.params = p
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.covariance = None
        self.metadata = {}
        self.step = 4 * np.tan(np.radians(self.fov) / 4) / (self.nx - self.order)
        self.ctrl = p[4:].reshape(self.ny, self.nx, 2)
        self.kx = (np.arange(self.nx) - (self.nx - 1) / 2) * self.step
        self.ky = (np.arange(self.ny) - (self.ny - 1) / 2) * self.step
        # B reaches (order + 1)/2 knot spacings: inside the grid's last (order − 1)/2 spacings
        # every control point a pixel needs exists
        inner = (self.order - 1) / 2
        self.umax = ((self.nx - 1) / 2 - inner) * self.step, ((self.ny - 1) / 2 - inner) * self.step

    def _inside(self, u):
        return (np.abs(u[:, 0]) <= self.umax[0]) & (np.abs(u[:, 1]) <= self.umax[1])

    def correction(self, u):
        """``Δu (n, 2)`` and ``∂Δu/∂u (n, 2, 2)``."""
        bx, dbx = _basis((u[:, :1] - self.kx[None]) / self.step, self.order)    # (n, Nx)
        by, dby = _basis((u[:, 1:] - self.ky[None]) / self.step, self.order)    # (n, Ny)
        d = np.einsum("nj,ni,jik->nk", by, bx, self.ctrl)
        dx = np.einsum("nj,ni,jik->nk", by, dbx, self.ctrl) / self.step
        dy = np.einsum("nj,ni,jik->nk", dby, bx, self.ctrl) / self.step
        return d, np.stack([dx, dy], -1)

    def _project(self, P, want_jac):
        if want_jac:
            raise NotImplementedError("the mrcal splined oracle has no Jacobians; convert it")
        fx, fy, cx, cy = self.params[:4]
        n = np.linalg.norm(P, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = 2 * P[:, :2] / (n + P[:, 2])[:, None]
        ok = np.all(np.isfinite(u), -1)
        u = np.where(ok[:, None], u, 0.0)
        ok &= self._inside(u)
        d, _ = self.correction(u)
        w = u + d
        q = np.stack([fx * w[:, 0] + cx, fy * w[:, 1] + cy], -1)
        q[~ok] = np.nan
        return q, None, None

    def _unproject(self, uv):
        fx, fy, cx, cy = self.params[:4]
        target = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy], -1)
        u = target.copy()
        for _ in range(50):
            d, J = self.correction(u)
            r = u + d - target
            A = J + np.eye(2)[None]
            step = np.linalg.solve(A, r[..., None])[..., 0]
            u = u - step
            if np.nanmax(np.abs(step), initial=0.0) < 1e-14:
                break
        d, J = self.correction(u)
        ok = (np.max(np.abs(u + d - target), -1) < 1e-10) & self._inside(u) \
            & (np.linalg.det(J + np.eye(2)[None]) > 0)
        r = np.linalg.norm(u, axis=-1)
        th = 2 * np.arctan(r / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(r > 0, np.sin(th) / r, 1.0)
        D = np.stack([s * u[:, 0], s * u[:, 1], np.cos(th)], -1)
        D[~ok] = np.nan
        return D
