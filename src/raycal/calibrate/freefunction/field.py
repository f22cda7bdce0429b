"""Local distortion field from the residuals of an initial calibration (001 §4.4, steps
102/103): Gaussian pulses (Eq 4.21), Gaussian-process regression and the zero field, chosen by
held-out error; see :mod:`raycal.calibrate.freefunction` for the maths."""
from __future__ import annotations

import math
from dataclasses import dataclass, field as dc_field

import numpy as np

from ...errors import DegenerateError

def _window_1d(t, sigma, half):
    e = math.exp(-half * half / (2 * sigma * sigma))
    g = np.exp(-np.square(t) / (2 * sigma * sigma)) - e
    return np.clip(g, 0.0, None) / (1.0 - e)


def sqexp_1d(t, length):
    """1-D squared-exponential factor ``exp(−t²/2ℓ²)`` of the separable kernels."""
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
        return sqexp_1d(x[:, None] - P[None, :, 0], L), sqexp_1d(y[:, None] - P[None, :, 1], L)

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
