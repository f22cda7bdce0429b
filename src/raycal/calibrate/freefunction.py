"""The free-function refinement (001 chapter 4): local distortion field from the residuals of an
initial calibration, separable U2D/D2U tables, and ``refine(result)`` for ``raycal calibrate
--model X+ff``.

Process (001 §4.4, Fig 4.5): 1 initial calibration with model X (done by the caller);
102/103 local distortion field from X's residuals; 4/5 free-function tables; 6/7 store and use.

**Local distortion field** (the residual ``r_k = observed − X(P_k)`` at the predicted pixel
``u_k``, weight ``w_k = 1/σ_k²``). Two estimators, chosen by held-out error (:func:`fit_local_field`):

* ``pulses`` — the thesis's Gaussian pulses (Eq 4.21) with the defaults "distribution domain
  size = 300, standard deviation factor = 1/5" read as: each pulse lives on a 300 × 300 px
  square window around its point, σ = 300 · 1/5 = 60 px. The thesis does not say how overlapping
  pulses are combined (brief D4); the normalisation used here is explicit::

      Δ(x) = Σ_k w_k r_k g(x − u_k) / (Σ_k w_k g(x − u_k) + λ),    λ = τ · median(w),
      g(d) = γ(d_x) γ(d_y),  γ(t) = max(e^{−t²/2σ²} − e^{−R²/2σ²}, 0) / (1 − e^{−R²/2σ²}),  R = 150

  i.e. a weighted local mean of the residuals (Nadaraya–Watson) shrunk towards zero by τ = ½ of a
  typical point's weight, so that it equals the local residual mean inside dense data, decays
  smoothly to zero where data thin out, and is exactly zero (continuously) beyond the window.
* ``gp`` — Gaussian-process regression (kriging) of each component with a squared-exponential
  covariance ``a² exp(−|x − x'|²/2ℓ²)`` and the residual variances as heteroscedastic noise:
  ``Δ(x) = k(x, U)(K + diag σ²)⁻¹ r``. The noise variance, when no σ is given, is estimated from
  nearest-neighbour residual differences; ``a²`` from the residual variance minus the noise; ℓ
  by held-out error. Far from data the GP mean returns to zero, with the statistically right
  amount of smoothing in between.
* ``zero`` — no local field; kept as a candidate so that the refinement never makes held-out
  error worse than the initial model.

The held-out error is the weighted mean squared prediction error of whole held-out views (k-fold
over views when the view of each point is known), so a field that merely follows one view's
pose error does not win.

**Tables** (:mod:`raycal.calibrate.ff_tables`): degree ``n`` and step ``s`` of least memory that
reproduce the field within ``threshold_px`` (001 L1455), U2D fitted separably, D2U by exact
inversion and a second separable fit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field as dc_field

import numpy as np

from ..errors import DegenerateError, InputError
from .ff_tables import (SeparableTables, choose_tables, closed_loop_error, d2u_tables,
                        eq420_percent, fit_errors, fit_field, table7_2_bytes, check_grid,
                        node_coords)

__all__ = ["LocalField", "gaussian_pulses", "gp_field", "fit_local_field", "build_tables",
           "refine", "choose_tables", "closed_loop_error", "d2u_tables", "eq420_percent",
           "table7_2_bytes", "fit_field", "fit_errors"]


# -- local field estimators ---------------------------------------------------------------------
def _window_1d(t, sigma, half):
    e = math.exp(-half * half / (2 * sigma * sigma))
    g = np.exp(-np.square(t) / (2 * sigma * sigma)) - e
    return np.clip(g, 0.0, None) / (1.0 - e)


def _sqexp_1d(t, length):
    return np.exp(-np.square(t) / (2 * length * length))


@dataclass
class LocalField:
    """A fitted local distortion field: call with pixels ``(..., 2)`` → ``(..., 2)``."""

    method: str
    points: np.ndarray
    coef: np.ndarray                       # (N, 2): pulse numerators w·r, or GP weights α
    weights: np.ndarray                    # (N,) pulse weights (pulses) / unused (gp)
    params: dict = dc_field(default_factory=dict)
    cv_error: float = float("nan")
    cv_table: list = dc_field(default_factory=list)

    def _kernels(self, x, y):
        """Separable kernel factors ``Kx (len(x), N)``, ``Ky (len(y), N)``."""
        P = self.points
        if self.method == "pulses":
            s, h = self.params["sigma"], self.params["half"]
            return (_window_1d(x[:, None] - P[None, :, 0], s, h),
                    _window_1d(y[:, None] - P[None, :, 1], s, h))
        L = self.params["length"]            # "gp" and "joint": squared-exponential factors
        return _sqexp_1d(x[:, None] - P[None, :, 0], L), _sqexp_1d(y[:, None] - P[None, :, 1], L)

    def _combine(self, num_x, num_y, den):
        if self.method == "pulses":
            d = den + self.params["lambda"]
            return num_x / d, num_y / d
        return num_x, num_y

    def _poly(self, x, y):
        """Unpenalised low-order part of the joint field: Chebyshev tensor terms
        ``T_i(x̂) T_j(ŷ)``, ``i + j ≤ d``, on coordinates normalised to the image."""
        w, h, d = self.params["poly_domain"]
        xs = np.polynomial.chebyshev.chebvander((2 * np.asarray(x, float) + 1) / w - 1, d)
        ys = np.polynomial.chebyshev.chebvander((2 * np.asarray(y, float) + 1) / h - 1, d)
        return xs, ys

    def _poly_terms(self):
        d = self.params["poly_domain"][2]
        return [(i, j) for i in range(d + 1) for j in range(d + 1 - i)]

    def _poly_eval(self, q):
        xs, ys = self._poly(q[:, 0], q[:, 1])
        B = np.stack([xs[:, i] * ys[:, j] for i, j in self._poly_terms()], 1)
        return B @ self.params["poly_coef"]

    def __call__(self, xy):
        q = np.asarray(xy, dtype=np.float64)
        shape = q.shape[:-1]
        q = q.reshape(-1, 2)
        out = np.zeros((len(q), 2))
        if "poly_coef" in self.params:
            out += self._poly_eval(q)
        if self.method == "zero" or len(self.points) == 0:
            return out.reshape(shape + (2,))
        for a in range(0, len(q), 2048):
            b = min(len(q), a + 2048)
            Kx, Ky = self._kernels(q[a:b, 0], q[a:b, 1])
            K = Kx * Ky
            nx, ny = K @ self.coef[:, 0], K @ self.coef[:, 1]
            den = K @ self.weights if self.method == "pulses" else None
            fx, fy = self._combine(nx, ny, den)
            out[a:b, 0] += fx
            out[a:b, 1] += fy
        return out.reshape(shape + (2,))

    def grid(self, xs, ys):
        """The field on the grid ``xs × ys`` by separable matrix products: ``(len(ys), len(xs), 2)``."""
        if self.method == "zero" or len(self.points) == 0:
            return np.zeros((len(ys), len(xs), 2))
        Kx, Ky = self._kernels(np.asarray(xs, float), np.asarray(ys, float))
        nx = (Ky * self.coef[:, 0]) @ Kx.T
        ny = (Ky * self.coef[:, 1]) @ Kx.T
        den = (Ky * self.weights) @ Kx.T if self.method == "pulses" else None
        fx, fy = self._combine(nx, ny, den)
        out = np.stack([fx, fy], -1)
        if "poly_coef" in self.params:
            px, py = self._poly(xs, ys)
            pc = self.params["poly_coef"]
            for t, (i, j) in enumerate(self._poly_terms()):
                out += (py[:, j][:, None] * px[:, i][None, :])[..., None] * pc[t]
        return out


def _weights(n, sigma2):
    if sigma2 is None:
        return np.ones(n)
    s = np.asarray(sigma2, dtype=np.float64).reshape(-1)
    return 1.0 / np.maximum(s, 1e-12)


def gaussian_pulses(points, residuals, sigma2=None, domain=300.0, std_factor=0.2, tau=0.5) -> LocalField:
    """The thesis's Gaussian-pulse field (Eq 4.21) with the normalisation of the module doc."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    r = np.asarray(residuals, dtype=np.float64).reshape(-1, 2)
    w = _weights(len(P), sigma2)
    sigma = float(domain) * float(std_factor)
    lam = tau * float(np.median(w)) if len(w) else 1.0
    return LocalField("pulses", P, w[:, None] * r, w,
                      {"domain": float(domain), "std_factor": float(std_factor), "sigma": sigma,
                       "half": float(domain) / 2, "lambda": lam, "tau": tau})


