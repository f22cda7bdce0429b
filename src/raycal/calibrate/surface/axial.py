"""A non-central start for the surface calibration: the axial camera (issue 12).

A central parametric start cannot place the boards of a strongly non-central camera: a cone
mirror seen by a pinhole has its viewpoints on a circle of ≈ 0.3 m about the axis (boards at
≈ 1 m), and the joint adjustment started from a central fit converges to a wrong, self-consistent
geometry (BENCHMARKS: conic catadioptric, 21.8° after alignment). Every rotationally symmetric
system whose axis is aligned with the lens (catadioptric cameras with aligned mirrors, lenses
with a moving entrance pupil) is *axial* (Ramalingam, Sturm & Lodha, "Theory and calibration
for axial cameras", ACCV 2006): each ray lies in the plane through the axis and its pixel's
azimuth, and meets the axis. Model (camera z axis = the symmetry axis, its image at ``c``):

    r = |q − c| / r_n,   φ = atan2(q_y − c_y, q_x − c_x) + φ₀   (φ₀ ∈ {0, π}, from the start)
    θ(r) = Σ a_k r^k,    z(r) = Σ_{k≥1} b_k r^k                  (z(0) = 0 fixes the axial gauge)
    d = (sin θ cos φ, sin θ sin φ, cos θ),   ray through (0, 0, z(r)).

It is fitted with the board poses on the ray–board residual (the board-plane miss of the ray
mapped to pixels by the local derivative of the hit point, as in :mod:`.ba`), started from the central start's θ(r) (``z ≡ 0``)
and poses, by Levenberg–Marquardt on the dense normal equations (2 + (K+1) + Kz shared
coefficients and 6 per view; a few hundred unknowns) with a forward-difference Jacobian that
perturbs each shared coefficient alone and one pose coordinate of every view at once (each
view's residuals depend on its own pose only). The fit runs in two stages: first without the
corners nearest the axis's image (where the central start is furthest off), then with all.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from ...geometry import so3
from ...models.base import CameraModel

THETA_DEGREE = 5
Z_DEGREE = 4
#: starts along the near-gauge of ring layouts (see fit_axial), × the median board distance
RADIAL_OFFSETS = (0.0, -0.3, -0.15, 0.15, 0.3)
#: residual (px) of a corner whose ray does not meet its board in front of the camera
MISS_PX = 50.0
#: fewest corners beyond the inner radius for a view to take part in fit_axial's first stage
#: (its pose has 6 unknowns; fewer leave it to the second stage, its start pose held)
MIN_STAGE1_CORNERS = 6


class AxialRays(CameraModel):
    """The axial ray field (back projection only; an oracle for
    :meth:`SurfaceModel.from_model`). ``mask_radius``: no rays within that many pixels of the
    axis's image (see :func:`tip_discontinuity`)."""

    central = False

    def __init__(self, c, a, b, rn, phi0, image_size, mask_radius=0.0):
        super().__init__([], image_size)
        self.c = np.asarray(c, float)
        self.a = np.asarray(a, float)
        self.b = np.asarray(b, float)
        self.rn = float(rn)
        self.phi0 = float(phi0)
        self.mask_radius = float(mask_radius)

    def backproject(self, pixels, jacobians=False):
        q = np.asarray(pixels, float)
        L = _rays(q.reshape(-1, 2), self.c, self.a, self.b, self.rn, self.phi0)
        if self.mask_radius > 0:
            L[np.hypot(*(q.reshape(-1, 2) - self.c).T) < self.mask_radius] = np.nan
        return L.reshape(q.shape[:-1] + (6,))

    def masked(self, radius):
        """The same rays without those within ``radius`` px of the axis's image."""
        return AxialRays(self.c, self.a, self.b, self.rn, self.phi0, self.image_size, radius)


#: smallest jump of the ray direction across the axis's image (2 θ(0)) treated as a
#: discontinuity of the ray field (:func:`tip_discontinuity`)
TIP_JUMP_DEG = 1.0


