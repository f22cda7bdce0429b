"""``extended-omni``: the extended omnidirectional model of 001 chapter 3 (Nekouei Shahraki 2022),
built on Mei's unified model, with Brown-style additional parameters (§3.4.2).

Thesis equations (all implemented below as functions and cross-checked in the tests):

* **W2C, Eq 3.7/3.8** (photogrammetric frame, camera looking along −z, sphere centre CS,
  rotation ``M``, ``Δ = P − CS``)::

      x_p − x_o = −f r/q,  y_p − y_o = −f s/q,   q = m₃·Δ − |Δ| (f + H_v),  r = m₁·Δ,  s = m₂·Δ

  (:func:`w2c_collinearity`).
* **C2W, Eq 3.26 + 3.31**: ``P − CS ∝ Mᵀ [x_p − x_o, y_p − y_o, GF]`` with
  ``GF = −f + S (f + H_v)`` and ``S`` the root of Eq 3.29 chosen in Eq 3.30 (``L_p ∝ S``).
  Eq 3.30 is evaluated in its rationalised, algebraically identical form
  ``S = (f² + ρ²) / (f (f + H_v) + √(f² R² − ((f + H_v)² − R²) ρ²))``, which removes the removable
  singularity of the printed form at ``(f + H_v)² = R²`` — exactly the square-root-free case of
  Eq 3.46 (:func:`c2w_gf`, :func:`c2w_collinearity`).
* **Generalised angular W2C, Eq 3.36–3.39**: with ``a1 = f S0`` and ``a2 = (f + H_v)/R``,
  ``r = a1 sin φ / (a2 + cos φ)``, ``x = a1 X_s/(a2 + Z_s)`` (:func:`angular_w2c`).
* **Generalised angular C2W, Eq 3.40–3.45**: ``C1 = −a2/a1²``, ``C2 = (1 − a2²)/a1²``,
  ``C3 = 1/a1²``, ``cos φ = (C1 r² + √(C2 r² + 1)) / (C3 r² + 1)``; the sphere point by Eq 3.43 or,
  without the second square root, Eq 3.45 ``X_s = R x̄ (a2 + Z_s/R)/a1`` (:func:`angular_c2w`).
* **Square-root-free C2W, Eq 3.46/3.47** (:func:`sqrt_free_c2w`). Verdict on the sign (brief §2.4
  item 11, erratum E7), by derivation and tested: ``C2 = 0 ⇔ a2 = ±1``. With ``a2 = +1``
  (``f + H_v = +R``) the model is exactly stereographic, ``r = a1 tan(φ/2)``, and Eq 3.47 as
  printed is exact (``Z_s = R (C1 r² + 1)/(C3 r² + 1) = R (a1² − r²)/(a1² + r²)``) for every
  ``φ < π`` — it is *not* limited to a 180° field of view. Eq 3.46's ``cos(α/2) = R_s`` has the
  wrong sign: the thesis's own ``f`` and ``H_v`` (Eq 3.32, 3.34) give
  ``f + H_v = −R_s / cos(α/2)``, so ``f + H_v = R_s`` means ``cos(α/2) = −1``, ``α = 2π``. With
  ``a2 = −1`` the printed ``+1`` picks the spurious root ``Z_s ≡ R`` of Eq 3.40; the other root,
  ``Z_s = R (C1 r² − 1)/(C3 r² + 1)``, inverts that branch, whose image is point-reflected
  (``x̄ X_s < 0``: the virtual centre sits on the front pole) — the same camera as ``a2 = +1`` seen
  through the antipodal sphere point, so only ``a2 = +1`` is a physical camera.
* **Physical limits, Eq 3.32–3.35** (:func:`physical_limits`).

The model (camera frame of CONVENTIONS.md: x right, y down, z forward, image axes along X, Y —
the thesis frame rotated by π about X, so Eq 3.8 becomes ``x − x_o = f X / (Z + (f + H_v)|P|)``)::

    m = (X, Y) / (Z + a2 |P|)                                unified plane (Eq 3.39 with a1 = 1)
    ρ² = |m|²,  K = A1 ρ² + A2 ρ⁴ + A3 ρ⁶                       Brown APs (Eq 2.11/2.12)
    m_d = m (1 + K) + (2 B2 m_x m_y + B1 (ρ² + 2 m_x²),  2 B1 m_x m_y + B2 (ρ² + 2 m_y²))
    pixel = (x_o + a1 m_d,x,  y_o + a1 m_d,y)

Parameters (9, the thesis's "extended omni (9 parameters)", Table 7.3): ``a1`` (px, = f·S0),
``a2`` (= (f + H_v)/R = H_v2/R, Eq 3.23/3.37; f and H_v separately are not identifiable, §3.4.1),
``xo, yo`` (px), ``A1, A2, A3, B1, B2`` on the unified plane (the thesis's image-unit APs are
``A_k / a1^{2k}``, ``B_k / a1``). With all APs zero the model *is* Mei's unified model
(``γ = a1, ξ = a2``); with ``A3 = 0`` it equals ``cv2.omnidir`` with ``D = (A1, A2, B2, B1)``.

Valid domain: ``a2 + cos φ > 0`` and ``1 + a2 cos φ > 0`` (the one-to-one part of
``r(φ)``: for ``a2 > 1`` up to ``φ_max = arccos(−1/a2)``, i.e. fields of view beyond 180°), the
radial AP map monotonic (``ρ² <`` first positive root of ``1 + 3A1 s + 5A2 s² + 7A3 s³``) and
``det ∂pixel/∂m > 0``, and the pixel inside the field disc (one image diagonal about the image
centre, ``base.py``). Back projection: safeguarded Newton for the APs (``_plane_ap``), then the
closed-form C2W (Eq 3.42 + 3.45). Bounds: ``a1 ≥ 1e-6``, ``−0.99 ≤ a2 ≤ 20``.
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np

from ._plane_ap import PlaneAPModel, brown_ap, radial_s_limit  # noqa: F401 (re-exported)
from .base import Param
from .registry import register


# ------------------------------------------------------------------------------------------------
# thesis equations as functions
# ------------------------------------------------------------------------------------------------
def w2c_collinearity(P, M, CS, f, Hv, xo=0.0, yo=0.0, R=1.0):
    """Eq 3.7/3.8: object points ``P (N, 3)`` → image ``(x_p, y_p)`` (photogrammetric frame).
    Eq 3.8 is printed for the unit sphere of Eq 3.5; a sphere of radius ``R`` (Eq 3.1) divides
    ``f + H_v`` by ``R`` (Eq 3.37)."""
    D = np.asarray(P, dtype=np.float64) - np.asarray(CS, dtype=np.float64)
    M = np.asarray(M, dtype=np.float64)
    r = D @ M[0]
    s = D @ M[1]
    q = D @ M[2] - np.linalg.norm(D, axis=-1) * (f + Hv) / R
    return np.stack([xo - f * r / q, yo - f * s / q], -1)


def c2w_scale(dx, dy, f, Hv, R=1.0):
    """Eq 3.30 (rationalised): the internal scale ``S`` for image offsets ``(dx, dy)``; NaN where
    the discriminant is negative."""
    a = f + Hv
    rho2 = np.asarray(dx, dtype=np.float64) ** 2 + np.asarray(dy, dtype=np.float64) ** 2
    disc = f * f * R * R - (a * a - R * R) * rho2
    with np.errstate(invalid="ignore"):
        return (f * f + rho2) / (f * a + np.sqrt(np.where(disc >= 0, disc, np.nan)))


def c2w_gf(dx, dy, f, Hv, R=1.0):
    """Eq 3.31: ``GF = −f + S (f + H_v)`` (the generalised focal distance)."""
    return -f + c2w_scale(dx, dy, f, Hv, R) * (f + Hv)


def c2w_collinearity(xp, yp, M, CS, f, Hv, Zp, xo=0.0, yo=0.0, R=1.0):
    """Eq 3.26: the object point of image point ``(xp, yp)`` on the plane ``Z = Zp``."""
    dx = np.asarray(xp, dtype=np.float64) - xo
    dy = np.asarray(yp, dtype=np.float64) - yo
    gf = c2w_gf(dx, dy, f, Hv, R)
    M = np.asarray(M, dtype=np.float64)
    num_x = M[0, 0] * dx + M[1, 0] * dy + M[2, 0] * gf
    num_y = M[0, 1] * dx + M[1, 1] * dy + M[2, 1] * gf
    den = M[0, 2] * dx + M[1, 2] * dy + M[2, 2] * gf
    dz = Zp - CS[2]
    return np.stack([CS[0] + dz * num_x / den, CS[1] + dz * num_y / den,
                     np.broadcast_to(np.asarray(Zp, dtype=np.float64), np.shape(dx))], -1)


def c2w_direction(xp, yp, f, Hv, xo=0.0, yo=0.0, R=1.0):
    """Eq 3.25 with ``M = I``: the (unnormalised) direction ``[dx, dy, GF]`` in the thesis frame."""
    dx = np.asarray(xp, dtype=np.float64) - xo
    dy = np.asarray(yp, dtype=np.float64) - yo
    return np.stack([dx, dy, c2w_gf(dx, dy, f, Hv, R)], -1)


def angular_w2c(Ps, a1, a2):
    """Eq 3.39: sphere points ``(X_s, Y_s, Z_s)`` (unit, ``Z_s = cos φ`` towards the scene) →
    image coordinates relative to the principal point, ``a1 (X_s, Y_s)/(a2 + Z_s)``."""
    Ps = np.asarray(Ps, dtype=np.float64)
    Ps = Ps / np.linalg.norm(Ps, axis=-1, keepdims=True)
    return a1 * Ps[..., :2] / (a2 + Ps[..., 2:3])


def angular_radius(phi, a1, a2):
    """Eq 3.38 without ``V_res``: ``r = a1 sin φ / (a2 + cos φ)``."""
    return a1 * np.sin(phi) / (a2 + np.cos(phi))


def c2w_coefficients(a1, a2):
    """Eq 3.42: ``(C1, C2, C3)``."""
    return -a2 / a1 ** 2, (1.0 - a2 * a2) / a1 ** 2, 1.0 / a1 ** 2


def angular_c2w(x, y, a1, a2, R=1.0, form="3.45"):
    """Eq 3.42 + 3.43 (``form="3.43"``, second square root) or + 3.45 (``form="3.45"``, the
    λ form): image offsets → sphere point of radius ``R`` (towards the scene ``Z_s > 0`` for
    ``φ < 90°``). NaN where ``C2 r² + 1 < 0`` (beyond ``r_max = a1/√(a2² − 1)``)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    C1, C2, C3 = c2w_coefficients(a1, a2)
    r2 = x * x + y * y
    disc = C2 * r2 + 1.0
    with np.errstate(invalid="ignore"):
        cphi = (C1 * r2 + np.sqrt(np.where(disc >= 0, disc, np.nan))) / (C3 * r2 + 1.0)
    Zs = R * cphi
    if form == "3.43":
        r = np.sqrt(r2)
        with np.errstate(invalid="ignore", divide="ignore"):
            k = np.where(r > 0, np.sqrt(np.maximum(R * R - Zs * Zs, 0.0)) / r, R * (a2 + 1.0) / a1)
        return np.stack([x * k, y * k, Zs], -1)
    lam = (a2 + Zs / R) / a1
    return np.stack([R * x * lam, R * y * lam, Zs], -1)