def noise_variance(points, residuals) -> float:
    """Per-coordinate noise variance from nearest-neighbour residual differences:
    ``½ · median |r_i − r_nn(i)|² / 2`` scaled to a mean (robust to a few outliers)."""
    from scipy.spatial import cKDTree
    P = np.asarray(points, float)
    r = np.asarray(residuals, float)
    if len(P) < 3:
        return float(np.mean(r ** 2)) if len(r) else 1.0
    d, j = cKDTree(P).query(P, k=2)
    diff = r - r[j[:, 1]]
    # E|r_i − r_j|² = 2·(2σ²) for independent noise in two coordinates; median → mean for χ²₂
    return float(np.median(np.sum(diff ** 2, 1)) / math.log(2) / 4.0)


def gp_field(points, residuals, sigma2=None, length=100.0, amplitude2=None, noise2=None,
             max_points=2000) -> LocalField:
    """Gaussian-process (kriging) mean of the residual field; see the module doc.
    More than ``max_points`` points are first averaged in square cells (weights added)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    r = np.asarray(residuals, dtype=np.float64).reshape(-1, 2)
    if noise2 is None:
        noise2 = noise_variance(P, r) if sigma2 is None else None
    s2 = np.full(len(P), noise2) if sigma2 is None else np.asarray(sigma2, float).reshape(-1)
    if amplitude2 is None:
        amplitude2 = max(float(np.mean(r ** 2)) - float(np.mean(s2)), 0.05 * float(np.mean(r ** 2)), 1e-8)
    if len(P) > max_points:
        P, r, s2 = _bin(P, r, s2, max_points)
    from scipy.linalg import cho_factor, cho_solve
    D2 = np.sum((P[:, None] - P[None]) ** 2, -1)
    K = amplitude2 * np.exp(-D2 / (2 * length * length))
    K[np.diag_indices_from(K)] += s2 + 1e-9 * amplitude2
    c = cho_factor(K, lower=True)
    alpha = cho_solve(c, r)
    return LocalField("gp", P, amplitude2 * alpha, np.zeros(len(P)),
                      {"length": float(length), "amplitude2": float(amplitude2),
                       "noise2": float(np.mean(s2))})


def _bin(P, r, s2, max_points):
    span = np.ptp(P, axis=0) + 1.0
    cell = math.sqrt(span[0] * span[1] / max_points) * 1.05
    while True:
        key = np.floor(P / cell).astype(np.int64)
        kk = key[:, 0] * 1_000_003 + key[:, 1]
        uniq, inv = np.unique(kk, return_inverse=True)
        if len(uniq) <= max_points:
            break
        cell *= 1.1
    w = 1.0 / s2
    W = np.bincount(inv, w)
    Pb = np.stack([np.bincount(inv, w * P[:, 0]), np.bincount(inv, w * P[:, 1])], 1) / W[:, None]
    rb = np.stack([np.bincount(inv, w * r[:, 0]), np.bincount(inv, w * r[:, 1])], 1) / W[:, None]
    return Pb, rb, 1.0 / W


def local_outliers(points, residuals, k=8, z=6.0):
    """Flags (1 = outlier) of residuals inconsistent with their ``k`` nearest neighbours':
    ``|r − median_nn(r)| > z · s`` with ``s`` a robust (MAD) scale of those deviations over all
    points. Systematic distortion is spatially coherent and survives; isolated gross errors do
    not."""
    from scipy.spatial import cKDTree
    P = np.asarray(points, float)
    r = np.asarray(residuals, float)
    if len(P) <= k + 1:
        return np.zeros(len(P), int)
    _, j = cKDTree(P).query(P, k=k + 1)
    med = np.median(r[j[:, 1:]], axis=1)
    dev = np.linalg.norm(r - med, axis=1)
    s = 1.4826 * np.median(dev) + 1e-12
    return (dev > z * s).astype(int)


def _candidates(image_size, sigma2_given):
    w, h = image_size
    diag = math.hypot(w, h)
    cands = [("zero", {}), ("pulses", {"domain": 300.0, "std_factor": 0.2})]
    for f in (0.5, 2.0):
        cands.append(("pulses", {"domain": 300.0 * f, "std_factor": 0.2}))
    for frac in (1 / 40, 1 / 20, 1 / 10):
        cands.append(("gp", {"length": diag * frac}))
    return cands


def _make(method, P, r, s2, opts):
    if method == "zero":
        return LocalField("zero", np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    if method == "pulses":
        return gaussian_pulses(P, r, s2, **opts)
    return gp_field(P, r, s2, **opts)


def _make_cv(method, P, r, s2, opts):
    if method == "gp":
        return gp_field(P, r, s2, max_points=800, **opts)
    return _make(method, P, r, s2, opts)


def fit_local_field(points, residuals, image_size, sigma2=None, groups=None, method="auto",
                    folds=5, seed=0, **opts) -> LocalField:
    """The local distortion field from residuals ``r (N, 2)`` at predicted pixels ``points
    (N, 2)``, with optional per-point variances ``sigma2 (N,)`` (px², per coordinate) and view ids
    ``groups (N,)``. ``method``: ``"auto"`` (the candidate of least k-fold held-out error among
    zero / pulses / GP at several scales), ``"pulses"``, ``"gp"``, ``"zero"``; ``opts`` go to the
    chosen estimator when the method is explicit."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    r = np.asarray(residuals, dtype=np.float64).reshape(-1, 2)
    ok = np.all(np.isfinite(P), 1) & np.all(np.isfinite(r), 1)
    if sigma2 is not None:
        sigma2 = np.asarray(sigma2, float).reshape(-1)
        ok &= np.isfinite(sigma2) & (sigma2 > 0)
        sigma2 = sigma2[ok]
    P, r = P[ok], r[ok]
    g = None if groups is None else np.asarray(groups).reshape(-1)[ok]
    if len(P) < 10:
        raise DegenerateError(f"only {len(P)} residuals: too few to estimate a local distortion field")
    if method != "auto":
        return _make(method, P, r, sigma2, opts)
    s2_noise = sigma2 if sigma2 is not None else np.full(len(P), noise_variance(P, r))
    rng = np.random.default_rng(seed)
    if g is not None and len(np.unique(g)) >= 3:
        ug = np.unique(g)
        perm = rng.permutation(len(ug))
        fold_of_group = {ug[i]: k % folds for k, i in enumerate(perm)}
        fold = np.array([fold_of_group[x] for x in g])
    else:
        fold = rng.permutation(len(P)) % folds
    nf = int(fold.max()) + 1
    table = []
    best = None
    w_all = 1.0 / s2_noise
    for method_k, o in _candidates(image_size, sigma2 is not None):
        err, wsum = 0.0, 0.0
        for k in range(nf):
            te, tr = fold == k, fold != k
            if tr.sum() < 10 or te.sum() == 0:
                continue
            f = _make_cv(method_k, P[tr], r[tr], None if sigma2 is None else sigma2[tr], o)
            e = f(P[te]) - r[te]
            err += float(np.sum(w_all[te] * np.sum(e ** 2, 1)))
            wsum += float(np.sum(w_all[te]))
        cv = err / max(wsum, 1e-300)
        table.append({"method": method_k, **o, "cv_mse": cv})
        if best is None or cv < best[0]:
            best = (cv, method_k, o)
    cv, method_k, o = best
    f = _make(method_k, P, r, sigma2, o)
    f.cv_error = cv
    f.cv_table = table
    return f


