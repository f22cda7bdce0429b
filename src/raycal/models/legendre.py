"""``legendre``: pinhole projection with Legendre additional parameters (Tang, Fritsch, Cramer &
Schneider 2012 A; 001 §2.4.3.8, Eq 2.28–2.31).

Maths::

    u = (C_y X/Z + x_h,  C_y Y/Z + y_h)                              undistorted pixel
    ξ = (u_x − (W − 1)/2) / b_x,  η = (u_y − (H − 1)/2) / b_y,  b = half the image size  (Eq 2.28)
    p_mn = S · L_m(ξ) L_n(η)                                        (Eq 2.29)
    Δx = Σ a_j p_mn,  Δy = Σ a'_j p_mn,   pixel = u + (Δx, Δy)       (Eq 2.31, pixels)

``L_n`` by Bonnet's recurrence. Terms: every ``(m, n)`` with ``m ≤ M_x``, ``n ≤ N_y``,
``(m, n) ≠ (0, 0)``, in the lexicographic order of Eq 2.30 (total degree, then ``m``
descending). Δx takes ``a_1 … a_K`` in that order; Δy reuses four of them to remove the
similarity and projective combinations that the interior/exterior orientation already model —
``p_10 → +a_2``, ``p_01 → −a_1``, ``p_11 → −a_3``, ``p_02 → −a_4`` — and takes new parameters
for every other term. Eq 2.31 is printed only up to ``a_22 p_21``; this rule is Tang et al.'s
published set and reproduces the thesis's count of 34 parameters for ``M_x = 4, N_y = 3``
(19 in Δx + 15 new in Δy). Since ``a_1, a_2`` already carry affinity and shear, the interior
orientation has a single focal length: parameters ``Cy, xh, yh, a1 … a34``. ``S``
(``config["scale"]``, default 1: coefficients in pixels) is Tang's conditioning factor.

Valid region: ``Z > 0``, ``(ξ, η)`` in ``[−1 − margin, 1 + margin]²`` (``config["margin"]``,
default 0.25), ``det ∂pixel/∂m > 0`` and the pixel inside the field disc (``base.py``);
safeguarded Newton back projection (``_plane_ap``).
"""
from __future__ import annotations

from typing import ClassVar

from ._plane_ap import LinearAPModel, leg_basis, tensor_terms_phi
from .registry import register


def legendre_terms(mx: int, ny: int):
    """Term table ``[(param, axis, m, n, sign)]`` and the parameter count."""
    pairs = [(m, t - m) for t in range(1, mx + ny + 1) for m in range(min(t, mx), -1, -1)
             if t - m <= ny]
    terms = [(j, 0, m, n, 1.0) for j, (m, n) in enumerate(pairs)]
    K = len(pairs)
    idx = {p: j for j, p in enumerate(pairs)}
    shared = {(1, 0): (idx[(0, 1)], 1.0), (0, 1): (idx[(1, 0)], -1.0),
              (1, 1): (idx[(2, 0)], -1.0), (0, 2): (idx[(1, 1)], -1.0)}
    j = K
    for m, n in pairs:
        if (m, n) in shared:
            pj, sign = shared[(m, n)]
            terms.append((pj, 1, m, n, sign))
        else:
            terms.append((j, 1, m, n, 1.0))
            j += 1
    return terms, j


@register("legendre")
class Legendre(LinearAPModel):
    """Pinhole + Legendre APs (Tang et al. 2012 A); see the module docstring."""

    intrinsic_names = ("Cy", "xh", "yh")
    example: ClassVar[dict] = {
        # a few pixels of smooth distortion, decaying with the term order
        "params": [1005.0, 641.7, 481.2,
                   0.8, 0.256, -1.206, -0.594, -0.273, -0.541, 0.03, 0.619, -0.211, -0.248,
                   0.184, 0.126, 0.035, -0.294, -0.009, 0.199, -0.367, -0.119, -0.475, -0.309,
                   -0.425, -0.052, -0.272, 0.056, 0.031, -0.036, -0.472, -0.098, -0.009, 0.019,
                   -0.255, -0.077, -0.155, -0.124],
        "image_size": [1280, 960],
        "config": {"mx": 4, "ny": 3},
    }

    @classmethod
    def default_config(cls) -> dict:
        return {"mx": 4, "ny": 3, "scale": 1.0, "margin": 0.25}

    def _configure(self) -> None:
        mx, ny = int(self.config["mx"]), int(self.config["ny"])
        if mx < 2 or ny < 2:
            raise ValueError("legendre: config 'mx' and 'ny' must be ≥ 2")
        self.config["mx"], self.config["ny"] = mx, ny
        self._terms, self._n_ap = legendre_terms(mx, ny)
        super()._configure()

    @classmethod
    def _ap_names(cls, config):
        return tuple(f"a{i + 1}" for i in range(legendre_terms(int(config["mx"]), int(config["ny"]))[1]))

    def _phi(self, xi, eta):
        Lx, dLx = leg_basis(xi, self.config["mx"])
        Ly, dLy = leg_basis(eta, self.config["ny"])
        return tensor_terms_phi(self._terms, self._n_ap, Lx, dLx, Ly, dLy,
                                float(self.config["scale"]))
