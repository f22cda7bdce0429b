"""Sub-pixel refinement of chessboard corners (X-junctions) by point symmetry, with covariance.

Model
    Around an X-junction ``c`` the image of a chessboard is point-symmetric to first order: a
    perspective (or any smooth) mapping is locally affine, an affine image of the four squares meeting
    at a corner is symmetric under the 180° rotation about the corner, and both the optics blur and
    the pixel integration (symmetric kernels) keep that symmetry. So ``I(c + δ) = I(c − δ)`` for all
    offsets ``δ`` in a window, whatever the angles of the two edge lines, their contrast or the blur.
    (Curvature of the edges by strong distortion breaks the symmetry only at second order in the
    window radius; the window is therefore scaled to the local square size.)

Estimator
    For integer pixels ``p_k`` in a window around the current estimate, with ``δ_k = p_k − c``,

        r_k(c) = I(p_k) − Ĩ(2c − p_k),      ĉ = argmin_c Σ_k w_k r_k(c)²,

    ``Ĩ`` the bilinear interpolation of the image and ``w_k = (1 − |δ_k|²/R²)²`` (biweight, ``R`` the
    window radius). Gauss–Newton with ``∂r_k/∂c = −2 ∇Ĩ(2c − p_k)``.

Covariance
    The estimate is a function of the pixel values; to first order
    ``dĉ = −M⁻¹ Σ_k w_k J_k dr_k`` with ``M = Σ w_k J_k J_kᵀ`` and
    ``dr_k = dI(p_k) − Σ_j b_kj dI(q_kj)`` (``b_kj`` the bilinear weights of the four pixels ``q_kj``
    around ``2c − p_k``). Collecting the coefficient vector ``B_i`` (2-vector) of every pixel ``i``,
    independent pixel noise of variance ``σ_n²`` gives

        Cov(ĉ) = σ_n² · M⁻¹ (Σ_i B_i B_iᵀ) M⁻¹,

    which reduces to Förstner's ``σ_n² N⁻¹`` (structure tensor ``N``) for an ideal symmetric pattern
    without interpolation; ``σ_n`` comes from :func:`raycal.detect.covariance.noise_sigma`.
    The residuals also give an a-posteriori noise level
    ``σ̂² = Σ w_k r_k² / Σ w_k (1 + Σ_j b_kj²)``; where the symmetry model fails (a corner that is not
    an X-junction, occlusion, strong curvature) σ̂ exceeds σ_n and the covariance is inflated by
    ``max(1, σ̂²/σ_n²)`` so that it stays honest.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RefineResult:
    pixels: np.ndarray     # (N, 2)
    cov: np.ndarray        # (N, 2, 2) px²
    ok: np.ndarray         # (N,) bool: converged, inside the image, moved less than max_shift
    sigma_res: np.ndarray  # (N,) a-posteriori noise level from the symmetry residuals (grey levels)
    radius: np.ndarray     # (N,) window radius used (px)


def _bilinear(img, x, y):
    """Bilinear samples and the four (flat index, weight) pairs; points must be inside [0, W-1)×[0, H-1)."""
    h, w = img.shape
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    x0 = np.clip(x0, 0, w - 2)
    y0 = np.clip(y0, 0, h - 2)
    fx = x - x0
    fy = y - y0
    w00 = (1 - fx) * (1 - fy)
    w10 = fx * (1 - fy)
    w01 = (1 - fx) * fy
    w11 = fx * fy
    v = (w00 * img[y0, x0] + w10 * img[y0, x0 + 1] + w01 * img[y0 + 1, x0] + w11 * img[y0 + 1, x0 + 1])
    return v, x0, y0, (w00, w10, w01, w11)


def refine_symmetric(image, pixels, radius, *, sigma_n: float, max_iter: int = 30,
                     max_shift: float = 2.0, tol: float = 1e-5) -> RefineResult:
    """Refine X-junctions at ``pixels (N, 2)`` with per-corner window ``radius (N,)`` (px).

    ``image``: 2-D array (grey levels). Returns refined pixels and their covariance (see module).
    """
    img = np.asarray(image, dtype=np.float64)
    h, w = img.shape
    c = np.array(pixels, dtype=np.float64).reshape(-1, 2)
    n = len(c)
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,)).copy()
    rad = np.clip(rad, 1.5, None)
    rmax = int(np.ceil(rad.max())) if n else 2
    gy_img, gx_img = np.gradient(img)
    ky, kx = np.mgrid[-rmax:rmax + 1, -rmax:rmax + 1]
    kx = kx.ravel().astype(np.float64)
    ky = ky.ravel().astype(np.float64)
    c0 = c.copy()
    base = np.round(c)
    converged = np.zeros(n, bool)
    for _ in range(max_iter):
        px = base[:, 0:1] + kx
        py = base[:, 1:2] + ky
        dx = px - c[:, 0:1]
        dy = py - c[:, 1:2]
        qx = c[:, 0:1] - dx
        qy = c[:, 1:2] - dy
        d2 = (dx * dx + dy * dy) / rad[:, None] ** 2
        wt = np.clip(1.0 - d2, 0.0, None) ** 2
        inside = ((px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
                  & (qx >= 0) & (qx < w - 1) & (qy >= 0) & (qy < h - 1))
        wt = np.where(inside, wt, 0.0)
        pxi = np.clip(px, 0, w - 1).astype(np.int64)
        pyi = np.clip(py, 0, h - 1).astype(np.int64)
        qxc = np.clip(qx, 0, w - 1.000001)
        qyc = np.clip(qy, 0, h - 1.000001)
        iq, _, _, _ = _bilinear(img, qxc, qyc)
        gxq, _, _, _ = _bilinear(gx_img, qxc, qyc)
        gyq, _, _, _ = _bilinear(gy_img, qxc, qyc)
        r = img[pyi, pxi] - iq
        jx = -2.0 * gxq
        jy = -2.0 * gyq
        a = np.sum(wt * jx * jx, 1)
        b = np.sum(wt * jx * jy, 1)
        d = np.sum(wt * jy * jy, 1)
        ex = np.sum(wt * jx * r, 1)
        ey = np.sum(wt * jy * r, 1)
        det = a * d - b * b
        good = det > 1e-12 * np.maximum(a * d, 1e-300)
        det = np.where(good, det, 1.0)
        stepx = -(d * ex - b * ey) / det
        stepy = -(-b * ex + a * ey) / det
        stepx = np.where(good & ~converged, np.clip(stepx, -1.0, 1.0), 0.0)
        stepy = np.where(good & ~converged, np.clip(stepy, -1.0, 1.0), 0.0)
        c[:, 0] += stepx
        c[:, 1] += stepy
        converged |= good & (stepx * stepx + stepy * stepy < tol * tol)
        moved = np.abs(c - base).max(1) > 0.5
        base[moved] = np.round(c[moved])
        if converged.all():
            break
    # final evaluation at the solution: residuals, Jacobian, propagation matrix
    px = base[:, 0:1] + kx
    py = base[:, 1:2] + ky
    dx = px - c[:, 0:1]
    dy = py - c[:, 1:2]
    qx = c[:, 0:1] - dx
    qy = c[:, 1:2] - dy
    d2 = (dx * dx + dy * dy) / rad[:, None] ** 2
    wt = np.clip(1.0 - d2, 0.0, None) ** 2
    inside = ((px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
              & (qx >= 0) & (qx < w - 1) & (qy >= 0) & (qy < h - 1))
    wt = np.where(inside, wt, 0.0)
    pxi = np.clip(px, 0, w - 1).astype(np.int64)
    pyi = np.clip(py, 0, h - 1).astype(np.int64)
    qxc = np.clip(qx, 0, w - 1.000001)
    qyc = np.clip(qy, 0, h - 1.000001)
    iq, qx0, qy0, bw = _bilinear(img, qxc, qyc)
    gxq, _, _, _ = _bilinear(gx_img, qxc, qyc)
    gyq, _, _, _ = _bilinear(gy_img, qxc, qyc)
    r = img[pyi, pxi] - iq
    jx = -2.0 * gxq
    jy = -2.0 * gyq
    m = np.stack([np.stack([np.sum(wt * jx * jx, 1), np.sum(wt * jx * jy, 1)], -1),
                  np.stack([np.sum(wt * jx * jy, 1), np.sum(wt * jy * jy, 1)], -1)], -2)
    # pixel coefficient vectors B_i on a local patch around base
    side = 2 * rmax + 7
    off = rmax + 3
    npatch = side * side
    bcoef = np.zeros((n, npatch, 2))
    rows = np.repeat(np.arange(n), kx.size)

    def _acc(ix, iy, coef):
        li = (iy - base[:, 1:2].astype(np.int64) + off) * side + (ix - base[:, 0:1].astype(np.int64) + off)
        li = np.clip(li, 0, npatch - 1)
        np.add.at(bcoef[..., 0], (rows, li.ravel()), (coef * wt * jx).ravel())
        np.add.at(bcoef[..., 1], (rows, li.ravel()), (coef * wt * jy).ravel())

    _acc(pxi, pyi, 1.0)
    _acc(qx0, qy0, -bw[0])
    _acc(qx0 + 1, qy0, -bw[1])
    _acc(qx0, qy0 + 1, -bw[2])
    _acc(qx0 + 1, qy0 + 1, -bw[3])
    bbt = np.einsum("npi,npj->nij", bcoef, bcoef)
    ok = converged & (np.linalg.det(m) > 0) & (np.abs(c - c0).max(1) <= max_shift)
    ok &= (c[:, 0] >= 0) & (c[:, 0] <= w - 1) & (c[:, 1] >= 0) & (c[:, 1] <= h - 1)
    minv = np.linalg.inv(np.where(ok[:, None, None], m, np.eye(2)))
    cov = minv @ bbt @ minv
    bsq = sum(b_ * b_ for b_ in bw)
    denom = np.sum(wt * (1.0 + bsq), 1)
    sres = np.sqrt(np.sum(wt * r * r, 1) / np.maximum(denom, 1e-300))
    scale = np.maximum(sigma_n ** 2, sres ** 2)
    cov = cov * scale[:, None, None]
    cov = np.where(ok[:, None, None], cov, np.nan)
    return RefineResult(c, cov, ok, sres, rad)


def xjunction_ok(image, pixels, radius, *, sigma_n: float, n_angles: int = 48) -> np.ndarray:
    """Is each point an X-junction? ``(N,) bool``.

    The intensity on a ring of radius ``0.6 R`` around the point, classified dark/bright at the
    midpoint of its range, must change class exactly four times (two dark and two bright sectors)
    and the range must exceed ``10 σ_n``. A square's centre, an edge point or a blob (all of which the
    point-symmetry estimator can also converge to) fail.
    """
    img = np.asarray(image, dtype=np.float64)
    h, w = img.shape
    c = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(c),))
    t = np.linspace(0, 2 * np.pi, n_angles, endpoint=False)
    rho = np.maximum(0.6 * rad, 1.5)[:, None]
    x = c[:, 0:1] + rho * np.cos(t)
    y = c[:, 1:2] + rho * np.sin(t)
    inside = np.all((x >= 0) & (x < w - 1) & (y >= 0) & (y < h - 1), 1)
    v, _, _, _ = _bilinear(img, np.clip(x, 0, w - 1.000001), np.clip(y, 0, h - 1.000001))
    lo, hi = v.min(1), v.max(1)
    cls = v > 0.5 * (lo + hi)[:, None]
    changes = np.sum(cls != np.roll(cls, 1, axis=1), 1)
    return inside & (changes == 4) & (hi - lo > 10.0 * sigma_n)
