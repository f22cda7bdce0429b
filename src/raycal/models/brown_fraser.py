"""``brown-fraser``: the photogrammetric Brown model as in 001 Table 2.1 / Eq 2.11–2.14
(Brown 1971; Fraser 1997; Luhmann et al. 2011), on the normalised pinhole plane.

Maths (the "C_y = 1 first" variant of 001 L574: distortion on normalised coordinates, then focal
length, aspect and skew)::

    x_u = X/Z,  y_u = Y/Z,  ρ² = x_u² + y_u²
    dx_r = x_u (A1 ρ² + A2 ρ⁴ + A3 ρ⁶),       dy_r = y_u (A1 ρ² + A2 ρ⁴ + A3 ρ⁶)      (Eq 2.11)
    dx_t = 2 B2 x_u y_u + B1 (ρ² + 2 x_u²),    dy_t = 2 B1 x_u y_u + B2 (ρ² + 2 y_u²)  (Eq 2.12)
    x_drt = x_u + dx_r + dx_t,                 y_drt = y_u + dy_r + dy_t               (Eq 2.13)
    x_d = C_x (x_drt + C2 y_drt) + x_h,        y_d = C_y y_drt + y_h,   C_x = S_xy C_y (Eq 2.14)

Eq 2.15 (the "matrix form") omits the identity term (brief erratum E1); Eq 2.11–2.14 are
implemented. Parameters (Table 2.1): ``Cy, Sxy, xh, yh, A1, A2, A3, B1, B2, C2``. OpenCV's
5-coefficient model is the special case ``k1, k2, k3 = A1, A2, A3``, ``p1 = B2``, ``p2 = B1``,
``fx = S_xy C_y``, ``fy = C_y``, ``C2 = 0``.

Valid domain: ``Z > 0``, ``ρ² <`` the first positive root of ``1 + 3A1 s + 5A2 s² + 7A3 s³`` (the
radial map is monotonic) and ``det ∂pixel/∂(x_u, y_u) > 0``; back projection by the safeguarded
Newton of ``_plane_ap`` (NaN where it cannot be inverted); and the pixel inside the field disc
(one image diagonal about the image centre, ``base.py``). Bounds: ``C_y ≥ 1e-6``,
``0.2 ≤ S_xy ≤ 5``, ``|C2| ≤ 0.5``.
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np

from ._plane_ap import PinholeAPModel, brown_ap, radial_s_limit
from .base import Param
from .registry import register

#: ``Cy Sxy xh yh A1 A2 A3 B1 B2`` (the APs act on the normalised plane: dimensionless)
BROWN_AP_PARAMS = ((Param("Cy", "focal", "px"), Param("Sxy", "aspect", "1"),
                    Param("xh", "centre_x", "px"), Param("yh", "centre_y", "px"))
                   + tuple(Param(n, "distortion", "1") for n in ("A1", "A2", "A3", "B1", "B2")))


class BrownBase(PinholeAPModel):
    """Shared Brown machinery; subclasses may offset the radial term (``_k0``) and drop C2."""

    has_skew: ClassVar[bool] = True

    def bounds(self):
        n = self.n_params
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        lo[0] = 1e-6
        lo[1], hi[1] = 0.2, 5.0
        if self.has_skew:
            lo[9], hi[9] = -0.5, 0.5
        return lo, hi

    def _params_changed(self) -> None:
        self._slim = None

    def _k0(self):
        """Constant subtracted from the radial factor, and its parameter derivatives."""
        return 0.0, np.zeros(3)

    @property
    def s_limit(self) -> float:
        if getattr(self, "_slim", None) is None:
            A1, A2, A3 = self.params[4:7]
            k0, _ = self._k0()
            if 1.0 - k0 <= 0:
                self._slim = 0.0
            else:      # 1 − K0 + 3A1 s + 5A2 s² + 7A3 s³ > 0  ⇔  1 + 3A1' s + … with A' = A/(1 − K0)
                self._slim = radial_s_limit(A1 / (1 - k0), A2 / (1 - k0), A3 / (1 - k0))
        return self._slim

    def _skew(self):
        return self.params[9] if self.has_skew else 0.0

    def _g_valid(self, m):
        return (m[:, 0] ** 2 + m[:, 1] ** 2) < self.s_limit

    def _g_init(self, pix):
        Cy, Sxy, xh, yh = self.params[:4]
        Cx = Sxy * Cy
        y = (pix[:, 1] - yh) / Cy
        x = (pix[:, 0] - xh) / Cx - self._skew() * y
        return np.stack([x, y], -1)

    def _g(self, m, want_jac):
        Cy, Sxy, xh, yh, A1, A2, A3, B1, B2 = self.params[:9]
        C2 = self._skew()
        Cx = Sxy * Cy
        md, J, Jp = brown_ap(m, A1, A2, A3, B1, B2, True)
        k0, dk0 = self._k0()
        if k0 != 0.0:
            md = md - k0 * m
            J = J.copy()
            J[:, 0, 0] -= k0
            J[:, 1, 1] -= k0
            Jp = Jp.copy()
            Jp[:, :, :3] -= m[:, :, None] * dk0[None, None, :]
        xd, yd = md[:, 0], md[:, 1]
        pix = np.stack([Cx * (xd + C2 * yd) + xh, Cy * yd + yh], -1)
        A = np.array([[Cx, Cx * C2], [0.0, Cy]])
        Jm = A @ J
        Jt = None
        if want_jac:
            Jt = np.zeros((len(m), 2, self.n_params))
            Jt[:, 0, 0] = Sxy * (xd + C2 * yd)
            Jt[:, 1, 0] = yd
            Jt[:, 0, 1] = Cy * (xd + C2 * yd)
            Jt[:, 0, 2] = 1.0
            Jt[:, 1, 3] = 1.0
            Jt[:, :, 4:9] = A @ Jp
            if self.has_skew:
                Jt[:, 0, 9] = Cx * yd
        return pix, Jm, Jt


@register("brown-fraser")
class BrownFraser(BrownBase):
    """Brown–Fraser model of 001 Table 2.1; see the module docstring."""

    params_spec = BROWN_AP_PARAMS + (Param("C2", "skew", "1"),)
    example: ClassVar[dict] = {
        "params": [1010.0, 1.0008, 642.1, 478.3, -0.28, 0.09, -0.012, 4e-4, -3e-4, 1.5e-4],
        "image_size": [1280, 960],
    }