# -- joint estimation of the field and the poses -------------------------------------------------------
#: BLAS threads while :func:`joint_field` runs (``None``: leave the BLAS library as it is). Its
#: linear algebra is hundreds of medium-sized (≤ ~2000) factorisations and products: on a busy
#: machine a multi-threaded OpenBLAS waits for its descheduled threads at every synchronisation
#: (2 cores shared with other processes: Cholesky of 1180 × 1180 in 0.12–0.7 s threaded against
#: 0.02 s on one thread), while one thread loses at most the core count on an idle machine.
JOINT_BLAS_THREADS = 1
_BLAS_LIBS = None


def _openblas_libs():
    """``(set, get)`` thread-count functions of the OpenBLAS libraries loaded in this process
    (numpy's and scipy's builds; Linux, via ``/proc/self/maps``); empty when none is found."""
    global _BLAS_LIBS
    if _BLAS_LIBS is not None:
        return _BLAS_LIBS
    import ctypes
    import os
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS, which the joint field uses)
    libs, paths = [], set()
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                f = line.split()
                if len(f) >= 6 and "openblas" in os.path.basename(f[-1]).lower():
                    paths.add(f[-1])
    except OSError:
        pass
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for pre in ("scipy_openblas", "openblas"):
            for suf in ("64_", ""):
                try:
                    fs, fg = getattr(lib, f"{pre}_set_num_threads{suf}"), getattr(lib, f"{pre}_get_num_threads{suf}")
                except AttributeError:
                    continue
                fg.restype = ctypes.c_int
                libs.append((fs, fg))
                break
            else:
                continue
            break
    _BLAS_LIBS = libs
    return libs


