"""Image noise and point covariances from the image evidence.

Noise level
    :func:`noise_sigma` estimates the standard deviation σ_n of additive pixel noise from the image
    itself (Immerkær 1996, robust form): the Laplacian-difference kernel

        L = [[1, -2, 1], [-2, 4, -2], [1, -2, 1]]

    annihilates every locally planar (and every separable quadratic) intensity, so on smooth image
    regions ``I * L`` is pure noise with standard deviation ``6 σ_n`` (the kernel's L2 norm is 6).
    Edges and corners give large responses; the median absolute value over the image is dominated by
    the smooth regions, so ``σ_n = 1.4826 · median|I * L| / 6``. Valid when at least half of the pixels
    are away from edges and the noise is roughly independent between pixels (JPEG block noise and
    demosaicing correlate it; the estimate is then only approximate).

Correlated noise
    JPEG, demosaicing and in-camera denoising correlate the noise between neighbouring pixels; the
    Laplacian estimate above sees only its highest frequencies, and a corner (which averages pixels
    along its edges) is moved far more by correlated noise than by white noise of that level.
    :func:`noise_autocov` measures the autocovariance ``C(d)`` for lags ``|d|∞ ≤ L`` directly, on
    the flat parts of a region (the board's squares): the image minus its local mean, at pixels
    whose neighbourhood holds no edge; lags below two standard errors (or negative) are set to zero.
    Squares too small for that margin (catadioptric and fisheye boards, ~10–20 px) are read by
    :func:`small_square_autocov`: each flat blob loses its own mean and the lag products are
    matched to their exact expectation (:func:`blob_autocov`). Falling back to white noise at
    the Laplacian level there made the covariance optimistic (mean squared Mahalanobis error
    4.8–7.5 on rendered 12–14 px squares with JPEG-like correlated noise, ``tests/
    test_corner_covariance.py``).

Corner covariance (what the image shows)
    :func:`corner_covariance` combines two terms, both estimated from the image:

    * noise: ``Σ_ij u_i u_jᵀ C(i − j)``, the exact first-order propagation of noise with the
      autocovariance ``C`` through the refinement (``u_i = ∂ĉ/∂I_i``, the influence of raw pixel i,
      from :func:`raycal.detect.refine.refine_symmetric`); for white noise ``σ_n² Σ u uᵀ``;
    * misfit: what the point-symmetric corner model does not explain (aliasing, JPEG blocks,
      defocus asymmetry, wrong features). The refinement's residual level ``σ̂`` (its misfit, in
      the units of white pixel noise) exceeds the level that the noise alone leaves,
      ``σ̂_n² = Σ_d C(d) K(d) / K(0)`` (``K`` the autocorrelation of the pre-smoothing kernel,
      through which the residuals are formed). The excess beyond two standard errors of chance,
      ``e = max(0, σ̂² − σ̂_n² − 2 σ̂_n² √(2/ν))`` (ν the residuals' effective degrees of freedom),
      is propagated as white noise, ``e Σ u uᵀ``, with the median ``e`` of the board's corners
      (a per-image misfit level: one corner's σ̂² scatters by ±√(2/ν); grossly misfitting
      corners are dropped by the detector instead). Known limits (BENCHMARKS.md, detect):
      aliasing misfit moves a corner less than white noise of its energy (slight overstatement on
      unblurred renders), smooth misfit more. Errors the corner's image cannot show are not in
      it: a systematic shift the symmetric model absorbs (the refinement removes the two it
      knows: interpolation phase and blur × edge curvature, :mod:`.refine`) and errors of the
      target itself (printing, flatness), which repeat at the same board point in every view.

Förstner covariance
    For a point located by least-squares matching of the intensities in a window W, the first-order
    covariance is ``σ_n² · N⁻¹`` with the structure tensor ``N = Σ_W w ∇I ∇Iᵀ`` (Förstner & Gülch
    1987). :func:`forstner_cov` evaluates it. The chessboard refinement in :mod:`.refine` does better
    than this textbook formula: it propagates the pixel noise through its own estimator exactly (to
    first order), which accounts for interpolation and for the window weights.
"""
from __future__ import annotations

