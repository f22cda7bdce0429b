"""OpenCV's Brown–Conrady family: ``pinhole`` (5 coefficients), ``rational`` (8),
``rational-thinprism`` (12) and ``rational-tilted`` (14), exactly ``cv2.projectPoints``.

Maths (OpenCV's order of coefficients ``k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tau_x tau_y``)::

    x = X/Z,  y = Y/Z,  s = x² + y²
    R = (1 + k1 s + k2 s² + k3 s³) / (1 + k4 s + k5 s² + k6 s³)
    x'' = x R + 2 p1 x y + p2 (s + 2x²) + s1 s + s2 s²
    y'' = y R + p1 (s + 2y²) + 2 p2 x y + s3 s + s4 s²
    [x''', y''', 1] ∝ T(tau_x, tau_y) [x'', y'', 1]          (OpenCV's tilted sensor)
    u = fx x''' + cx,  v = fy y''' + cy

``T = P_z(R_xy) R_xy`` with ``R_xy = R_y(tau_y) R_x(tau_x)`` as in OpenCV's
``computeTiltProjectionMatrix``.

Valid domain: ``Z > 0`` and ``r = √s < r_max``, the first radius where the radial map
``r ↦ r R(r²)`` stops increasing (or the denominator vanishes); ``r_max`` is computed once per
parameter set from the roots of ``d(rR)/dr`` (a polynomial in ``s``) and cached. Strong tangential
or thin-prism terms can fold the 2-D map just inside ``r_max``; points where the distortion's
Jacobian determinant is ``≤ 0`` are therefore also outside the domain (each pixel then has one
preimage, the one back projection finds). The tilt needs ``T₃·[x'', y'', 1] > 0``. And the domain
ends at the field disc (one image diagonal about the image centre, ``base.py``): a radial map
that never stops increasing (``r_max = inf``, as for the pinhole of OpenCV's sample images) would
otherwise send a point 84° off axis to 1e9 px. Outside: NaN.

Back projection inverts K and the tilt in closed form, then solves ``distort(x, y) = (x'', y'')``
by a safeguarded 2-D Newton iteration: it starts at the exact (1-D, bracketed) inverse of the
radial part, backtracks each step until the residual decreases without leaving ``r < r_max`` or
crossing a fold (``det J ≤ 0``) of the tangential/prism terms, and accepts the
solution only if the residual is at round-off level and the distortion Jacobian there is
orientation-preserving (locally monotonic). Everything else is NaN — unlike ``cv2.undistortPoints``,
which runs a fixed number of fixed-point iterations and silently returns wrong rays near the border
of strongly distorted images.

Parameters are clamped to ``fx, fy ≥ 1e-6`` and ``|tau| ≤ 1.5`` rad by ``with_params``.

Projection and back projection without Jacobians run in the compiled kernels of
``cpp/include/raycal/central_models.hpp`` (``raycal.core._models``, via :mod:`._native`) when
they are built; this NumPy code is the reference implementation, used for every Jacobian and
when the kernels are absent or disabled (``RAYCAL_NATIVE=0``); the two agree to round-off with
the same NaN pattern (``tests/test_native_models.py``).
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np
from numpy.polynomial import polynomial as npoly

from . import _native
from ._roots import bracketed_newton
from .base import FOCAL_CENTRE, CentralModel, Param
from .registry import register

DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
              "s1", "s2", "s3", "s4", "tau_x", "tau_y")
#: the coefficients on the normalised plane are dimensionless; the tilt angles are radians
DIST_PARAMS = tuple(Param(n, "tilt", "rad") if n.startswith("tau") else Param(n, "distortion", "1")
                    for n in DIST_NAMES)
MIN_FOCAL = 1e-6


# --------------------------------------------------------------------------------------------
# shared helpers (also used by mei.py)
# --------------------------------------------------------------------------------------------
def smallest_positive_root(coeffs_ascending) -> float:
    """Smallest positive real root of a polynomial (ascending coefficients); ``inf`` if none."""
    c = np.trim_zeros(np.asarray(coeffs_ascending, dtype=np.float64), "b")
    if c.size <= 1:
        return np.inf
    roots = npoly.polyroots(c)
    real = roots[np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))].real
    real = real[real > 0]
    return float(real.min()) if real.size else np.inf


def radial_limit_s(k) -> float:
    """Limit ``s_max = r_max²`` of the rational radial map ``r ↦ r N(s)/M(s)``, ``s = r²``.

    ``k = (k1, k2, k3, k4, k5, k6)``. ``d(rN/M)/dr = [N M + 2s (N' M − N M')] / M²``; the limit is
    the smallest positive root of the numerator or of ``M``."""
    k1, k2, k3, k4, k5, k6 = (float(v) for v in k)
    N = np.array([1.0, k1, k2, k3])
    M = np.array([1.0, k4, k5, k6])
    num = npoly.polyadd(npoly.polymul(N, M),
                        2.0 * npoly.polymulx(npoly.polysub(npoly.polymul(npoly.polyder(N), M),
                                                           npoly.polymul(N, npoly.polyder(M)))))
    return min(smallest_positive_root(num), smallest_positive_root(M))


def distort_brown(x, y, d, want_param_jac=False):
    """Radial (rational), tangential and thin-prism distortion of normalised ``(x, y)``.

    ``d``: the first 12 OpenCV coefficients ``k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4``.
    Returns ``xd, yd, J (n, 2, 2)`` w.r.t. ``(x, y)`` and, if asked, ``Jd (n, 2, 12)``."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = (float(v) for v in d[:12])
    s = x * x + y * y
    xy = x * y
    N = 1.0 + s * (k1 + s * (k2 + s * k3))
    Ns = k1 + s * (2.0 * k2 + 3.0 * k3 * s)
    if k4 == 0.0 and k5 == 0.0 and k6 == 0.0:      # polynomial radial part: M = 1
        M, R, Rs = 1.0, N, Ns
    else:
        M = 1.0 + s * (k4 + s * (k5 + s * k6))
        R = N / M
        Ms = k4 + s * (2.0 * k5 + 3.0 * k6 * s)
        Rs = (Ns * M - N * Ms) / (M * M)
    xd = x * R + 2.0 * p1 * xy + p2 * (s + 2.0 * x * x)
    yd = y * R + p1 * (s + 2.0 * y * y) + 2.0 * p2 * xy
    J = np.empty(x.shape + (2, 2))
    Rs2xy = 2.0 * xy * Rs
    tang = 2.0 * p1 * x + 2.0 * p2 * y
    J[..., 0, 0] = R + 2.0 * x * x * Rs + 2.0 * p1 * y + 6.0 * p2 * x
    J[..., 0, 1] = Rs2xy + tang
    J[..., 1, 0] = Rs2xy + tang
    J[..., 1, 1] = R + 2.0 * y * y * Rs + 6.0 * p1 * y + 2.0 * p2 * x
    if s1 != 0.0 or s2 != 0.0 or s3 != 0.0 or s4 != 0.0:     # thin prism
        xd = xd + s * (s1 + s2 * s)
        yd = yd + s * (s3 + s4 * s)
        px = 2.0 * (s1 + 2.0 * s2 * s)
        py = 2.0 * (s3 + 2.0 * s4 * s)
        J[..., 0, 0] += x * px
        J[..., 0, 1] += y * px
        J[..., 1, 0] += x * py
        J[..., 1, 1] += y * py
    if not want_param_jac:
        return xd, yd, J, None
    Jd = np.zeros(x.shape + (2, 12))
    s2_, s3_ = s * s, s * s * s
    dR = {0: s / M, 1: s2_ / M, 4: s3_ / M,
          5: -R * s / M, 6: -R * s2_ / M, 7: -R * s3_ / M}
    for j, v in dR.items():
        Jd[..., 0, j] = x * v
        Jd[..., 1, j] = y * v
    Jd[..., 0, 2] = 2.0 * xy
    Jd[..., 1, 2] = s + 2.0 * y * y
    Jd[..., 0, 3] = s + 2.0 * x * x
    Jd[..., 1, 3] = 2.0 * xy
    Jd[..., 0, 8] = s
    Jd[..., 0, 9] = s2_
    Jd[..., 1, 10] = s
    Jd[..., 1, 11] = s2_
    return xd, yd, J, Jd