def tip_discontinuity(rays: AxialRays) -> float:
    """The jump (degrees) of the ray direction across the axis's image when it is a
    discontinuity, else 0. An axial camera whose axis pixel looks sideways (θ(0) away from 0 and
    180°, e.g. a cone mirror's tip: 000 §4.2.1.3, L1837) has rays on a cone about that pixel:
    every azimuth within a pixel of it, a field no spline over the pixels represents (the
    thesis's ripples, 2.9° mean error with 4 control points)."""
    th0 = float(np.polynomial.polynomial.polyval(0.0, rays.a))
    jump = np.degrees(2 * min(abs(np.arcsin(np.sin(th0))), np.pi))
    return float(jump) if jump >= TIP_JUMP_DEG else 0.0


def _rays(q, c, a, b, rn, phi0):
    dx = q[:, 0] - c[0]
    dy = q[:, 1] - c[1]
    r = np.hypot(dx, dy) / rn
    phi = np.arctan2(dy, dx) + phi0
    th = np.polynomial.polynomial.polyval(r, a)
    z = r * np.polynomial.polynomial.polyval(r, b) if len(b) else 0 * r
    st = np.sin(th)
    d = np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(th)], -1)
    F = np.zeros_like(d)
    F[:, 2] = z
    return np.concatenate([d, np.cross(F, d)], -1)


def _theta_from_model(model, c, rn, q):
    """The start model's angle from its z axis as a function of the normalised radius about
    ``c``: ``(r, θ, φ₀)`` sampled at the observed pixels ``q``."""
    L = model.backproject(q)
    ok = np.all(np.isfinite(L), 1)
    d = L[ok, :3] / np.linalg.norm(L[ok, :3], axis=1, keepdims=True)
    dq = q[ok] - c
    r = np.hypot(dq[:, 0], dq[:, 1]) / rn
    th = np.arccos(np.clip(d[:, 2], -1, 1))
    # does the ray's azimuth follow the pixel's or the opposite one?
    same = np.sum(d[:, 0] * dq[:, 0] + d[:, 1] * dq[:, 1])
    return r, th, (0.0 if same >= 0 else np.pi)