import numpy as np

from . import memo

try:                                        # compiled inner loops (cpp/python/_detect.cpp)
    from ..core import _detect as _native
except ImportError:
    _native = None
try:                                        # the flat-region pass of noise_autocov (_boardnoise.cpp)
    from ..core import _boardnoise as _native_noise
except ImportError:
    _native_noise = None

_LAP = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])


def _conv3(img: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Valid 3×3 correlation (no padding) ``(H, W) -> (H-2, W-2)``."""
    h, w = img.shape
    out = np.zeros((h - 2, w - 2))
    for i in range(3):
        for j in range(3):
            if k[i, j] != 0.0:
                out += k[i, j] * img[i:h - 2 + i, j:w - 2 + j]
    return out


def _median(r: np.ndarray) -> float:
    """``np.median`` of an array; by counting for non-negative integers (same value, O(n))."""
    r = r.ravel()
    if r.dtype.kind not in "iu" or r.size == 0:
        return float(np.median(r))
    cum = np.cumsum(np.bincount(r))
    n = r.size
    lo = int(np.searchsorted(cum, (n - 1) // 2 + 1))
    hi = int(np.searchsorted(cum, n // 2 + 1))
    return 0.5 * (lo + hi)


def noise_sigma(image, mask=None) -> float:
    """Robust σ_n (grey levels) of the additive noise of a single-channel image.

    ``mask`` (optional, same shape, bool) restricts the estimate to a region, e.g. around a target.
    Returns at least the 8-bit quantisation noise 1/√12 for integer images.
    """
    raw = np.asarray(image)
    if raw.ndim != 2 or min(raw.shape) < 5:
        raise ValueError("noise_sigma needs a 2-D image of at least 5×5 pixels")
    if raw.dtype == np.uint8 and mask is None and _native is not None:
        # the same integer median in one compiled pass (cpp/python/_detect.cpp)
        s = 1.482602218505602 * _native.laplacian_median(np.ascontiguousarray(raw)) / 6.0
        return max(s, 1.0 / np.sqrt(12.0))
    if raw.dtype == np.uint8:
        # integer responses |I * L| ≤ 16·255: exact in float32, median from their histogram
        import cv2
        r = np.abs(cv2.filter2D(raw, cv2.CV_32F, _LAP.astype(np.float32),
                                borderType=cv2.BORDER_REFLECT)[1:-1, 1:-1]).astype(np.int32)
    else:
        r = np.abs(_conv3(raw.astype(np.float64), _LAP))
    if mask is not None:
        m = np.asarray(mask, bool)[1:-1, 1:-1]
        if m.sum() >= 50:
            r = r[m]
    s = 1.482602218505602 * _median(r) / 6.0
    if np.issubdtype(np.asarray(image).dtype, np.integer):
        s = max(s, 1.0 / np.sqrt(12.0))
    return s


def noise_autocov(image, region=None, lag: int = 3) -> np.ndarray | None:
    """Noise autocovariance ``C (2L+1, 2L+1)`` (grey levels², ``C[L + dy, L + dx]``) from the flat
    parts of ``region`` (bool mask, default the whole image); None when fewer than 500 flat pixels.

    Flat: no gradient above a tenth of the region's edge gradient (its 99th percentile, after a
    1.5 px smoothing) within ``L + 2`` px. The noise there is the image minus the mean of the flat
    pixels in a ``(4L+1)²`` box around it (removes shading); the share of the noise that this mean
    takes, ``(2 − t(d)) Σ C / N`` at lag d (``t`` the boxes' overlap fraction, N flat pixels per
    box), is added back to first order."""
    import cv2
    f = np.asarray(image, dtype=np.float64)
    h, w = f.shape
    if region is None:
        region = np.ones((h, w), bool)
    region = np.asarray(region, bool)
    if np.count_nonzero(region) < 500:
        return None
    bx, by, bw, bh = cv2.boundingRect(region.view(np.uint8))
    box = 4 * lag + 1
    pad = box + 2 * lag + 4
    y0, y1 = max(0, by - pad), min(h, by + bh - 1 + pad + 1)
    x0, x1 = max(0, bx - pad), min(w, bx + bw - 1 + pad + 1)
    f = f[y0:y1, x0:x1]
    reg = np.asarray(region, bool)[y0:y1, x0:x1]
    if _native_noise is not None and min(f.shape) > 2 * lag:
        # the same steps in one compiled pass (cpp/include/raycal/board_noise.hpp)
        # the crops read in place (rows strided; only a copy when the pixels are not contiguous)
        c, nflat, nbar = _native_noise.flat_noise(_rows(f), _rows(reg).view(np.uint8), lag)
        if nflat < 500:
            return None
        return _finish_autocov(c, lag, box, nflat, nbar)
    gy, gx = np.gradient(cv2.GaussianBlur(f, (0, 0), 1.5))
    g = np.hypot(gx, gy).astype(np.float32)
    thr = 0.1 * float(np.percentile(g[reg], 99))
    near = lag + 2
    gmax = cv2.dilate(g, np.ones((2 * near + 1, 2 * near + 1), np.uint8))
    flat = reg & (gmax < thr)
    flat[:lag] = flat[-lag:] = False
    flat[:, :lag] = flat[:, -lag:] = False
    fm = flat.astype(np.float64)
    cnt = cv2.boxFilter(fm, -1, (box, box), normalize=False, borderType=cv2.BORDER_CONSTANT)
    mean = cv2.boxFilter(f * fm, -1, (box, box), normalize=False,
                         borderType=cv2.BORDER_CONSTANT) / np.maximum(cnt, 1.0)
    flat &= cnt >= 0.25 * box * box
    nflat = int(np.count_nonzero(flat))
    if nflat < 500:
        return None
    e = np.where(flat, f - mean, 0.0)
    if _native is not None:           # the same means in compiled code (cpp/python/_detect.cpp)
        c = _native.lag_products(e, flat.view(np.uint8), lag)
    else:
        c = np.zeros((2 * lag + 1, 2 * lag + 1))
        iy, ix = np.nonzero(flat)
        e0 = e[iy, ix]
        for dy in range(-lag, lag + 1):
            for dx in range(-lag, lag + 1):
                both = flat[iy + dy, ix + dx]
                c[dy + lag, dx + lag] = np.mean(e0[both] * e[iy + dy, ix + dx][both])
    return _finish_autocov(c, lag, box, nflat, float(np.mean(cnt[flat])))


def _rows(a):
    """``a`` (2-D) itself when its pixels are contiguous within rows, else a contiguous copy."""
    return a if a.strides[1] == a.itemsize and a.strides[0] >= 0 else np.ascontiguousarray(a)


def _finish_autocov(c, lag, box, nflat, nbar):
    """:func:`noise_autocov` from the mean lag products ``c`` of ``nflat`` flat pixels (``nbar``
    flat pixels per box on average): the local mean's share added back, weak lags zeroed."""
    d = np.arange(-lag, lag + 1)
    tri = np.outer(1 - np.abs(d) / box, 1 - np.abs(d) / box)
    share = (2.0 - tri) / nbar
    total = c.sum() / max(1.0 - share.sum(), 0.2)
    c = c + total * share
    se = c[lag, lag] / np.sqrt(nflat)
    # camera noise (demosaicing, JPEG, denoising) is positively correlated; negative lags here come
    # from the local-mean removal on small flat patches and would shrink the covariance: zeroed
    keep = c > 2.0 * se
    keep[lag, lag] = True
    return np.where(keep, c, 0.0)


