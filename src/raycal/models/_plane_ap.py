"""Shared machinery for central models of the form ``pixel = g(m(P); θ)``: a closed-form map of
the camera-frame point onto a plane (``m = (X/Z, Y/Z)`` for a pinhole, the unified plane for the
extended omnidirectional model) followed by a distortion / additional-parameter map ``g`` into
pixels that has no closed-form inverse.

Back projection solves ``g(m) = pixel`` by a safeguarded Newton iteration
(:func:`newton_invert`): start from the inverse of the linear part of ``g``; each step solves the
2×2 system and is halved (backtracking, at most 30 times) until it stays inside the model's valid
plane region and reduces the residual; stop at residual ≤ 1e-11 px. A solution is accepted only if
the residual is ≤ 1e-10 px, it lies inside the valid region and ``det ∂g/∂m > 0`` there (locally
orientation-preserving, i.e. on the monotonic side of any fold). Anything else is NaN — never a
silently wrong ray at the image border. Projection applies the same validity test (the valid
region and ``det ∂g/∂m > 0``), so every pixel that back-projects also projects back; the field
disc of ``base.py`` applies on top, in ``CentralModel.project`` / ``backproject``.
"""
from __future__ import annotations

import numpy as np

from .base import CentralModel, Param

ACCEPT_PX = 1e-10
STOP_PX = 1e-11


def newton_invert(g, valid, target, m0, max_iter: int = 60):
    """Solve ``g(m) = target`` for ``m`` (both ``(N, 2)``).

    ``g(m) -> (value (N, 2), J (N, 2, 2))``; ``valid(m) -> bool (N,)``. Returns ``m`` with NaN
    rows where the safeguarded iteration failed or the solution is not acceptable."""
    m = np.array(m0, dtype=np.float64, copy=True)
    n = len(m)
    active = np.all(np.isfinite(m), -1) & np.all(np.isfinite(target), -1)
    if n and active.any():
        # pull starting points that fall outside the valid region towards the centre
        inside = np.zeros(n, bool)
        inside[active] = valid(m[active])
        for _ in range(40):
            out = active & ~inside
            if not out.any():
                break
            m[out] *= 0.8
            inside[out] = valid(m[out])
        active &= inside
    res = np.full(n, np.inf)
    Jcur = np.full((n, 2, 2), np.nan)
    vcur = np.full((n, 2), np.nan)
    if active.any():
        vcur[active], Jcur[active] = g(m[active])
        res[active] = np.linalg.norm(vcur[active] - target[active], axis=-1)
    work = active & (res > STOP_PX)
    for _ in range(max_iter):
        if not work.any():
            break
        idx = np.nonzero(work)[0]
        J = Jcur[idx]
        r = vcur[idx] - target[idx]
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.stack([(-J[:, 1, 1] * r[:, 0] + J[:, 0, 1] * r[:, 1]) / det,
                             (J[:, 1, 0] * r[:, 0] - J[:, 0, 0] * r[:, 1]) / det], -1)
        pending = np.isfinite(step).all(-1)
        t = np.ones(len(idx))
        accepted = np.zeros(len(idx), bool)
        for _ in range(30):
            if not pending.any():
                break
            k = np.nonzero(pending)[0]
            cand = m[idx[k]] + t[k, None] * step[k]
            ok = valid(cand)
            cres = np.full(len(k), np.inf)
            if ok.any():
                v2, J2 = g(cand[ok])
                cres[ok] = np.linalg.norm(v2 - target[idx[k[ok]]], axis=-1)
                acc_ok = cres[ok] < res[idx[k[ok]]]
                sel = idx[k[ok][acc_ok]]
                vcur[sel] = v2[acc_ok]
                Jcur[sel] = J2[acc_ok]
            acc = ok & (cres < res[idx[k]])
            m[idx[k[acc]]] = cand[acc]
            res[idx[k[acc]]] = cres[acc]
            accepted[k[acc]] = True
            pending[k[acc]] = False
            t[k[~acc]] *= 0.5
        # no descent possible: stop (accepted below only if already at round-off level)
        work[idx[~accepted]] = False
        work[idx[accepted & (res[idx] <= STOP_PX)]] = False
    ok = active & (res <= ACCEPT_PX)
    if ok.any():
        _, J = g(m[ok])
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        sub = (det > 0) & valid(m[ok])
        ok[np.nonzero(ok)[0][~sub]] = False
    m[~ok] = np.nan
    return m