class _blas_threads:
    """Context manager: at most ``n`` OpenBLAS threads inside, the previous counts restored after
    (no-op for ``n = None`` or another BLAS)."""

    def __init__(self, n):
        self.n, self.prev = n, []

    def __enter__(self):
        if self.n is not None:
            for fs, fg in _openblas_libs():
                k = int(fg())
                self.prev.append((fs, k))
                if k > self.n:
                    fs(int(self.n))
        return self

    def __exit__(self, *exc):
        for fs, k in self.prev:
            fs(k)
        self.prev = []
        return False


def _pose_jacobians_stacked(model, poses, X, own):
    """Projection ``u (N, 2)`` and ``∂u/∂pose (N, 2, 6)`` (additive on the rotation vector and
    the translation) for the points ``X (N, 3)`` of many views at
    once, ``own (N,)`` indexing ``poses (V, 6)``: analytic, by the chain rule
    ``∂u/∂r = ∂u/∂Y · ∂(R(r)X)/∂r``, ``∂u/∂t = ∂u/∂Y`` with the model's point Jacobian, one
    projection call for all views."""
    from ..geometry import so3
    Pv = poses[own]
    Y, Jr, _ = so3.transform(Pv[:, :3], Pv[:, 3:], X, jacobian=True)
    u, JY, _ = model.project(Y, jacobians=True)
    return u, np.concatenate([JY @ Jr, JY], -1)


def _sqexp_factors(U, cx, cy, length):
    """1-D squared-exponential factors of the grid basis at ``U (N, 2)``: ``(N, len(cx))``,
    ``(N, len(cy))``; the basis function of centre ``(cx[i], cy[j])`` (index ``j·len(cx) + i``,
    the order of ``np.meshgrid(cx, cy)``) is their product."""
    return _sqexp_1d(U[:, 0][:, None] - cx[None, :], length), _sqexp_1d(U[:, 1][:, None] - cy[None, :], length)


def _grid_field_values(ex, ey, coef, ncx, ncy):
    """``Σ_k Φ_k(u) c_k`` for the grid basis from its 1-D factors, without forming ``Φ``:
    ``Σ_j ey_j Σ_i ex_i c_{j,i}`` (``O(N · K)``)."""
    out = np.empty((len(ex), 2))
    for d in range(2):
        out[:, d] = np.einsum("ni,ni->n", ey @ coef[:, d].reshape(ncy, ncx), ex)
    return out


def _joint_normal_solve(A, own, V, B, r, reg_f, damp):
    """One Gauss–Newton step of the joint problem by its structure (the maths of the dense
    normal equations ``(MᵀM + diag(reg)) x = Mᵀ b`` of :func:`joint_field`, solved exactly):

    unknowns ``[δpose_v (6 each) | field_x (F) | field_y (F)]`` with the field basis ``B (N, F)``
    (RBFs and polynomial terms) shared by both coordinates. The normal matrix is

        [ H_pp     H_px   H_py ]      H_pp = blockdiag_v Σ_{k∈v} A_kᵀ A_k  (+ damping)
        [ H_pxᵀ    G      0    ]      H_pc = Σ_{k∈v} A_k[c]ᵀ B_k   (c = x, y; row c of A_k)
        [ H_pyᵀ    0      G    ]      G = BᵀB + diag(reg_f)        (one matrix for x and y)

    G is factorised once (Cholesky, G = LLᵀ) and the field eliminated: the pose Schur complement
    ``S = H_pp − Σ_c H_pc G⁻¹ H_pcᵀ`` (6V × 6V) gives δpose, then ``field_c = G⁻¹(Bᵀr_c − H_pcᵀ δpose)``.
    ``damp (V, 6)`` is added to the diagonal of ``H_pp`` (the Levenberg term, plus 1e-12);
    ``A (N, 2, 6)`` are the pose Jacobians of the points, ``own (N,)`` their views in ascending
    order (each view's points contiguous), ``r (N, 2)`` their residuals. Returns ``(δpose (V, 6), field (F, 2))``; ``None`` when G is not positive definite."""
    import scipy.linalg as sla
    N, F = B.shape
    own = np.asarray(own)
    present, starts = np.unique(own, return_index=True)
    Hpp = np.zeros((V, 6, 6))
    Hpp[present] = np.add.reduceat(np.einsum("nki,nkj->nij", A, A), starts, axis=0)
    bp = np.zeros((V, 6))
    bp[present] = np.add.reduceat(np.einsum("nki,nk->ni", A, r), starts, axis=0)
    Hpc = np.zeros((2, V, 6, F))
    ends = np.append(starts[1:], N)
    for v, a, b in zip(present, starts, ends):
        for c in range(2):
            Hpc[c, v] = A[a:b, c, :].T @ B[a:b]
    idx = np.arange(6)
    Hpp[:, idx, idx] += damp
    # G = BᵀB, lower triangle only (BLAS syrk; B in C order is Bᵀ in Fortran order)
    G = sla.blas.dsyrk(1.0, B.T, lower=1)
    G[np.diag_indices_from(G)] += reg_f
    L, info = sla.lapack.dpotrf(G, lower=1, clean=1, overwrite_a=1)
    if info != 0:
        return None
    # one triangular solve for [H_pxᵀ | H_pyᵀ | Bᵀr_x | Bᵀr_y]
    R = np.concatenate([Hpc[0].reshape(6 * V, F).T, Hpc[1].reshape(6 * V, F).T, B.T @ r], 1)
    Y = sla.solve_triangular(L, R, lower=True, check_finite=False)
    Z = (Y[:, :6 * V], Y[:, 6 * V:12 * V])
    z = (Y[:, 12 * V], Y[:, 12 * V + 1])
    S = -(Z[0].T @ Z[0] + Z[1].T @ Z[1])
    for v in range(V):
        S[6 * v:6 * v + 6, 6 * v:6 * v + 6] += Hpp[v]
    dp = np.linalg.solve(S, bp.reshape(-1) - Z[0].T @ z[0] - Z[1].T @ z[1])
    rhs = np.stack([z[0] - Z[0] @ dp, z[1] - Z[1] @ dp], 1)
    field = sla.solve_triangular(L, rhs, lower=True, trans="T", check_finite=False)
    return dp.reshape(V, 6), field