def fit_axial(views, start_model, R0, t0, image_size, max_nfev=400, centre=None,
              offsets=RADIAL_OFFSETS, screen_nfev=120):
    """Fit the axial ray field and the board poses (see the module docstring).

    ``views``: ``[(X_plane (K, 2), pixels (K, 2), cov | None), …]``; ``start_model``: the central
    start (a :class:`CameraModel` in the frame of ``R0, t0``, the plane-frame poses
    ``X_cam = R X_plane + t``). Returns ``(AxialRays, R (V, 3, 3), t (V, 3), info)`` with the
    axial rays expressed in the start frame's orientation, or ``None`` when the start model has no
    usable rays. ``centre``: the axis's image (default: the start model's projection of its z
    axis)."""
    V = len(views)
    q_all = np.concatenate([v[1] for v in views]).astype(float)
    X_all = np.concatenate([v[0] for v in views]).astype(float)
    view_of = np.repeat(np.arange(V), [len(v[1]) for v in views])
    # the axis: the start model's z axis, its image the projection of a point far along it
    c = None if centre is None else np.asarray(centre, float)
    for z in (() if c is not None else (1.0, -1.0)):
        p = start_model.project(np.array([[0.0, 0.0, z]]))[0]
        if np.all(np.isfinite(p)):
            c = p
            break
    if c is None:
        c = np.asarray(image_size, float) / 2 - 0.5
    rn = float(np.max(np.hypot(*(q_all - c).T)))
    r, th, phi0 = _theta_from_model(start_model, c, rn, q_all)
    if len(r) < 3 * THETA_DEGREE:
        return None
    # a central symmetric start sends the axis's pixel along the axis, which a non-central
    # camera need not do (a cone's tip pixel looks sideways): θ(r) is taken from the start
    # beyond the innermost tenth of the corners' radii only
    r_lo = float(np.percentile(r, 10))
    sel = r >= r_lo
    r_all = np.hypot(*(q_all - c).T) / rn
    a0 = np.polynomial.polynomial.polyfit(r[sel], th[sel], THETA_DEGREE)
    b0 = np.zeros(Z_DEGREE)
    ng = 2 + len(a0) + len(b0)
    x0 = np.concatenate([c, a0, b0, np.concatenate([so3.log(R0), t0], 1).ravel()])

    def unpack(x):
        cc = x[:2]
        a = x[2:2 + len(a0)]
        b = x[2 + len(a0):ng]
        P = x[ng:].reshape(V, 6)
        return cc, a, b, P

    def hits(x, q, vo):
        cc, a, b, P = unpack(x)
        L = _rays(q, cc, a, b, rn, phi0)
        d, m = L[:, :3], L[:, 3:]
        F = np.cross(d, m)                       # foot point (|d| = 1)
        R = so3.exp(P[:, :3])[vo]
        t = P[vo, 3:]
        RT = np.swapaxes(R, 1, 2)
        db = np.einsum("nij,nj->ni", RT, d)
        Fb = np.einsum("nij,nj->ni", RT, F - t)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -Fb[:, 2] / db[:, 2]
            Xh = Fb[:, :2] + s[:, None] * db[:, :2]
        return Xh, np.all(np.isfinite(Xh), 1) & (s > 0)

    def resid_on(idx):
        """``make_resid`` over the corners ``idx``: the residual in pixels, the board miss
        mapped back by the local ``∂X̂/∂q`` of the linearisation point ``x`` (as :mod:`.ba`),
        so that corners near the axis's image (whose azimuth a tenth of a pixel changes by
        degrees) weigh what their pixels are worth."""
        q, X, vo = q_all[idx], X_all[idx], view_of[idx]

        def make_resid(x):
            X0, ok0 = hits(x, q, vo)
            h = 0.25
            Jq = np.stack([(hits(x, q + [h, 0.0], vo)[0] - X0) / h,
                           (hits(x, q + [0.0, h], vo)[0] - X0) / h], -1)
            det = Jq[:, 0, 0] * Jq[:, 1, 1] - Jq[:, 0, 1] * Jq[:, 1, 0]
            good = ok0 & np.isfinite(det) & (np.abs(det) > 1e-300)
            Jqi = np.zeros_like(Jq)
            Jqi[good] = np.linalg.inv(Jq[good])

            def resid(y):
                Xh, ok = hits(y, q, vo)
                e = np.einsum("nij,nj->ni", Jqi, np.nan_to_num(Xh - X))
                e[~(ok & good)] = MISS_PX        # a ray that misses its board: a gross residual
                return e.ravel()
            return resid
        return make_resid, vo

    # starts along the near-gauge: viewpoints on a circle of radius ρ about the axis, boards
    # moved out along their azimuth by ρ (ρ in units of the median board distance)
    Xc = np.einsum("vij,vj->vi", R0, np.concatenate([np.stack([np.mean(v[0], 0) for v in views]),
                                                      np.zeros((V, 1))], 1)) + t0
    D = float(np.median(np.linalg.norm(Xc, axis=1)))
    er = np.zeros_like(Xc)
    er[:, :2] = Xc[:, :2] / np.maximum(np.linalg.norm(Xc[:, :2], axis=1, keepdims=True), 1e-12)
    runs = []
    rs = np.linspace(r_lo, r.max(), 64)
    ths = np.polynomial.polynomial.polyval(rs, a0)
    for f in offsets:
        rho = f * D
        xs = x0.copy()
        if rho:
            # rays through the circle ρ e_r: they meet the axis at z = −ρ cot θ(r); the constant
            # of its fit moves into the boards (z(0) = 0 gauge)
            zr = -rho / np.tan(ths)
            coef = np.linalg.lstsq(np.vander(rs, Z_DEGREE + 1, increasing=True), zr,
                                   rcond=None)[0]
            xs[2 + len(a0):ng] = coef[1:]
            Ps = xs[ng:].reshape(V, 6)
            Ps[:, 3:] += rho * er - coef[0] * np.array([0.0, 0.0, 1.0])
        runs.append((f, xs))
    # stage 1 on the corners beyond the innermost tenth of the radii (those the start's θ(r)
    # was taken from): near the axis's image the central start is wrong by tens of degrees
    # and a tenth of a pixel turns the azimuth, and from there those corners drag the fit into
    # a wrong minimum (BENCHMARKS, conic 86 views seed 0: 1.48 px with every corner from the
    # start, the noise's 0.15 px staged). A view left with too few corners there keeps its
    # start pose (no residual) until stage 2, which fits every corner from stage 1's minimum.
    outer = r_all >= r_lo
    n_out = np.bincount(view_of[outer], minlength=V)
    stage1 = np.flatnonzero(outer & (n_out[view_of] >= MIN_STAGE1_CORNERS))
    make_resid1, vo1 = resid_on(stage1)
    make_resid, _ = resid_on(np.arange(len(q_all)))
    best, screened = None, []
    for f, xs in runs:
        x, _, nfev = _levenberg_marquardt(make_resid1, xs, ng, V, vo1,
                                          screen_nfev if len(runs) > 1 else max_nfev)
        e_ = make_resid1(x)(x)
        F = float(e_ @ e_)
        screened.append({"offset": f, "rms_px": float(np.sqrt(F / max(len(e_) // 2, 1)))})
        if best is None or F < best[0]:
            best = (F, f, x, nfev)
    _, f_best, x, nfev = best
    e0 = make_resid(x0)(x0)
    if len(runs) > 1:
        x, _, n2 = _levenberg_marquardt(make_resid1, x, ng, V, vo1, max_nfev)
        nfev += n2
    e1 = make_resid1(x)(x)
    rms1 = float(np.sqrt(e1 @ e1 / max(len(e1) // 2, 1)))
    if len(stage1) < len(q_all):
        x, _, n2 = _levenberg_marquardt(make_resid, x, ng, V, view_of, max_nfev)
        nfev += n2
    cc, a, b, P = unpack(x)
    e = make_resid(x)(x).reshape(-1, 2)
    info = {"rms_px_start": float(np.sqrt(np.mean(np.sum(e0.reshape(-1, 2) ** 2, 1)))),
            "rms_px": float(np.sqrt(np.mean(np.sum(e ** 2, 1)))), "nfev": int(nfev),
            "centre_px": cc.tolist(), "theta": a.tolist(), "z": b.tolist(), "rn": rn,
            "phi0": phi0, "radial_offset": f_best, "screened": screened,
            "stage1": {"inner_radius_px": r_lo * rn, "corners": int(len(stage1)),
                       "rms_px": rms1}}
    return AxialRays(cc, a, b, rn, phi0, image_size), so3.exp(P[:, :3]), P[:, 3:], info


def _levenberg_marquardt(make_resid, x0, ng, V, view_of, max_nfev, tol=1e-12):
    """Minimise ``|r(x)|²`` where ``r = make_resid(x_k)`` is re-linearised at every accepted
    iterate; returns ``(x, e0, evaluations)``."""
    rows_view = np.repeat(view_of, 2)

    def jac(x, e):
        J = np.zeros((len(e), len(x)))
        for k in range(len(x) if V == 0 else ng):
            h = 1e-7 * max(1.0, abs(x[k]))
            xp = x.copy()
            xp[k] += h
            J[:, k] = (resid(xp) - e) / h
        for j in range(6):
            xp = x.copy()
            cols = ng + 6 * np.arange(V) + j
            h = 1e-7 * np.maximum(1.0, np.abs(x[cols]))
            xp[cols] += h
            J[np.arange(len(e)), ng + 6 * rows_view + j] = (resid(xp) - e) / h[rows_view]
        return J

    x = np.asarray(x0, float).copy()
    resid = make_resid(x)
    e0 = resid(x)
    lam, nfev = 1e-3, 1
    while nfev < max_nfev:
        resid = make_resid(x)
        e = resid(x)
        F = float(e @ e)
        J = jac(x, e)
        nfev += ng + 6
        H = J.T @ J
        g = J.T @ e
        dg = np.maximum(np.diag(H), 1e-12 * max(np.diag(H).max(), 1e-300))
        done = True
        for _ in range(10):
            try:
                dx = -sla.solve(H + lam * np.diag(dg), g, assume_a="pos")
            except (np.linalg.LinAlgError, ValueError):
                lam *= 10
                continue
            e2 = resid(x + dx)
            nfev += 1
            F2 = float(e2 @ e2)
            if np.isfinite(F2) and F2 < F:
                done = (F - F2) <= tol * F
                x, e, F = x + dx, e2, F2
                lam = max(lam / 5, 1e-12)
                break
            lam *= 5
        if done:
            break
    return x, e0, nfev