def first_positive_root(asc) -> float:
    """Smallest positive real root of the polynomial with ascending coefficients ``asc``
    (``inf`` when there is none)."""
    c = np.trim_zeros(np.asarray(asc, dtype=np.float64), "b")
    if c.size <= 1:
        return np.inf
    r = np.roots(c[::-1])
    r = r[np.abs(r.imag) <= 1e-9 * np.maximum(1.0, np.abs(r))].real
    r = r[r > 0]
    return float(r.min()) if r.size else np.inf


def radial_s_limit(A1, A2, A3) -> float:
    """First positive root ``s = ρ²`` of ``d(ρ(1 + K))/dρ = 1 + 3A1 s + 5A2 s² + 7A3 s³``."""
    return first_positive_root([1.0, 3 * A1, 5 * A2, 7 * A3])


def brown_ap(m, A1, A2, A3, B1, B2, want_jac=False):
    """Brown radial + tangential APs (001 Eq 2.11–2.13, tangential in the thesis's B1/B2 order)
    on plane coordinates ``m (N, 2)``: ``m_d``, ``∂m_d/∂m (N, 2, 2)``, ``∂m_d/∂(A1, A2, A3, B1, B2)``."""
    x, y = m[:, 0], m[:, 1]
    s = x * x + y * y
    K = s * (A1 + s * (A2 + s * A3))
    md = np.stack([x * (1 + K) + 2 * B2 * x * y + B1 * (s + 2 * x * x),
                   y * (1 + K) + 2 * B1 * x * y + B2 * (s + 2 * y * y)], -1)
    if not want_jac:
        return md, None, None
    Kp = A1 + s * (2 * A2 + 3 * A3 * s)
    J = np.empty((len(m), 2, 2))
    J[:, 0, 0] = 1 + K + 2 * x * x * Kp + 2 * B2 * y + 6 * B1 * x
    J[:, 0, 1] = 2 * x * y * Kp + 2 * B2 * x + 2 * B1 * y
    J[:, 1, 0] = 2 * x * y * Kp + 2 * B1 * y + 2 * B2 * x
    J[:, 1, 1] = 1 + K + 2 * y * y * Kp + 2 * B1 * x + 6 * B2 * y
    Jp = np.empty((len(m), 2, 5))
    Jp[:, 0, 0], Jp[:, 1, 0] = x * s, y * s
    Jp[:, 0, 1], Jp[:, 1, 1] = x * s * s, y * s * s
    Jp[:, 0, 2], Jp[:, 1, 2] = x * s ** 3, y * s ** 3
    Jp[:, 0, 3], Jp[:, 1, 3] = s + 2 * x * x, 2 * x * y
    Jp[:, 0, 4], Jp[:, 1, 4] = 2 * x * y, s + 2 * y * y
    return md, J, Jp