def _joint_normal_solve_dense(A, own, V, B, r, reg_f, damp):
    """The same step from the dense normal equations (reference for :func:`_joint_normal_solve`
    and its fallback)."""
    N, F = B.shape
    M = np.zeros((2 * N, 6 * V + 2 * F))
    rows = np.arange(N)
    for j in range(6):
        M[2 * rows, 6 * own + j] = A[:, 0, j]
        M[2 * rows + 1, 6 * own + j] = A[:, 1, j]
    M[0::2, 6 * V:6 * V + F] = B
    M[1::2, 6 * V + F:] = B
    NtN = M.T @ M
    NtN[np.diag_indices_from(NtN)] += np.concatenate([damp.reshape(-1), reg_f, reg_f])
    x = np.linalg.solve(NtN, M.T @ r.reshape(-1))
    return x[:6 * V].reshape(V, 6), np.stack([x[6 * V:6 * V + F], x[6 * V + F:]], 1)


def joint_field(base, data, poses, image_size, sigma2=None, spacing=None, iters=40, use=None, tol=1e-3):
    """The local field and every view's pose estimated together (Gauss–Newton on
    ``r_k = q_k − X(P_k; pose_v) − Φ(u_k) c``): the field is an expansion in Gaussian radial basis
    functions on a square grid (``spacing`` px, width = spacing) with a zero-mean Gaussian prior
    on ``c`` (ridge; the GP view of the field, amplitude from the residuals, noise from
    nearest-neighbour differences or the given σ²). Estimating poses and field jointly removes
    the part of the local distortion each view's pose would otherwise absorb (which makes the
    residuals of a plain calibration disagree between views). Iterated until the mean squared
    residual falls by less than ``tol`` (relative) per step, at most ``iters`` steps; the noise
    σ² (when not given) is re-estimated each step from nearest-neighbour differences of the
    current residuals. ``use`` (per view, boolean per point) restricts the fit to those points.
    Returns ``(LocalField, poses)``.

    Each step solves the damped normal equations by their structure (:func:`_joint_normal_solve`:
    the field basis is shared by x and y, the poses are block-diagonal, so the field block is
    factorised once and the poses solved from their Schur complement) and evaluates the pose
    Jacobians of all views in one projection call (:func:`_pose_jacobians_stacked`), with at most
    ``JOINT_BLAS_THREADS`` BLAS threads."""
    with _blas_threads(JOINT_BLAS_THREADS):
        return _joint_field(base, data, poses, image_size, sigma2, spacing, iters, use, tol)