def sqrt_free_c2w(x, y, a1, R=1.0, branch=1):
    """Eq 3.47, the square-root-free C2W for ``C2 = 0`` (``a2 = branch = ±1``)::

        Z_s = R (C1 r² + branch) / (C3 r² + 1),   X_s = R x̄ (a2 + Z_s/R) / a1,   Y_s likewise

    With ``branch = +1`` this is Eq 3.47 as printed (stereographic, exact for ``φ < π``); with
    ``branch = −1`` the printed ``+1`` would give the spurious root ``Z_s ≡ R`` and the sign is
    corrected to ``−1`` (see the module docstring). Returns points on the sphere of radius ``R``.
    Operations: 2 multiplications for ``r²``, one division, no square root."""
    if branch not in (1, -1):
        raise ValueError("branch must be +1 or -1 (a2 = ±1)")
    a2 = float(branch)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    C1, _, C3 = c2w_coefficients(a1, a2)
    r2 = x * x + y * y
    Zs = R * (C1 * r2 + branch) / (C3 * r2 + 1.0)
    lam = (a2 + Zs / R) / a1
    return np.stack([R * x * lam, R * y * lam, Zs], -1)


def physical_limits(alpha, Rs=1.0):
    """Eq 3.32–3.35 for opening angle ``alpha`` (rad): ``H_v``, the virtual plane half size ``W``,
    ``f_max`` and the resulting ``a2 = (f_max + H_v)/R_s`` (``= −1/cos(α/2)``)."""
    Hv = Rs * np.cos(np.pi - alpha / 2)
    W = Rs * np.sin(alpha / 2)
    fmax = -Rs * np.sin(alpha / 2) * np.tan(alpha / 2)
    return {"Hv": Hv, "W": W, "f_max": fmax, "a2": (fmax + Hv) / Rs}