class PlaneAPModel(CentralModel):
    """Base of ``pixel = g(m(P); θ)`` models. Subclasses implement

    * ``_plane(P, want_jac) -> (m (N, 2), J_m_P (N, 2, 3) | None, ok (N,))``
    * optionally ``_plane_param_jac(P) -> (N, 2, P)`` when the plane map has parameters
    * ``_lift(m) -> directions (N, 3)`` (NaN where invalid)
    * ``_g(m, want_jac) -> (pixels (N, 2), J_g_m (N, 2, 2), J_g_θ (N, 2, P) | None)``
    * ``_g_valid(m) -> bool (N,)`` — the plane region where ``g`` is defined
    * ``_g_init(pixels) -> m0`` — the inverse of the linear part of ``g``
    """

    def _plane(self, P, want_jac):
        raise NotImplementedError

    def _lift(self, m):
        raise NotImplementedError

    def _plane_param_jac(self, P):
        return None

    def _g(self, m, want_jac):
        raise NotImplementedError

    def _g_valid(self, m):
        return np.all(np.isfinite(m), -1)

    def _g_init(self, pix):
        raise NotImplementedError

    def _project(self, P, want_jac):
        m, Jm, ok = self._plane(P, want_jac)
        ok = ok & np.all(np.isfinite(m), -1)
        ok[ok] &= self._g_valid(m[ok])
        n = len(P)
        uv = np.full((n, 2), np.nan)
        if not want_jac:
            if ok.any():
                pix, Jg, _ = self._g(m[ok], True)
                det = Jg[:, 0, 0] * Jg[:, 1, 1] - Jg[:, 0, 1] * Jg[:, 1, 0]
                pix[~(det > 0)] = np.nan
                uv[ok] = pix
            return uv, None, None
        JP = np.full((n, 2, 3), np.nan)
        Jt = np.full((n, 2, self.n_params), np.nan)
        if ok.any():
            pix, Jg, Jgt = self._g(m[ok], True)
            det = Jg[:, 0, 0] * Jg[:, 1, 1] - Jg[:, 0, 1] * Jg[:, 1, 0]
            good = det > 0
            pix[~good] = np.nan
            uv[ok] = pix
            jp = Jg @ Jm[ok]
            jp[~good] = np.nan
            Jgt = Jgt.copy()
            Jmt = self._plane_param_jac(P[ok])
            if Jmt is not None:
                Jgt += Jg @ Jmt
            Jgt[~good] = np.nan
            JP[ok] = jp
            Jt[ok] = Jgt
        return uv, JP, Jt

    def undistort_plane(self, pixels) -> np.ndarray:
        """Pixels → plane coordinates ``m`` (safeguarded Newton), NaN where not invertible."""
        q = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)

        def g(m):
            v, J, _ = self._g(m, True)
            return v, J

        return newton_invert(g, self._g_valid, q, self._g_init(q))

    def _unproject(self, uv):
        m = self.undistort_plane(uv)
        d = np.full((len(uv), 3), np.nan)
        ok = np.all(np.isfinite(m), -1)
        if ok.any():
            d[ok] = self._lift(m[ok])
        return d


class PinholeAPModel(PlaneAPModel):
    """Pinhole plane ``m = (X/Z, Y/Z)``, valid for ``Z > 0``."""

    def _plane(self, P, want_jac):
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        ok = Z > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            iz = np.where(ok, 1.0 / Z, np.nan)
        m = np.stack([X * iz, Y * iz], -1)
        if not want_jac:
            return m, None, ok
        J = np.zeros((len(P), 2, 3))
        J[:, 0, 0] = iz
        J[:, 0, 2] = -X * iz * iz
        J[:, 1, 1] = iz
        J[:, 1, 2] = -Y * iz * iz
        return m, J, ok

    def _lift(self, m):
        return np.concatenate([m, np.ones((len(m), 1))], -1)