def _joint_field(base, data, poses, image_size, sigma2=None, spacing=None, iters=40, use=None, tol=1e-3):
    """The body of :func:`joint_field`."""
    w, h = image_size
    spacing = float(spacing or max(8.0, min(w, h) / 10.0))
    cx = np.arange(-spacing, w + spacing, spacing)
    cy = np.arange(-spacing, h + spacing, spacing)
    C = np.stack(np.meshgrid(cx, cy), -1).reshape(-1, 2)
    K = len(C)
    poses = np.array(poses, dtype=np.float64)
    act = [i for i in range(len(data)) if np.all(np.isfinite(poses[i]))]
    coef = np.zeros((K, 2))
    deg = 3
    pd = (float(w), float(h), deg)
    terms = [(i, j) for i in range(deg + 1) for j in range(deg + 1 - i)]
    T = len(terms)
    pcoef = np.zeros((T, 2))
    field = LocalField("gp", C, coef, np.zeros(K), {"length": spacing, "poly_domain": pd, "poly_coef": pcoef})
    # the points of all active views, stacked once (view k of act owns rows own == k)
    Xs, Qs, Ws, owns = [], [], [], []
    for k, v in enumerate(act):
        X, q, _ = data[v]
        Xs.append(np.asarray(X, float)); Qs.append(np.asarray(q, float))
        Ws.append(np.ones(len(q), bool) if use is None else np.asarray(use[v], bool))
        owns.append(np.full(len(q), k))
    V = len(act)
    if V:
        Xa, Qa, Wa, Oa = (np.concatenate(a) for a in (Xs, Qs, Ws, owns))
    else:
        Xa, Qa, Wa, Oa = np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0, int)
    prev_cost = None
    for it in range(iters):
        uall, Aall = _pose_jacobians_stacked(base, poses[act], Xa, Oa)
        sel = (np.all(np.isfinite(uall), 1) & np.all(np.isfinite(Aall), (1, 2))
               & np.all(np.isfinite(Qa), 1) & Wa)
        if not sel.any():
            raise DegenerateError("joint field: no view has a projectable point")
        A, U, own = Aall[sel], uall[sel], Oa[sel]
        r = Qa[sel] - U
        N = len(U)
        ex, ey = _sqexp_factors(U, cx, cy, spacing)
        if it > 0:
            # the pixel is u + Δ(u): its pose Jacobian is (I + ∂Δ/∂u) ∂u/∂pose (without this
            # term the iteration settles where the field and the poses only seem consistent)
            e = 0.5
            exp_, exm = _sqexp_factors(U + [e, 0], cx, cy, spacing)[0], _sqexp_factors(U - [e, 0], cx, cy, spacing)[0]
            eyp, eym = _sqexp_factors(U + [0, e], cx, cy, spacing)[1], _sqexp_factors(U - [0, e], cx, cy, spacing)[1]
            fv = lambda a, b, d: (_grid_field_values(a, b, coef, len(cx), len(cy)) + field._poly_eval(U + d))
            Jd = np.stack([(fv(exp_, ey, [e, 0]) - fv(exm, ey, [-e, 0])) / (2 * e),
                           (fv(ex, eyp, [0, e]) - fv(ex, eym, [0, -e])) / (2 * e)], -1)
            A = (np.eye(2) + Jd) @ A
        Phi = (ey[:, :, None] * ex[:, None, :]).reshape(N, K)                # (N, K)
        px, py = field._poly(U[:, 0], U[:, 1])
        Pb = np.stack([px[:, i] * py[:, j] for i, j in terms], 1)       # (N, T)
        if it == 0:
            s2 = noise_variance(U, r) if sigma2 is None else float(np.mean(sigma2))
            a2 = max(float(np.mean(r ** 2)) - s2, 1e-6)
        elif sigma2 is None:
            # the nearest-neighbour estimate also holds the view-to-view (pose) disagreement the
            # joint fit removes: re-estimate the noise from the current fit's residuals
            e = r - Phi @ coef - Pb @ pcoef
            # nearest-neighbour differences of the CURRENT residuals: the smooth misfit left by
            # a not yet converged field is not counted as noise (the plain mean of e² is, and
            # an inflated σ² strengthens the prior, which keeps the misfit: a self-sustaining bias)
            s2 = max(noise_variance(U, e), 1e-8)
        if it > 0:
            # iterate to convergence: the field and a common pose change are strongly coupled,
            # so a fixed few Gauss–Newton steps stop far from the optimum (001 blob camera:
            # 6 steps leave 0.045 px y-RMSE on held-out points, converged 0.024 px)
            cost = float(np.mean((r - Phi @ coef - Pb @ pcoef) ** 2))
            if it >= 3 and prev_cost is not None and prev_cost - cost <= tol * prev_cost:
                break
            prev_cost = cost
        # unknowns: [δpose (6V) | c_x (K), poly_x (T) | c_y (K), poly_y (T)]; the polynomial
        # part (a global, Tschebycheff-like field) carries no prior, so a large smooth difference
        # between the base model and the camera is not shrunk away
        B = np.hstack([Phi, Pb])
        reg_f = np.zeros(K + T)
        reg_f[:K] = s2 / a2
        reg_f += 1e-12
        # Levenberg damping of the pose block: the field and a common change of all poses are
        # nearly interchangeable; damping keeps the Gauss–Newton steps in the linear range
        diag_pp = np.zeros((V, 6))
        np.add.at(diag_pp, own, np.sum(A ** 2, axis=1))
        damp = 0.1 / (1 + it) ** 2 * diag_pp + 1e-12
        sol = _joint_normal_solve(A, own, V, B, r, reg_f, damp)
        if sol is None:
            sol = _joint_normal_solve_dense(A, own, V, B, r, reg_f, damp)
        dp, fc = sol
        for k, v in enumerate(act):
            poses[v] = poses[v] + dp[k]
        coef = np.ascontiguousarray(fc[:K])
        pcoef = np.ascontiguousarray(fc[K:])
        field = LocalField("gp", C, coef, np.zeros(K), {"length": spacing, "noise2": s2, "amplitude2": a2,
                                                         "poly_domain": pd, "poly_coef": pcoef})
    field.method = "joint"
    return field, poses


# -- tables from a field ----------------------------------------------------------------------------
def build_tables(field, image_size, threshold_px=0.01, degrees=(2, 4, 6, 8, 10, 12, 14, 16, 20, 24, 32),
                 steps=(16, 8, 4, 2), basis="svd", n=None, step=None):
    """U2D tables of the field (least memory within ``threshold_px``, or the given ``n``/``step``)
    and their D2U inverse. Returns ``(u2d, d2u, info)``."""
    w, h = image_size
    if hasattr(field, "grid"):
        def fn(q):
            return field(q)
        gridfn = field.grid
    else:
        fn, gridfn = field, None

    def node_field(s):
        xs, ys = node_coords(w, s), node_coords(h, s)
        if gridfn is not None:
            return gridfn(xs, ys)
        X, Y = np.meshgrid(xs, ys)
        return np.asarray(fn(np.stack([X, Y], -1).reshape(-1, 2))).reshape(len(ys), len(xs), 2)

    from .ff_tables import fit_separable, top_svd
    if n is not None and step is not None:
        F = node_field(step)
        u2d = fit_separable(F[..., 0], F[..., 1], w, h, step, n, basis)
        info = {"n": n, "step": step, "met": None}
    else:
        spacing = max(1.0, min(w, h) / 200)
        pts = check_grid(w, h, spacing, offset=spacing / 3)
        ref = np.asarray(fn(pts))
        cand = sorted(((table7_2_bytes(w, k, s) + math.ceil(h / s) * k * 4, k, s)
                       for k in degrees for s in steps if math.ceil(min(w, h) / s) > k))
        best = None
        info = {"met": False}
        cache = {}
        for mem, k, s in cand:
            if s not in cache:
                F = node_field(s)
                cache[s] = (F, top_svd(np.hstack([F[..., 0], F[..., 1]])) if basis == "svd" else None)
            F, sv = cache[s]
            t = fit_separable(F[..., 0], F[..., 1], w, h, s, k, basis, svd=sv)
            mx = float(np.max(np.linalg.norm(t(pts) - ref, axis=-1)))
            if best is None or mx < best[1]:
                best = (t, mx)
            if mx <= threshold_px:
                best = (t, mx)
                info = {"met": True}
                break
        u2d = best[0]
        info.update({"n": u2d.n, "step": u2d.step, "field_fit_max_px": best[1]})
    d2u = d2u_tables(u2d)
    info.update(u2d.memory())
    return u2d, d2u, info


# -- refine a calibration -----------------------------------------------------------------------------
def _view_arrays(obs, result):
    out = []
    for i, v in enumerate(obs.views):
        X = np.asarray(obs.object_points(v), float)
        q = np.asarray(v.pixels, float)
        cov = None if getattr(v, "cov_px", None) is None else np.asarray(v.cov_px, float)
        out.append((X, q, cov))
    return out


