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

Förstner covariance
    For a point located by least-squares matching of the intensities in a window W, the first-order
    covariance is ``σ_n² · N⁻¹`` with the structure tensor ``N = Σ_W w ∇I ∇Iᵀ`` (Förstner & Gülch
    1987). :func:`forstner_cov` evaluates it. The chessboard refinement in :mod:`.refine` does better
    than this textbook formula: it propagates the pixel noise through its own estimator exactly (to
    first order), which accounts for interpolation and for the window weights.
"""
from __future__ import annotations

import numpy as np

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