def white_autocov(sigma_n: float, lag: int = 3) -> np.ndarray:
    """The autocovariance of white noise of σ_n in the layout of :func:`noise_autocov`."""
    c = np.zeros((2 * lag + 1, 2 * lag + 1))
    c[lag, lag] = float(sigma_n) ** 2
    return c


def corner_covariance(influence, sigma_res, acov, presmooth: float = 0.7, dof=None,
                      pool: bool = True, kernel=None, terms=None) -> np.ndarray:
    """Corner covariances ``(N, 2, 2)`` px² from the influence maps ``(N, 2, S, S)`` of the
    refinement, its residual levels ``σ̂ (N,)``, their degrees of freedom ``dof (N,)`` and the noise
    autocovariance ``acov`` (see module); ``pool``: one misfit level for all N corners (their
    median: robust to a few misfitting corners), else per corner. ``kernel``: the refinement's
    1-D kernel from raw pixels to a residual's sample (``RefineResult.kernel``; default the
    pre-smoothing Gaussian of ``presmooth`` with the B-spline stencil). ``terms``: the two sums
    over the influence maps, ``(Σ_ij u_i u_jᵀ C(i − j), Σ_i u_i u_iᵀ)``, as the compiled
    refinement returns them (``RefineResult.noise_terms``); ``influence`` is then not read."""
    lag = (acov.shape[0] - 1) // 2
    if terms is not None:
        noise, q = (np.array(t, dtype=np.float64) for t in terms)
        return _combine(noise, q, sigma_res, acov, lag, presmooth, dof, pool, kernel)
    u = np.asarray(influence, dtype=np.float64)
    n, _, s, _ = u.shape
    q = np.einsum("nixy,njxy->nij", u, u)
    if _native is not None:           # the same sums in compiled code (cpp/python/_detect.cpp)
        noise = _native.acov_quadform(np.ascontiguousarray(u), np.ascontiguousarray(acov, dtype=np.float64))
    else:
        up = np.pad(u, ((0, 0), (0, 0), (lag, lag), (lag, lag)))
        noise = acov[lag, lag] * q
        for dy in range(0, lag + 1):
            for dx in range(-lag, lag + 1):
                if dy == 0 and dx <= 0:
                    continue
                # lags d and −d together (C(d) = C(−d)): Σ u_i u_{i+d}ᵀ plus its transpose
                a = 0.5 * (acov[lag + dy, lag + dx] + acov[lag - dy, lag - dx])
                if a != 0.0:
                    m = np.einsum("nixy,njxy->nij", u, up[:, :, lag + dy:lag + dy + s, lag + dx:lag + dx + s])
                    noise += a * (m + m.transpose(0, 2, 1))
    return _combine(noise, q, sigma_res, acov, lag, presmooth, dof, pool, kernel)