def radial_inverse(rd, k, s_max, iters=100):
    """Radius ``r ∈ [0, r_max)`` with ``r N(r²)/M(r²) = rd`` (rational radial map, ``k`` =
    ``k1 k2 k3 k4 k5 k6``) by bracketed Newton (bisection when a step leaves the bracket);
    NaN where ``rd`` is beyond the image of the monotonic interval."""
    k1, k2, k3, k4, k5, k6 = (float(v) for v in k)

    def fd(r):
        s = r * r
        N = 1.0 + s * (k1 + s * (k2 + s * k3))
        M = 1.0 + s * (k4 + s * (k5 + s * k6))
        Ns = k1 + s * (2.0 * k2 + 3.0 * k3 * s)
        Ms = k4 + s * (2.0 * k5 + 3.0 * k6 * s)
        return r * N / M, N / M + 2.0 * s * (Ns * M - N * Ms) / (M * M)

    rd = np.asarray(rd, dtype=np.float64)
    if np.isfinite(s_max):
        r_hi = np.sqrt(s_max)
    else:                                   # monotonic everywhere: grow a bracket
        r_hi = 1.0
        top = float(np.nanmax(rd)) if rd.size else 0.0
        for _ in range(60):
            if fd(np.array(r_hi))[0] >= top:
                break
            r_hi *= 2.0
    f_hi = fd(np.array(r_hi))[0]
    ok = np.isfinite(rd) & (rd >= 0) & (rd < f_hi)
    r = bracketed_newton(fd, rd, np.where(ok, np.minimum(rd, 0.5 * r_hi), 0.0), ok, r_hi,
                         iters, 1e-15)
    return np.where(ok, r, np.nan)