# ------------------------------------------------------------------------------------------------
# pinhole + additive polynomial distortion in pixels on image-normalised coordinates
# ------------------------------------------------------------------------------------------------
class PixelPolyModel(PinholeAPModel):
    """``u = (S_xy C_y X/Z + x_h, C_y Y/Z + y_h)`` (or a single ``C_y`` without ``S_xy``), then
    ``pixel = u + Δ(ξ, η)`` with ``Δ`` in pixels and ``(ξ, η)`` the undistorted pixel normalised to
    the image: ``ξ = (u_x − (W − 1)/2) / (W/2)``, ``η = (u_y − (H − 1)/2) / (H/2)``, so the image
    (pixel edges ``−0.5 … W − 0.5``) spans ``[−1, 1]²``. ``config["margin"]`` (default 0.25)
    extends the valid region to ``[−1 − margin, 1 + margin]²``, beyond which the polynomial is not
    evaluated (NaN). Subclasses give ``intrinsic_names``, ``_ap_names`` and ``_delta``."""

    intrinsic_names = ("Cy", "Sxy", "xh", "yh")
    _INTRINSIC = {"Cy": Param("Cy", "focal", "px"), "Sxy": Param("Sxy", "aspect", "1"),
                  "xh": Param("xh", "centre_x", "px"), "yh": Param("yh", "centre_y", "px")}

    @classmethod
    def _ap_names(cls, config: dict) -> tuple[str, ...]:
        """The additional parameters' names under ``config`` (ValueError if it is invalid)."""
        raise NotImplementedError

    @classmethod
    def _param_specs(cls, config):
        # the APs are pixel displacements (times the dimensionless config["scale"])
        return (tuple(cls._INTRINSIC[n] for n in cls.intrinsic_names)
                + tuple(Param(n, "distortion", "px") for n in cls._ap_names(config)))

    def bounds(self):
        n = self.n_params
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        w, h = self.image_size
        lo[0] = 1e-6
        k = 1
        if "Sxy" in self.intrinsic_names:
            lo[1], hi[1] = 0.2, 5.0
            k = 2
        lo[k], hi[k] = -w, 2 * w
        lo[k + 1], hi[k + 1] = -h, 2 * h
        return lo, hi

    def _delta(self, xi, eta, want_jac):
        """``Δ (N, 2)`` px, ``∂Δ/∂(ξ, η) (N, 2, 2)``, ``∂Δ/∂AP (N, 2, n_ap)``."""
        raise NotImplementedError

    @property
    def _norm(self):
        w, h = self.image_size
        return (w - 1) / 2.0, (h - 1) / 2.0, w / 2.0, h / 2.0

    def _intr(self):
        p = self.params
        if "Sxy" in self.intrinsic_names:
            return p[0] * p[1], p[0], p[2], p[3], 4
        return p[0], p[0], p[1], p[2], 3

    def normalised(self, u):
        """Undistorted pixels → normalised image coordinates ``(ξ, η)``."""
        x0, y0, bx, by = self._norm
        return (u[..., 0] - x0) / bx, (u[..., 1] - y0) / by

    def _g_valid(self, m):
        fx, fy, xh, yh, _ = self._intr()
        u = np.stack([fx * m[:, 0] + xh, fy * m[:, 1] + yh], -1)
        xi, eta = self.normalised(u)
        lim = 1.0 + float(self.config.get("margin", 0.25))
        return (np.abs(xi) <= lim) & (np.abs(eta) <= lim)

    def _g_init(self, pix):
        fx, fy, xh, yh, _ = self._intr()
        return np.stack([(pix[:, 0] - xh) / fx, (pix[:, 1] - yh) / fy], -1)

    def _g(self, m, want_jac):
        fx, fy, xh, yh, k0 = self._intr()
        u = np.stack([fx * m[:, 0] + xh, fy * m[:, 1] + yh], -1)
        xi, eta = self.normalised(u)
        D, Dn, Dap = self._delta(xi, eta, True)
        pix = u + D
        _, _, bx, by = self._norm
        # ∂pix/∂u = I + ∂Δ/∂(ξ,η) diag(1/bx, 1/by)
        Ju = Dn * np.array([1.0 / bx, 1.0 / by])
        Ju[:, 0, 0] += 1.0
        Ju[:, 1, 1] += 1.0
        Jm = Ju * np.array([fx, fy])
        Jt = None
        if want_jac:
            n = len(m)
            Jt = np.zeros((n, 2, self.n_params))
            # ∂u/∂intrinsics
            Ui = np.zeros((n, 2, k0))
            if k0 == 4:
                Cy, Sxy = self.params[0], self.params[1]
                Ui[:, 0, 0] = Sxy * m[:, 0]
                Ui[:, 1, 0] = m[:, 1]
                Ui[:, 0, 1] = Cy * m[:, 0]
                Ui[:, 0, 2] = 1.0
                Ui[:, 1, 3] = 1.0
            else:
                Ui[:, 0, 0] = m[:, 0]
                Ui[:, 1, 0] = m[:, 1]
                Ui[:, 0, 1] = 1.0
                Ui[:, 1, 2] = 1.0
            Jt[:, :, :k0] = Ju @ Ui
            Jt[:, :, k0:] = Dap
        return pix, Jm, Jt