def _combine(noise, q, sigma_res, acov, lag, presmooth, dof, pool, kernel):
    """:func:`corner_covariance` from its noise and white terms ``(N, 2, 2)``."""
    from .refine import residual_kernel
    # a truncated autocovariance need not be positive definite: fall back to its lag-0 term
    bad = ~_surely_pd(noise)
    if bad.any():                       # the eigenvalue test where the cheap one is not sure
        ev = np.linalg.eigvalsh(np.where(np.isfinite(noise[bad]), noise[bad], 0.0))
        bad[bad] = ~(ev[:, 0] > 0)
    noise[bad] = acov[lag, lag] * q[bad]
    k = residual_kernel(presmooth) if kernel is None else np.asarray(kernel, dtype=np.float64)
    kk, k20 = _lag_weights(k, lag)
    s2n = float(np.sum(acov * np.outer(kk, kk)) / (k20 ** 2))
    # misfit: the excess of σ̂² over the noise's level beyond two standard errors of chance
    # (σ̂² ~ σ̂_n² χ²_ν / ν has the standard deviation σ̂_n² √(2/ν))
    chance = 0.0 if dof is None else 2.0 * s2n * np.sqrt(2.0 / np.maximum(np.asarray(dof, float), 1.0))
    excess = np.maximum(np.asarray(sigma_res, dtype=np.float64) ** 2 - s2n - chance, 0.0)
    if pool and np.isfinite(excess).any():
        # one misfit level for the image: a corner's own σ̂² scatters by ±√(2/ν) (≈ 20 %), and the
        # misfit that moves a corner (aliasing, JPEG, defocus) is a property of the imaging
        excess = np.full_like(excess, np.nanmedian(excess))
    return noise + excess[:, None, None] * q