def newton_undistort(target, distort, s_max, max_iter=50, radial=None):
    """Solve ``distort(p) = target`` for normalised points ``p`` with ``|p|² < s_max``.

    ``distort(p (k, 2)) -> (f (k, 2), J (k, 2, 2))``. Safeguarded Newton: start at the exact
    inverse of the radial part (``radial`` = its ``k1..k6``; else at the target), pulled inside
    the monotonic disc; cap the step length; backtrack (halving up to 12 times) until the residual
    decreases, the iterate stays inside ``s_max`` and on the orientation-preserving sheet
    (``det J > 0``, never crossing a fold of the tangential terms); a row stops when its
    residual is at round-off level or no decrease is possible. A solution is accepted only if its
    residual is ``≤ 1e-13 (1 + |target|)`` and ``det J > 0`` there (locally monotonic); otherwise
    the row is NaN. Rows are compacted as they finish, so the cost follows the hard rows."""
    t = np.asarray(target, dtype=np.float64)
    out = np.full((len(t), 2), np.nan)
    idx = np.flatnonzero(np.all(np.isfinite(t), axis=-1))
    if idx.size == 0:
        return out
    T = t[idx]
    Pc = T.copy()
    if radial is not None:                  # start: invert the radial part exactly
        rd = np.hypot(T[:, 0], T[:, 1])
        r0 = radial_inverse(rd, radial, s_max)
        sc = np.where(np.isfinite(r0) & (rd > 0), r0 / np.where(rd > 0, rd, 1.0), 1.0)
        Pc *= sc[:, None]
    if np.isfinite(s_max):
        r2 = np.sum(Pc * Pc, -1)
        lim = 0.9 * s_max
        big = r2 > lim
        Pc[big] *= np.sqrt(lim / r2[big])[:, None]
    F, J = distort(Pc)
    R = T - F
    NR = np.hypot(R[:, 0], R[:, 1])
    S = 1.0 + np.hypot(T[:, 0], T[:, 1])

    def finish(sel):
        det = J[sel, 0, 0] * J[sel, 1, 1] - J[sel, 0, 1] * J[sel, 1, 0]
        p = Pc[sel]
        ok = (NR[sel] <= 1e-13 * S[sel]) & (det > 0) & (np.sum(p * p, -1) < s_max)
        out[idx[sel][ok]] = p[ok]

    live = np.ones(idx.size, bool)          # rows still iterating (finished rows are compacted
    for it in range(max_iter + 1):          # away once they are a quarter of the working set)
        stop = live & ~(NR > 4e-16 * S)
        if it == max_iter:
            stop = live.copy()
        if stop.any():
            finish(stop)
            live &= ~stop
        if not live.any():
            break
        if live.sum() < 0.75 * live.size:
            idx, T, Pc, F, J, R, NR, S = (a[live] for a in (idx, T, Pc, F, J, R, NR, S))
            live = np.ones(idx.size, bool)
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        step = np.stack([(J[:, 1, 1] * R[:, 0] - J[:, 0, 1] * R[:, 1]) / det,
                         (-J[:, 1, 0] * R[:, 0] + J[:, 0, 0] * R[:, 1]) / det], -1)
        sn = np.hypot(step[:, 0], step[:, 1])
        cap = 0.5 * (1.0 + np.hypot(Pc[:, 0], Pc[:, 1]))
        step *= np.minimum(1.0, cap / np.where(sn > 0, sn, 1.0))[:, None]
        step[~np.isfinite(step)] = 0.0
        trial = Pc + step
        Fn, Jn = distort(trial)
        Rn = T - Fn
        Nn = np.hypot(Rn[:, 0], Rn[:, 1])
        # stay on the orientation-preserving sheet once on it (never cross a fold)
        det_n = Jn[:, 0, 0] * Jn[:, 1, 1] - Jn[:, 0, 1] * Jn[:, 1, 0]
        sheet = (det_n > 0) | (det <= 0)
        good = live & (np.sum(trial * trial, -1) < s_max) & (Nn < NR) & sheet
        bad = np.flatnonzero(live & ~good)
        tf = 1.0
        for _h in range(12):
            if bad.size == 0:
                break
            tf *= 0.5
            tb = Pc[bad] + tf * step[bad]
            fb, jb = distort(tb)
            rb = T[bad] - fb
            nb = np.hypot(rb[:, 0], rb[:, 1])
            db = jb[:, 0, 0] * jb[:, 1, 1] - jb[:, 0, 1] * jb[:, 1, 0]
            gb = (np.sum(tb * tb, -1) < s_max) & (nb < NR[bad]) & ((db > 0) | (det[bad] <= 0))
            g = bad[gb]
            trial[g], Fn[g], Jn[g], Rn[g], Nn[g] = tb[gb], fb[gb], jb[gb], rb[gb], nb[gb]
            good[g] = True
            bad = bad[~gb]
        Pc = np.where(good[:, None], trial, Pc)
        F = np.where(good[:, None], Fn, F)
        J = np.where(good[:, None, None], Jn, J)
        R = np.where(good[:, None], Rn, R)
        NR = np.where(good, Nn, NR)
        # a live row without any decrease is finished (converged to round-off, or stuck)
        nodec = live & ~good
        if nodec.any():
            finish(nodec)
            live &= ~nodec
    return out


