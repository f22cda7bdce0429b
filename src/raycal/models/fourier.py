"""``fourier``: pinhole projection with Fourier additional parameters (Tang, Fritsch & Cramer
2012 B; 001 §2.4.3.9, Eq 2.32–2.34).

Maths::

    u = (S_xy C_y X/Z + x_h,  C_y Y/Z + y_h)                         undistorted pixel
    ξ, η = u normalised to [−1, 1] over the image (as in :mod:`.legendre`),  u' = π ξ,  v' = π η
    c_mn = S cos(m u' + n v'),   s_mn = S sin(m u' + n v')           (Eq 2.32)
    Δx = Σ_{m=1..M} Σ_{n=−N..N} (a_mn c_mn + b_mn s_mn) + Σ_{n=1..N} (a_0n c_0n + b_0n s_0n)
    Δy = the same with primed coefficients                            (Eq 2.33)
    pixel = u + (Δx, Δy)

(Eq 2.32 prints "cos(μ ± nv)": ``μ = m u'``; Eq 2.33 is mislabelled "Tschebycheff" in the text —
brief erratum E4.) For ``M = N = 1`` these are the 16 parameters of Eq 2.34, in its order:
``a1 c10, a2 c01, a3 c1,−1, a4 c11, a5 s10, a6 s01, a7 s1,−1, a8 s11`` for Δx and ``a9 … a16``
for Δy; ``M = N = 2`` gives 48. General order: all cosines, then all sines, over the index pairs
sorted by ``(max(m, |n|), m > 0 and n ≠ 0, n, −m)``. ``S`` (``config["scale"]``, default 1:
coefficients in pixels). Parameters: ``Cy, Sxy, xh, yh, a1 … a_{4K}``.

The basis is 2π-periodic over the image: Δ takes equal values on opposite image borders, a
property of the published model. Valid region: ``Z > 0``, ``(ξ, η)`` in
``[−1 − margin, 1 + margin]²`` (default margin 0.25), ``det ∂pixel/∂m > 0`` and the pixel inside
the field disc (``base.py``); safeguarded Newton back projection (``_plane_ap``).
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np

from ._plane_ap import LinearAPModel
from .registry import register


def fourier_pairs(M: int, N: int):
    pairs = [(m, n) for m in range(0, M + 1) for n in range(-N, N + 1) if m >= 1 or n >= 1]
    return sorted(pairs, key=lambda p: (max(p[0], abs(p[1])), p[0] > 0 and p[1] != 0, p[1], -p[0]))


@register("fourier")
class Fourier(LinearAPModel):
    """Pinhole + Fourier APs (Tang et al. 2012 B); see the module docstring."""

    example: ClassVar[dict] = {
        "params": [1008.0, 0.9995, 639.4, 480.9,
                   0.8, -0.5, 0.3, 0.2, 1.1, -0.6, 0.25, -0.15,
                   -0.4, 0.7, 0.2, -0.3, 0.5, 1.2, -0.2, 0.1],
        "image_size": [1280, 960],
        "config": {"M": 1, "N": 1},
    }

    @classmethod
    def default_config(cls) -> dict:
        return {"M": 1, "N": 1, "scale": 1.0, "margin": 0.25}

    def _configure(self) -> None:
        M, N = int(self.config["M"]), int(self.config["N"])
        if M < 0 or N < 0 or M + N < 1:
            raise ValueError("fourier: config 'M', 'N' must be ≥ 0 with M + N ≥ 1")
        self.config["M"], self.config["N"] = M, N
        self._pairs = np.array(fourier_pairs(M, N), dtype=np.float64)
        self._n_ap = 4 * len(self._pairs)
        super()._configure()

    @classmethod
    def _ap_names(cls, config):
        M, N = int(config["M"]), int(config["N"])
        return tuple(f"a{i + 1}" for i in range(4 * len(fourier_pairs(M, N))))

    def _phi(self, xi, eta):
        S = float(self.config["scale"])
        K = len(self._pairs)
        mm, nn = self._pairs[:, 0], self._pairs[:, 1]
        arg = np.pi * (xi[:, None] * mm + eta[:, None] * nn)          # (N, K)
        c, s = S * np.cos(arg), S * np.sin(arg)
        n = len(xi)
        Phi = np.zeros((n, 2, self._n_ap))
        dPhi = np.zeros((n, 2, 2, self._n_ap))
        for axis in (0, 1):
            o = axis * 2 * K
            Phi[:, axis, o:o + K] = c
            Phi[:, axis, o + K:o + 2 * K] = s
            dPhi[:, axis, 0, o:o + K] = -s * np.pi * mm
            dPhi[:, axis, 1, o:o + K] = -s * np.pi * nn
            dPhi[:, axis, 0, o + K:o + 2 * K] = c * np.pi * mm
            dPhi[:, axis, 1, o + K:o + 2 * K] = c * np.pi * nn
        return Phi, dPhi