def _surely_pd(m):
    """``(N,)`` bool: 2×2 symmetric matrices ``m (N, 2, 2)`` (lower triangle, as eigvalsh
    reads them) that are positive definite with a margin no rounding of an eigenvalue solver
    can cross: ``a > 0`` and ``a d − c² > 10⁻⁶ (a + d)²`` give ``λ_min > 10⁻⁶ (a + d)``.
    False for the rest (NaN included), which need the eigenvalue test."""
    a, c, d = m[:, 0, 0], m[:, 1, 0], m[:, 1, 1]
    with np.errstate(invalid="ignore"):
        return (a > 0) & (a * d - c * c > 1e-6 * (a + d) ** 2)


_LAG_W: dict = {}


def _lag_weights(k, lag):
    """The residual kernel's autocorrelation ``K(d)`` at lags ``-lag..lag`` (zero beyond its
    reach) and ``K(0)``, for :func:`_combine` (cached per kernel and lag: the same values)."""
    key = (k.tobytes(), lag)
    out = _LAG_W.get(key)
    if out is None:
        k2 = np.convolve(k, k)
        r2 = (len(k2) - 1) // 2
        kk = np.array([k2[r2 + d] if abs(d) <= r2 else 0.0 for d in range(-lag, lag + 1)])
        kk.flags.writeable = False
        out = memo.store(_LAG_W, key, (kk, float(k2[r2])))
    return out