def tilt_matrix(tau_x, tau_y, want_jac=False):
    """OpenCV's ``computeTiltProjectionMatrix``: ``T = P_z(R_xy) R_xy``, ``R_xy = R_y R_x``.
    With ``want_jac`` also ``dT/dtau_x`` and ``dT/dtau_y``."""
    cx, sx = np.cos(tau_x), np.sin(tau_x)
    cy, sy = np.cos(tau_y), np.sin(tau_y)
    Rx = np.array([[1, 0, 0], [0, cx, sx], [0, -sx, cx]], dtype=np.float64)
    Ry = np.array([[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]], dtype=np.float64)
    Rxy = Ry @ Rx

    def pz(R, const=1.0):
        return np.array([[R[2, 2], 0, -R[0, 2]], [0, R[2, 2], -R[1, 2]], [0, 0, const]])

    Pz = pz(Rxy)
    T = Pz @ Rxy
    if not want_jac:
        return T
    dRx = np.array([[0, 0, 0], [0, -sx, cx], [0, -cx, -sx]], dtype=np.float64)
    dRy = np.array([[-sy, 0, -cy], [0, 0, 0], [cy, 0, -sy]], dtype=np.float64)
    out = []
    for dR in (Ry @ dRx, dRy @ Rx):
        out.append(pz(dR, 0.0) @ Rxy + Pz @ dR)
    return T, out[0], out[1]