def _predict(model, pose, X):
    from ..geometry import so3
    return model.project(so3.transform(pose[:3], pose[3:], X))


def _joint_cv(base, data, poses, image_size, folds=3, spacing=None):
    """View-wise k-fold check of the joint field: per-point RMS of held-out views (poses
    re-estimated from their own points) with and without the field fitted on the other views."""
    from ..models.freefunction import FreeFunctionModel
    from .pose import refine_pose
    act = [i for i in range(len(data)) if np.all(np.isfinite(poses[i]))]
    ssw, ssn, cnt = 0.0, 0.0, 0
    for k in range(folds):
        test = act[k::folds]
        use = [i in act and i not in test for i in range(len(data))]
        d_tr = [d if use[i] else d for i, d in enumerate(data)]
        P = poses.copy()
        P[[i for i in range(len(data)) if not use[i]]] = np.nan
        f, _ = joint_field(base, d_tr, P, image_size, spacing=spacing)
        u2d, d2u, _ = build_tables(f, image_size, n=16, step=8)
        m = FreeFunctionModel.wrap(base, u2d, d2u)
        for i in test:
            X, q, cov = data[i]
            for mod, acc in ((m, 0), (base, 1)):
                sol = refine_pose(mod, X, q, poses[i, :3], poses[i, 3:], cov, robust=True)
                r = q - _predict(mod, sol.g, X)
                ok = np.all(np.isfinite(r), 1)      # every point scores (rejection would hide the field)
                if acc == 0:
                    ssw += float(np.sum(r[ok] ** 2)); cnt += int(ok.sum())
                else:
                    ssn += float(np.sum(r[ok] ** 2))
    cnt = max(cnt, 1)
    return float(np.sqrt(ssw / cnt)), float(np.sqrt(ssn / cnt))


def _joint_cv_points(base, data, poses, image_size, spacing, folds=3, seed=0):
    """Point-wise k-fold check of the joint field at the calibration's own coverage: each fold
    holds out a random 1/k of every view's points, field and poses are fitted jointly on the
    rest (``joint_field(use=...)``), and the held-out points are scored with those poses.
    Returns the held-out per-point RMS (px). Whole held-out views (:func:`_joint_cv`) also lose
    the coverage of a third of the views, which favours over-smooth fields; this criterion
    measures the interpolation error where the calibration has data."""
    rng = np.random.default_rng(seed)
    lab = [rng.permutation(len(d[1])) % folds for d in data]
    ss, cnt = 0.0, 0
    for k in range(folds):
        use = [lb != k for lb in lab]
        f, P = joint_field(base, data, poses, image_size, spacing=spacing, use=use)
        for i, (X, q, _) in enumerate(data):
            te = ~use[i]
            if not te.any() or not np.all(np.isfinite(P[i])):
                continue
            u = _predict(base, P[i], X[te])
            r = q[te] - u - f(u)
            ok = np.all(np.isfinite(r), 1)
            ss += float(np.sum(r[ok] ** 2)); cnt += int(ok.sum())
    return float(np.sqrt(ss / max(cnt, 1)))