# ------------------------------------------------------------------------------------------------
# the model
# ------------------------------------------------------------------------------------------------
@register("extended-omni")
class ExtendedOmni(PlaneAPModel):
    """Extended omnidirectional model (001 ch. 3) with Brown APs; see the module docstring."""

    # a2 starts at the unit sphere (rays beyond 90°), where the near-axis focal is a1 / (1 + a2)
    params_spec = ((Param("a1", "focal", "px", scale=2.0), Param("a2", "mirror", "1", start=1.0),
                    Param("xo", "centre_x", "px"), Param("yo", "centre_y", "px"))
                   + tuple(Param(n, "distortion", "1") for n in ("A1", "A2", "A3", "B1", "B2")))
    example: ClassVar[dict] = {
        # a 1280×960 fisheye, ~250° along the diagonal
        "params": [500.0, 1.1, 641.3, 478.6, -0.02, 0.002, -1e-4, 2e-4, -1.5e-4],
        "image_size": [1280, 960],
    }

    def bounds(self):
        lo = np.full(9, -np.inf)
        hi = np.full(9, np.inf)
        lo[0] = 1e-6
        lo[1], hi[1] = -0.99, 20.0
        return lo, hi

    def _params_changed(self) -> None:
        self._slim = None

    @property
    def s_limit(self) -> float:
        """``ρ²`` limit of the radial AP map on the unified plane."""
        if getattr(self, "_slim", None) is None:
            A1, A2, A3 = self.params[4:7]
            self._slim = radial_s_limit(A1, A2, A3)
        return self._slim

    # unified plane
    def _plane(self, P, want_jac):
        a2 = self.params[1]
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        n = np.sqrt(X * X + Y * Y + Z * Z)
        D = Z + a2 * n
        ok = (D > 0) & (n + a2 * Z > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            iD = np.where(ok, 1.0 / D, np.nan)
        m = np.stack([X * iD, Y * iD], -1)
        if not want_jac:
            return m, None, ok
        with np.errstate(divide="ignore", invalid="ignore"):
            dD = np.stack([a2 * X / n, a2 * Y / n, 1.0 + a2 * Z / n], -1)     # ∂D/∂P
        J = -m[:, :, None] * (dD * iD[:, None])[:, None, :]
        J[:, 0, 0] += iD
        J[:, 1, 1] += iD
        return m, J, ok

    def _plane_param_jac(self, P):
        a2 = self.params[1]
        n = np.linalg.norm(P, axis=-1)
        D = P[:, 2] + a2 * n
        Jt = np.zeros((len(P), 2, 9))
        Jt[:, 0, 1] = -P[:, 0] * n / D ** 2
        Jt[:, 1, 1] = -P[:, 1] * n / D ** 2
        return Jt

    def _lift(self, m):
        a2 = self.params[1]
        d = angular_c2w(m[:, 0], m[:, 1], 1.0, a2)
        cphi = d[:, 2]
        bad = ~((a2 + cphi > 0) & (1 + a2 * cphi > 0))
        d[bad] = np.nan
        return d

    # Brown APs + scale/centre
    def _g_valid(self, m):
        s = m[:, 0] ** 2 + m[:, 1] ** 2
        a2 = self.params[1]
        ok = s < self.s_limit
        if a2 > 1:
            ok &= s <= 1.0 / (a2 * a2 - 1.0)
        return ok & np.all(np.isfinite(m), -1)

    def _g_init(self, pix):
        a1, _, xo, yo = self.params[:4]
        return np.stack([(pix[:, 0] - xo) / a1, (pix[:, 1] - yo) / a1], -1)

    def _g(self, m, want_jac):
        a1, _, xo, yo, A1, A2, A3, B1, B2 = self.params
        md, J, Jp = brown_ap(m, A1, A2, A3, B1, B2, True)
        pix = np.stack([xo + a1 * md[:, 0], yo + a1 * md[:, 1]], -1)
        Jt = None
        if want_jac:
            Jt = np.zeros((len(m), 2, 9))
            Jt[:, :, 0] = md
            Jt[:, 0, 2] = 1.0
            Jt[:, 1, 3] = 1.0
            Jt[:, :, 4:] = a1 * Jp
        return pix, a1 * J, Jt

    @classmethod
    def from_physical(cls, f, Hv, image_size, xo, yo, Rs=1.0, S0=1.0, aps=(0, 0, 0, 0, 0)):
        """From the thesis's physical parameters (Eq 3.36/3.37): ``a1 = f S0``,
        ``a2 = (f + H_v)/R_s``. Use :func:`physical_limits` for values from an opening angle."""
        return cls([f * S0, (f + Hv) / Rs, xo, yo, *aps], image_size)

    # runtime helpers
    def c2w_coefficients(self):
        """``(C1, C2, C3)`` of Eq 3.42 in pixel units (``a1`` in px)."""
        return c2w_coefficients(self.params[0], self.params[1])

    def to_mei(self) -> dict:
        """The equivalent ``cv2.omnidir`` parameters (exact when ``A3 = 0``)."""
        a1, a2, xo, yo, A1, A2, A3, B1, B2 = (float(v) for v in self.params)
        return {"K": [[a1, 0.0, xo], [0.0, a1, yo], [0.0, 0.0, 1.0]], "xi": a2,
                "D": [A1, A2, B2, B1], "exact": A3 == 0.0}