# --------------------------------------------------------------------------------------------
class BrownModel(_native.NativeCentral, CentralModel):
    """Base of the OpenCV Brown–Conrady family; ``n_dist`` coefficients in OpenCV's order."""

    n_dist: ClassVar[int] = 14

    def bounds(self):
        n = self.n_params
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        lo[:2] = MIN_FOCAL
        if self.n_dist == 14:
            lo[-2:], hi[-2:] = -1.5, 1.5
        return lo, hi

    # -- parameter-derived quantities (cached per parameter vector) -------------------------
    def _params_changed(self) -> None:
        self._cache = None

    def _derived(self):
        key = self.params.tobytes()
        c = getattr(self, "_cache", None)
        if c is None or c[0] != key:
            d = self.dist14()
            s_max = radial_limit_s(d[[0, 1, 4, 5, 6, 7]])
            T = tilt_matrix(d[12], d[13], want_jac=True) if self.n_dist == 14 else None
            c = (key, s_max, T)
            self._cache = c
        return c[1], c[2]

    def unrestricted(self):
        """A copy that projects by OpenCV's formula (``cv2.projectPoints``) at every point (see
        :meth:`CameraModel.unrestricted`): no monotonic limit, no fold test, no field, no
        ``Z > 0`` test. NaN only where the formula is undefined: ``Z = 0``, a zero denominator
        of the rational radial factor, and where the tilt gives ``T₃·[x'', y'', 1] ≤ 0``. (A
        continuous path through a pole is no path for the LM either: the residual is infinite
        there; OpenCV's steps jump across poles, and so may raycal's.) Back projection is
        unchanged."""
        m = self.copy()
        m.domain_enforced = False
        return m

    @property
    def r_max(self) -> float:
        """Normalised radius where the radial distortion stops being monotonic (``inf``: never)."""
        return float(np.sqrt(self._derived()[0]))

    def dist14(self) -> np.ndarray:
        d = np.zeros(14)
        d[:self.n_dist] = self.params[4:]
        return d

    # -- projection ---------------------------------------------------------------------------
    def _project(self, P, want_jac):
        fx, fy, cx, cy = self.params[:4]
        d = self.dist14()
        s_max, tilt = self._derived()
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        dom = self.domain_enforced          # False: OpenCV's formula wherever it is defined
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            iz = 1.0 / Z
            x, y = X * iz, Y * iz
            if dom:
                valid = (Z > 0) & (x * x + y * y < s_max)
            else:                           # the formula's own domain (no pole, Z ≠ 0)
                s = x * x + y * y
                valid = (Z != 0) & (1.0 + s * (d[5] + s * (d[6] + s * d[7])) != 0)
            x = np.where(valid, x, np.nan)
            y = np.where(valid, y, np.nan)
            xd, yd, Jxy, Jd = distort_brown(x, y, d, want_jac)
            # orientation-preserving distortion only: where tangential/prism terms fold the map
            # near r_max a pixel has two preimages; the one with det J <= 0 is not in the domain
            fold = (Jxy[:, 0, 0] * Jxy[:, 1, 1] - Jxy[:, 0, 1] * Jxy[:, 1, 0] <= 0) & dom
            valid &= ~fold
            xd = np.where(fold, np.nan, xd)
            yd = np.where(fold, np.nan, yd)
            if tilt is not None:
                T, dTx, dTy = tilt
                v0 = T[0, 0] * xd + T[0, 1] * yd + T[0, 2]
                v1 = T[1, 0] * xd + T[1, 1] * yd + T[1, 2]
                v2 = T[2, 0] * xd + T[2, 1] * yd + T[2, 2]
                v2 = np.where(v2 > 0, v2, np.nan)
                xt, yt = v0 / v2, v1 / v2
            else:
                xt, yt = xd, yd
            uv = np.stack([fx * xt + cx, fy * yt + cy], -1)
        if not want_jac:
            return uv, None, None
        n = len(P)
        with np.errstate(divide="ignore", invalid="ignore"):
            Jn = np.zeros((n, 2, 3))          # d(x, y)/dP
            Jn[:, 0, 0] = iz
            Jn[:, 1, 1] = iz
            Jn[:, 0, 2] = -x * iz
            Jn[:, 1, 2] = -y * iz
            if tilt is not None:
                Jt = np.empty((n, 2, 2))      # d(xt, yt)/d(xd, yd)
                for i, vi in ((0, v0), (1, v1)):
                    for j in range(2):
                        Jt[:, i, j] = (T[i, j] * v2 - vi * T[2, j]) / (v2 * v2)
                Jtau = np.empty((n, 2, 2))    # d(xt, yt)/d(tau_x, tau_y)
                for j, dT in enumerate((dTx, dTy)):
                    dv = [dT[i, 0] * xd + dT[i, 1] * yd + dT[i, 2] for i in range(3)]
                    Jtau[:, 0, j] = (dv[0] * v2 - v0 * dv[2]) / (v2 * v2)
                    Jtau[:, 1, j] = (dv[1] * v2 - v1 * dv[2]) / (v2 * v2)
                Jxy = Jt @ Jxy
                Jd = Jt @ Jd
            F = np.array([fx, fy])[None, :, None]
            JP = F * (Jxy @ Jn)
            Jth = np.zeros((n, 2, self.n_params))
            Jth[:, 0, 0] = xt
            Jth[:, 1, 1] = yt
            Jth[:, 0, 2] = 1.0
            Jth[:, 1, 3] = 1.0
            m = min(self.n_dist, 12)
            Jth[:, :, 4:4 + m] = F * Jd[:, :, :m]
            if tilt is not None:
                Jth[:, :, 16:18] = F * Jtau
        bad = ~valid
        JP[bad] = np.nan
        Jth[bad] = np.nan
        return uv, JP, Jth

    # -- back projection ----------------------------------------------------------------------
    def _unproject(self, uv):
        fx, fy, cx, cy = self.params[:4]
        d = self.dist14()
        s_max, tilt = self._derived()
        xt = (uv[:, 0] - cx) / fx
        yt = (uv[:, 1] - cy) / fy
        if tilt is not None:
            w = np.linalg.solve(tilt[0], np.stack([xt, yt, np.ones_like(xt)], 0))
            with np.errstate(divide="ignore", invalid="ignore"):
                w2 = np.where(w[2] > 0, w[2], np.nan)
                xt, yt = w[0] / w2, w[1] / w2

        def f(p):
            a, b, J, _ = distort_brown(p[:, 0], p[:, 1], d)
            return np.stack([a, b], -1), J

        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            p = newton_undistort(np.stack([xt, yt], -1), f, s_max, radial=d[[0, 1, 4, 5, 6, 7]])
        return np.concatenate([p, np.ones((len(p), 1))], -1)

    # -- compiled fast path (cpp/include/raycal/central_models.hpp), no Jacobians ---------------
    def _native_project(self, nat, P):
        coef = np.concatenate([self.params[:4], self.dist14()])
        if not self.domain_enforced:          # untilted (see _native_unrestricted)
            return nat.brown_project_unrestricted(coef, self.n_params, P, _native.threads)
        # s_max = NaN: the kernel's own root search, as in _native_project_jac
        return nat.brown_project(coef, self.n_dist == 14, np.nan, P, _native.field(self),
                                 _native.threads)

    def _native_unrestricted(self) -> bool:
        # the kernels' unrestricted mode covers the untilted family (the tilted one: NumPy)
        return self.n_dist != 14 and hasattr(_native.get(), "brown_project_unrestricted")

    def _native_reproject_kind(self):
        if self.n_dist == 14:
            return None               # tilted: the NumPy reference
        return 0, np.concatenate([self.params[:4], self.dist14()])

    def _native_project_jac(self, nat, P):
        if self.n_dist == 14 or not hasattr(nat, "brown_project_jac"):
            return None               # tilted: the NumPy reference
        coef = np.concatenate([self.params[:4], self.dist14()])
        # s_max = NaN: the radial limit from the kernel's own root search (the parameters change
        # at every LM step; the companion-matrix eigenvalues of the reference cost more than
        # the projection)
        return nat.brown_project_jac(coef, self.n_params, np.nan, P, _native.field(self),
                                     _native.threads, not self.domain_enforced)

    def _native_backproject(self, nat, q):
        coef = np.concatenate([self.params[:4], self.dist14()])
        return nat.brown_backproject(coef, self.n_dist == 14, self._derived()[0], q,
                                     _native.field(self), _native.threads)

    # -- OpenCV interop -----------------------------------------------------------------------
    def to_opencv(self) -> dict:
        fx, fy, cx, cy = (float(v) for v in self.params[:4])
        return {"kind": "pinhole",
                "K": np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
                "dist": self.params[4:].copy(),
                "image_size": tuple(self.image_size)}