def structure_tensor(gx: np.ndarray, gy: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``N = Σ w [gx², gx gy; gx gy, gy²]`` over the last axis; broadcasts ``(..., K) -> (..., 2, 2)``."""
    a = np.sum(w * gx * gx, -1)
    b = np.sum(w * gx * gy, -1)
    c = np.sum(w * gy * gy, -1)
    return np.stack([np.stack([a, b], -1), np.stack([b, c], -1)], -2)


def forstner_cov(gx, gy, w, sigma_n) -> np.ndarray:
    """Förstner's point covariance ``σ_n² N⁻¹`` (px²) from gradients over a window (last axis)."""
    n = structure_tensor(np.asarray(gx, float), np.asarray(gy, float), np.asarray(w, float))
    return np.asarray(sigma_n, float)[..., None, None] ** 2 * np.linalg.inv(n)


def mahalanobis2(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis lengths ``eᵀ C⁻¹ e`` for ``(N, 2)`` errors and ``(N, 2, 2)`` covariances."""
    return np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)



def blob_autocov(image, flat, lag: int = 3, min_pixels: int = 9) -> np.ndarray | None:
    """Noise autocovariance ``C (2L+1, 2L+1)`` from small flat blobs (the interiors of small
    squares), unbiased by moment matching; None when fewer than 500 flat pixels in blobs of at
    least ``min_pixels`` or the lag-0 term is not positive.

    Each connected blob of ``flat`` (bool mask, 4-connected) loses its own mean,
    ``e = P v`` with ``P = I − 11ᵀ/N``, so ``E[e eᵀ] = P C P`` — linear in the lag values
    ``c_d`` (``C(d) = C(−d)``). The products ``Σ e_i e_j`` over each blob's pixel pairs at lag d
    are matched to their expectations by least squares over the lags: with ``M_d`` the pair
    indicator of lag ±d and ``R_d = M_d 1`` its per-pixel counts, ``Σ_ij (M_d)_ij (P M_k P)_ij =
    δ_dk ΣR_d − (2/N) R_dᵀR_k + ΣR_d ΣR_k / N²``. Exact for stationary noise on a constant
    plateau; the box mean of :func:`noise_autocov` (first-order add-back) is not, for blobs of a
    few dozen pixels."""
    import cv2
    f = np.asarray(image, dtype=np.float64)
    nlab, lab = cv2.connectedComponents(np.asarray(flat, np.uint8), connectivity=4)
    size = np.bincount(lab.ravel(), minlength=nlab).astype(np.float64)
    keep = size >= min_pixels
    keep[0] = False
    lab = np.where(keep[lab], lab, 0)
    on = lab > 0
    if int(np.count_nonzero(on)) < 500:
        return None
    mean = np.bincount(lab.ravel(), weights=f.ravel(), minlength=nlab) / np.maximum(size, 1.0)
    e = np.where(on, f - mean[lab], 0.0)
    lags = [(dy, dx) for dy in range(0, lag + 1) for dx in range(-lag, lag + 1) if dy > 0 or dx >= 0]
    lp = np.pad(lab, lag)
    ep = np.pad(e, lag)
    iy, ix = np.nonzero(on)
    b = lab[iy, ix]
    e0 = e[iy, ix]
    r = np.zeros((len(iy), len(lags)))               # per flat pixel: partners at lag ±d
    emp = np.zeros(len(lags))
    for k, (dy, dx) in enumerate(lags):
        if dy == 0 and dx == 0:
            r[:, k] = 1.0
            emp[k] = float(np.sum(e0 * e0))
            continue
        for sgn in (1, -1):
            yy, xx = iy + lag + sgn * dy, ix + lag + sgn * dx
            same = lp[yy, xx] == b
            r[:, k] += same
            emp[k] += float(np.sum(e0[same] * ep[yy[same], xx[same]]))
    n = size[b]
    tot = np.zeros((nlab, len(lags)))
    np.add.at(tot, b, r)
    design = np.diag(tot.sum(0)) - np.einsum("p,pi,pj->ij", 2.0 / n, r, r)
    nb = size[keep]
    tb = tot[keep]
    design += np.einsum("b,bi,bj->ij", 1.0 / nb ** 2, tb, tb)
    coef, *_ = np.linalg.lstsq(design, emp, rcond=None)
    c = np.zeros((2 * lag + 1, 2 * lag + 1))
    for (dy, dx), v in zip(lags, coef):
        c[lag + dy, lag + dx] = c[lag - dy, lag - dx] = v
    return c if c[lag, lag] > 0 else None


def small_square_autocov(image, region, lag: int = 3, near: int = 2) -> np.ndarray | None:
    """:func:`noise_autocov` for boards whose squares leave too few pixels ``L + 2`` px from
    every edge (catadioptric and fisheye images): flat pixels by the same gradient test within
    ``near`` px (shrinking to 0 until the blobs hold 500 pixels: the moment matching needs no
    margin for the lags, only a plateau), the autocovariance from their blobs by
    :func:`blob_autocov`; negative lags (chance, on few pixels) set to zero as there. None when
    even the unmargined blobs hold fewer than 500 pixels."""
    import cv2
    f = np.asarray(image, dtype=np.float64)
    reg = np.asarray(region, bool)
    if np.count_nonzero(reg) < 500:
        return None
    gy, gx = np.gradient(cv2.GaussianBlur(f, (0, 0), 1.5))
    g = np.hypot(gx, gy).astype(np.float32)
    thr = 0.1 * float(np.percentile(g[reg], 99))
    for m in range(near, -1, -1):          # the margin shrinks until the blobs hold enough pixels
        gmax = cv2.dilate(g, np.ones((2 * m + 1, 2 * m + 1), np.uint8)) if m > 0 else g
        c = blob_autocov(f, reg & (gmax < thr), lag)
        if c is not None:
            break
    if c is None:
        return None
    keep = c > 0
    keep[lag, lag] = True
    return np.where(keep, c, 0.0)