def refine(result, obs=None, *, method="joint", threshold_px=0.01, n=None, step=None, basis="svd",
           passes=3, folds=5, seed=0, guard=True):
    """The free-function refinement of a calibration (001 §4.4): local field from the residuals
    of ``result.model`` (chosen by held-out error, see :func:`fit_local_field`), tables (least
    memory within ``threshold_px`` of the field), the ``X+ff`` model, every view's pose
    re-estimated with it. ``passes`` > 1 repeats field estimation on the refined model's
    residuals (with the re-estimated poses) and accumulates the field. Returns a new
    :class:`~raycal.calibrate.result.CalibrationResult`."""
    from ..models.freefunction import FreeFunctionModel
    from .pose import refine_pose
    from .result import CalibrationResult

    if obs is None:
        obs = getattr(result, "observations", None) or getattr(result, "obs", None)
    if obs is None:
        raise InputError("free-function refinement needs the observations of the calibration")
    base = result.model
    if isinstance(base, FreeFunctionModel):
        base = base.base
    data = _view_arrays(obs, result)
    poses = np.array(result.poses, dtype=np.float64)
    inliers = [np.asarray(m, bool) for m in result.inliers]
    w, h = base.image_size
    fields = []
    model = base
    info = {"passes": []}
    # poses of a plain least-squares calibration are pulled by the very local distortion the
    # refinement looks for (each view's pose absorbs part of it, so residuals disagree between
    # views); re-estimate every pose robustly (Huber + rejection) with the base model first, so
    # the residuals show the local field consistently
    for i, (X, q, cov) in enumerate(data):
        if np.all(np.isfinite(poses[i])):
            sol = refine_pose(base, X, q, poses[i, :3], poses[i, 3:], cov, robust=True)
            if np.all(np.isfinite(sol.g)):
                poses[i] = sol.g
    if method == "joint":
        # RBF spacing (= the field's length scale) by view-wise k-fold held-out error, against
        # the zero field
        nact = len([i for i in range(len(data)) if np.all(np.isfinite(poses[i]))])
        m0 = min(w, h)
        cands = [m0 / 6.0, m0 / 10.0, m0 / 16.0, m0 / 24.0]
        spacing, cv_tab = cands[1], []
        if guard and nact >= 6:
            # the scale by point-wise k-fold error at the calibration's coverage; then whether
            # the field helps at all by whole held-out views (poses from their own points)
            best = None
            for sp in cands:
                cp = _joint_cv_points(base, data, poses, (w, h), sp, folds=3, seed=seed)
                cv_tab.append({"spacing": sp, "held_out_points_rms_px": cp})
                if best is None or cp < best[0]:
                    best = (cp, sp)
            spacing = best[1]
            cw, cn = _joint_cv(base, data, poses, (w, h), folds=3, spacing=spacing)
            best = (cw, spacing, cn)
            info["cv_points"] = cv_tab
            info["cv_views"] = [{"spacing": spacing, "with_field_rms_px": cw, "without_rms_px": cn}]
        f, poses = joint_field(base, data, poses, (w, h), spacing=spacing)
        info["passes"].append({"method": "joint", "length": f.params["length"],
                               "noise2": f.params["noise2"], "amplitude2": f.params["amplitude2"]})
        if cv_tab and not best[0] < best[2]:
            f = LocalField("zero", np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
            info["passes"][-1]["method"] = "zero (held-out views not improved)"
        u2d, d2u, tinfo = build_tables(f, (w, h), threshold_px=threshold_px, basis=basis, n=n, step=step)
        model = FreeFunctionModel.wrap(base, u2d, d2u)
        for i, (X, q, cov) in enumerate(data):
            if np.all(np.isfinite(poses[i])):
                sol = refine_pose(model, X, q, poses[i, :3], poses[i, 3:], cov, robust=True)
                if np.all(np.isfinite(sol.g)):
                    poses[i] = sol.g
                    inliers[i] = np.asarray(sol.inliers[0], bool)
        passes = 0
    for p in range(max(0, passes)):
        U, R, S2, G = [], [], [], []
        for i, (X, q, cov) in enumerate(data):
            if not np.all(np.isfinite(poses[i])):
                continue
            Y = _predict(base, poses[i], X)                # base pixels u (the FF domain)
            pred = Y if model is base else model.distort_pixels(Y)
            r = q - pred
            # every point with a finite residual: a robust initial calibration rejects exactly
            # the points of strong local distortion; outliers are screened below by local
            # consistency instead
            ok = np.all(np.isfinite(r), 1) & np.all(np.isfinite(Y), 1)
            U.append(Y[ok])
            R.append(r[ok])
            S2.append(np.full(int(ok.sum()), np.nan) if cov is None
                      else 0.5 * (cov[ok, 0, 0] + cov[ok, 1, 1]))
            G.append(np.full(int(ok.sum()), i))
        U, R, S2, G = (np.concatenate(a) for a in (U, R, S2, G))
        keep = local_outliers(U, R) == 0
        U, R, S2, G = U[keep], R[keep], S2[keep], G[keep]
        s2 = None if np.any(~np.isfinite(S2)) else S2
        f = fit_local_field(U, R, (w, h), s2, G, method=method, folds=folds, seed=seed)
        info["passes"].append({"method": f.method, **{k: v for k, v in f.params.items()
                                                        if isinstance(v, float)},
                               "cv_mse": f.cv_error, "points": int(len(U)),
                               "rms_before_px": float(np.sqrt(np.mean(np.sum(R ** 2, 1))))})
        if f.method == "zero" and fields:
            break
        fields.append(f)

        def total(qq, _fs=tuple(fields), _prev=model):
            out = np.zeros(np.shape(qq))
            for ff in _fs:
                out = out + ff(qq)
            return out

        class _Sum:
            def __call__(self, qq, _fs=tuple(fields)):
                return total(qq)

            def grid(self, xs, ys, _fs=tuple(fields)):
                return sum(ff.grid(xs, ys) for ff in _fs)

        u2d, d2u, tinfo = build_tables(_Sum(), (w, h), threshold_px=threshold_px, basis=basis,
                                       n=n, step=step)
        model = FreeFunctionModel.wrap(base, u2d, d2u)
        for i, (X, q, cov) in enumerate(data):
            if not np.all(np.isfinite(poses[i])):
                continue
            sol = refine_pose(model, X, q, poses[i, :3], poses[i, 3:], cov, robust=True)
            if np.all(np.isfinite(sol.g)):
                poses[i] = sol.g
                inliers[i] = np.asarray(sol.inliers[0], bool)
    # final residuals and statistics
    residuals, vr = [], np.full(len(data), np.nan)
    ssq, n_in, n_all = 0.0, 0, 0
    for i, (X, q, cov) in enumerate(data):
        n_all += len(q)
        if not np.all(np.isfinite(poses[i])):
            residuals.append(np.full((len(q), 2), np.nan))
            inliers[i] = np.zeros(len(q), bool)
            continue
        r = q - _predict(model, poses[i], X)
        inl = inliers[i] & np.all(np.isfinite(r), 1)
        inliers[i] = inl
        residuals.append(r)
        if inl.any():
            vr[i] = float(np.sqrt(np.mean(np.sum(r[inl] ** 2, 1))))
            ssq += float(np.sum(r[inl] ** 2))
            n_in += int(inl.sum())
    rms = float(np.sqrt(ssq / max(n_in, 1)))
    loop = closed_loop_error(model.u2d, model.d2u, check_grid(w, h, max(1.0, min(w, h) / 200)))
    info.update({"tables": tinfo, "closed_loop_max_px": loop["max"], "base_rms_px": float(result.rms_px)})
    model.metadata = dict(base.metadata, rms_px=rms, points=n_in, outliers=n_all - n_in,
                          views=int(np.sum(np.all(np.isfinite(poses), 1))),
                          free_function={k: v for k, v in info.items() if k != "passes"}
                          | {"field": info["passes"][-1]["method"]},
                          tool="raycal calibrate")
    kw = dict(model=model, poses=poses, residuals=residuals, inliers=inliers, rms_px=rms,
              n_points=n_in, n_outliers=n_all - n_in, converged=bool(result.converged),
              sigma0=float(getattr(result, "sigma0", float("nan"))), view_rms=vr,
              views_used=int(np.sum(np.all(np.isfinite(poses), 1))),
              pose_cov=None, sigma_known=bool(getattr(result, "sigma_known", False)),
              init_rms_px=float(result.rms_px), info=dict(getattr(result, "info", {}), free_function=info))
    return CalibrationResult(**kw)