def cheb_basis(x, n):
    """Chebyshev ``T_0..T_n`` and derivatives at ``x`` (recurrence), shapes ``(n+1, N)``."""
    T = np.empty((n + 1,) + np.shape(x))
    dT = np.empty_like(T)
    T[0] = 1.0
    dT[0] = 0.0
    if n >= 1:
        T[1] = x
        dT[1] = 1.0
    for k in range(1, n):
        T[k + 1] = 2 * x * T[k] - T[k - 1]
        dT[k + 1] = 2 * T[k] + 2 * x * dT[k] - dT[k - 1]
    return T, dT


def leg_basis(x, n):
    """Legendre ``L_0..L_n`` and derivatives at ``x`` (Bonnet recurrence), shapes ``(n+1, N)``."""
    L = np.empty((n + 1,) + np.shape(x))
    dL = np.empty_like(L)
    L[0] = 1.0
    dL[0] = 0.0
    if n >= 1:
        L[1] = x
        dL[1] = 1.0
    for k in range(1, n):
        L[k + 1] = ((2 * k + 1) * x * L[k] - k * L[k - 1]) / (k + 1)
        dL[k + 1] = dL[k - 1] + (2 * k + 1) * L[k]
    return L, dL


def tensor_terms_phi(terms, n_ap, Bx, dBx, By, dBy, scale=1.0):
    """Basis functions of a linear AP model ``Δ = Σ_j p_j Φ_j(ξ, η)`` from a term table
    ``terms = [(param_index, axis, i, k, sign), ...]`` meaning ``Δ_axis += sign · S · p_j ·
    Bx[i](ξ) By[k](η)``. Returns ``Φ (N, 2, n_ap)`` and ``∂Φ/∂(ξ, η) (N, 2, 2, n_ap)``."""
    n = Bx.shape[1]
    Phi = np.zeros((n, 2, n_ap))
    dPhi = np.zeros((n, 2, 2, n_ap))
    t = np.asarray(terms, dtype=np.float64)
    j, axis, i, k = (t[:, c].astype(int) for c in range(4))
    c = (t[:, 4] * scale)[:, None]
    # each (param, axis) pair occurs once in every table, so fancy assignment is exact
    Phi[:, axis, j] = (c * Bx[i] * By[k]).T
    dPhi[:, axis, 0, j] = (c * dBx[i] * By[k]).T
    dPhi[:, axis, 1, j] = (c * Bx[i] * dBy[k]).T
    return Phi, dPhi


class LinearAPModel(PixelPolyModel):
    """``Δ`` linear in the APs: subclasses give ``_phi(ξ, η) -> (Φ, ∂Φ/∂(ξ, η))``."""

    def _phi(self, xi, eta):
        raise NotImplementedError

    def _delta(self, xi, eta, want_jac):
        k0 = len(self.intrinsic_names)
        p = self.params[k0:]
        Phi, dPhi = self._phi(xi, eta)
        return Phi @ p, dPhi @ p, Phi

    def basis(self, pixels):
        """The AP basis functions ``Φ (N, 2, n_ap)`` at undistorted pixels (for fitting and
        orthogonality checks)."""
        u = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        xi, eta = self.normalised(u)
        return self._phi(xi, eta)[0]