@register("pinhole")
class Pinhole(BrownModel):
    """OpenCV 5-coefficient pinhole: ``fx fy cx cy k1 k2 p1 p2 k3``."""

    n_dist = 5
    params_spec = FOCAL_CENTRE + DIST_PARAMS[:5]
    example = {"params": [812.4, 810.9, 641.7, 398.2, -0.291, 0.0864, 6.1e-4, -3.2e-4, -0.0107],
               "image_size": [1280, 800]}


@register("rational")
class Rational(BrownModel):
    """OpenCV 8-coefficient rational model: ``... k3 k4 k5 k6`` (CALIB_RATIONAL_MODEL)."""

    nests = "pinhole"
    n_dist = 8
    params_spec = FOCAL_CENTRE + DIST_PARAMS[:8]
    example = {"params": [1003.2, 1002.7, 648.3, 481.9, 0.6, -0.02, 2.1e-4, -4.4e-4, 0.001,
                          0.95, 0.11, -0.002],
               "image_size": [1296, 972]}


@register("rational-thinprism")
class RationalThinPrism(BrownModel):
    """OpenCV 12-coefficient model: rational + thin prism ``s1 s2 s3 s4``."""

    nests = "rational"
    n_dist = 12
    params_spec = FOCAL_CENTRE + DIST_PARAMS[:12]
    example = {"params": [1003.2, 1002.7, 648.3, 481.9, 0.6, -0.02, 2.1e-4, -4.4e-4, 0.001,
                          0.95, 0.11, -0.002, 1.3e-3, -2.1e-4, -8.7e-4, 1.5e-4],
               "image_size": [1296, 972]}


@register("rational-tilted")
class RationalTilted(BrownModel):
    """OpenCV 14-coefficient model: rational + thin prism + tilted sensor ``tau_x tau_y``
    (Scheimpflug, CALIB_TILTED_MODEL)."""

    nests = "rational-thinprism"
    n_dist = 14
    params_spec = FOCAL_CENTRE + DIST_PARAMS[:14]
    example = {"params": [1003.2, 1002.7, 648.3, 481.9, 0.6, -0.02, 2.1e-4, -4.4e-4, 0.001,
                          0.95, 0.11, -0.002, 1.3e-3, -2.1e-4, -8.7e-4, 1.5e-4,
                          0.0121, -0.0083],
               "image_size": [1296, 972]}
