"""``brown-fryer``: Brown's model with *balanced* radial distortion (Clarke & Fryer 1998;
Luhmann et al. 2011; 001 §2.4.3.2, Eq 2.16), the "Brown-Fryer (9 parameter)" of 001 Table 7.1.

Maths, on the normalised pinhole plane as :mod:`.brown_fraser` (without the skew C2)::

    dx_r = x_u (A1 (ρ² − ρ0²) + A2 (ρ⁴ − ρ0⁴) + A3 (ρ⁶ − ρ0⁶))       (dy_r with y_u)
    x_d = S_xy C_y (x_u + dx_r + dx_t) + x_h,   y_d = C_y (y_u + dy_r + dy_t) + y_h

with the tangential ``dx_t, dy_t`` of Eq 2.12. Eq 2.16 as printed reads ``A2 (ρ⁴ − ρ0²)`` and
``A3 (ρ⁴ − ρ0⁶)``; the cited balanced form (Clarke & Fryer 1998) is ``A_k (ρ^{2k} − ρ0^{2k})``,
implemented here (brief erratum E2). ``ρ0`` (``config["rho0"]``, normalised units ``X/Z``,
default 0.5) is fixed, not estimated: the balance makes the radial curve cross zero at ``ρ0``,
which is equivalent to rescaling ``C_y`` by ``1 − K(ρ0)`` — it changes the parameter values, not
the camera. Parameters: ``Cy, Sxy, xh, yh, A1, A2, A3, B1, B2`` (9).

Valid domain: ``Z > 0``, ``1 − K(ρ0) + 3A1 ρ² + 5A2 ρ⁴ + 7A3 ρ⁶ > 0`` up to ``ρ`` (monotonic
radial map), ``det ∂pixel/∂(x_u, y_u) > 0`` and the pixel inside the field disc (one image
diagonal about the image centre, ``base.py``); safeguarded Newton back projection (NaN where
not invertible).
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np

from .brown_fraser import BROWN_AP_PARAMS, BrownBase
from .registry import register


@register("brown-fryer")
class BrownFryer(BrownBase):
    """Balanced Brown–Fryer model; see the module docstring."""

    has_skew = False
    params_spec = BROWN_AP_PARAMS
    example: ClassVar[dict] = {
        "params": [1010.0, 1.0008, 642.1, 478.3, -0.28, 0.09, -0.012, 4e-4, -3e-4],
        "image_size": [1280, 960],
        "config": {"rho0": 0.45},
    }

    @classmethod
    def default_config(cls) -> dict:
        return {"rho0": 0.5}

    def _k0(self):
        s0 = float(self.config["rho0"]) ** 2
        A1, A2, A3 = self.params[4:7]
        pw = np.array([s0, s0 ** 2, s0 ** 3])
        return float(A1 * pw[0] + A2 * pw[1] + A3 * pw[2]), pw
