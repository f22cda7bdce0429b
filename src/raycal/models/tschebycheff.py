"""``tschebycheff``: pinhole projection with Tschebycheff (Chebyshev) additional parameters
(001 §2.4.3.6, Eq 2.21–2.24; Abraham 2004).

Maths::

    u = (S_xy C_y X/Z + x_h,  C_y Y/Z + y_h)                      undistorted pixel
    ξ = (u_x − (W − 1)/2) / (W/2),  η = (u_y − (H − 1)/2) / (H/2)   image normalised to [−1, 1]
    dx = Σ a_cr T_c(ξ) T_r(η),   dy = Σ b_cr T_c(ξ) T_r(η)          (Eq 2.21/2.22, pixels)
    pixel = u + (dx, dy)

``T_sx = 2/W``, ``T_sy = 2/H`` as in Eq 2.22; the origin is the image centre (a fixed,
parameter-free normalisation; the thesis leaves the origin implicit). ``T_n`` by the recurrence
``T_{n+1} = 2x T_n − T_{n−1}``.

Coefficient matrices, order 3 (Eq 2.23). The printed matrices are indexed ``[x-degree][y-degree]``:
only that reading makes the zeroed entries the ones "directly correlated" with the intrinsics
(``a_00``/``b_00`` ≡ principal point, ``a_10`` ≡ ``T_1(ξ)`` in dx ≡ C_x, ``b_01`` ≡ ``T_1(η)`` in dy
≡ C_y); read the other way, P0 would be a uniform scale, exactly degenerate with C_y. So::

    order 1:  P0 → dx: T_0(ξ)T_1(η),  dy: T_1(ξ)T_0(η)             (symmetric shear)
    order 2:  P1 → dx: T_2(ξ),  dy: −T_1(ξ)T_1(η);   P2 → dy: T_2(ξ)
              P3 → dx: T_1(ξ)T_1(η),  dy: −T_2(η);   P4 → dx: T_2(η)
    order k ≥ 3: for x-degree i = k … 0 (y-degree k − i): one free coefficient in dx, then one in dy
              (order 3: P5 … P12 exactly as Eq 2.23)

The order-2 couplings remove the two projective combinations (``x², xy`` / ``xy, y²``) that a tilt
of the camera produces, as in Tang's Legendre set (Eq 2.31). Higher ``config["degree"]``
continues the order-k rule. Parameters: ``Cy, Sxy, xh, yh, P0 … P12`` — 17 for degree 3: Eq 2.24
lists 4 intrinsics + Tk6 … Tk18 (13, ``P_i = Tk_{i+6}``; ``T_sx, T_sy`` are fixed), whereas Table
7.1 says "18 parameter"; we follow Eq 2.24 (brief D7).

Valid region: ``Z > 0``, ``(ξ, η)`` inside ``[−1 − margin, 1 + margin]²`` (``config["margin"]``,
default 0.25), ``det ∂pixel/∂m > 0`` and the pixel inside the field disc (``base.py``); back
projection by safeguarded Newton (``_plane_ap``).
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np

from ._plane_ap import LinearAPModel, cheb_basis, tensor_terms_phi
from .registry import register


def tschebycheff_terms(degree: int):
    """Term table ``[(param, axis, x_deg, y_deg, sign), ...]`` and parameter count."""
    terms = []
    if degree >= 1:
        terms += [(0, 0, 0, 1, 1.0), (0, 1, 1, 0, 1.0)]
    j = 1
    if degree >= 2:
        terms += [(1, 0, 2, 0, 1.0), (1, 1, 1, 1, -1.0), (2, 1, 2, 0, 1.0),
                  (3, 0, 1, 1, 1.0), (3, 1, 0, 2, -1.0), (4, 0, 0, 2, 1.0)]
        j = 5
    for k in range(3, degree + 1):
        for i in range(k, -1, -1):
            terms.append((j, 0, i, k - i, 1.0))
            terms.append((j + 1, 1, i, k - i, 1.0))
            j += 2
    return terms, j


@register("tschebycheff")
class Tschebycheff(LinearAPModel):
    """Pinhole + Tschebycheff APs (Eq 2.21–2.24); see the module docstring."""

    example: ClassVar[dict] = {
        "params": [1000.0, 1.002, 645.3, 482.1,
                   0.4, -1.2, 0.6, 0.9, -0.5, -3.5, 0.3, 0.2, -0.4, 0.25, 0.1, -0.3, -0.2],
        "image_size": [1280, 960],
        "config": {"degree": 3},
    }

    @classmethod
    def default_config(cls) -> dict:
        return {"degree": 3, "margin": 0.25}

    def _configure(self) -> None:
        deg = int(self.config["degree"])
        if deg < 1:
            raise ValueError("tschebycheff: config 'degree' must be ≥ 1")
        self.config["degree"] = deg
        self._terms, self._n_ap = tschebycheff_terms(deg)
        super()._configure()

    @classmethod
    def _ap_names(cls, config):
        return tuple(f"P{i}" for i in range(tschebycheff_terms(int(config["degree"]))[1]))

    def _phi(self, xi, eta):
        deg = self.config["degree"]
        Tx, dTx = cheb_basis(xi, deg)
        Ty, dTy = cheb_basis(eta, deg)
        return tensor_terms_phi(self._terms, self._n_ap, Tx, dTx, Ty, dTy)
