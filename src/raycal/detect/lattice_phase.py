"""Corner error locked to a two-pixel lattice (Bayer demosaicing), measured on the board's grid.

A colour sensor samples each channel on a two-pixel lattice; the demosaiced (and grey-converted)
image is therefore not shift-invariant by one pixel, and a point-symmetric corner fit errs by a
periodic function of the corner's position modulo 2 px, ``b_a(c) = β_s sin(π c_a) + β_c cos(π
c_a)`` per coordinate a (to first order in the lattice's harmonic). Along an edge tilted against
the pixel axes the lattice phase runs through its cycle within the window and the error averages
out; along an edge within a few degrees of an axis it adds up over the whole edge. The corner's
own residuals cannot show it (it repeats identically on both sides of the junction), so the
misfit term of :func:`.covariance.corner_covariance`, propagated as white noise, understates it
(rendered Bayer boards within 1° of the axes: mean squared Mahalanobis error 4–22,
``tests/test_corner_covariance.py::test_bayer_axis_aligned_mahalanobis``; the OpenCV sample
images left01 / left04 / left12 with edges < 3° off the axes: second differences of the
calibration residuals 2.1–2.9× the prediction, their residuals alternating with floor(c) mod 2).

What the grid shows: the detected corners of one image are a smooth function of the board
indices (perspective, distortion: a polynomial of total degree ≤ 5 in the normalised indices)
plus the lattice term plus independent errors (detection, printing). :func:`lattice_phase_variance`
fits both by least squares per coordinate; where the two lattice coefficients are significant
(F test, ``alpha``) their mean square over the phase, less the estimate's own variance,
``(|β̂|² − tr Cov β̂)/2``, is that coordinate's added variance for every corner of the image.
No lattice term: zero (a tilted board, a monochrome sensor, too few corners) — and zero where
the smooth model does not describe the grid (its residuals correlated between neighbouring
corners along the rows or the columns beyond three standard errors, as on strongly curved
catadioptric boards): a structured remainder would read as a lattice term by chance, the F
test assuming independent errors.
"""
from __future__ import annotations

import numpy as np

from . import memo


def lattice_phase_variance(px, ok, alpha: float = 0.01, degree: int = 5) -> np.ndarray:
    """Added variance ``(rows, cols, 2)`` px² per coordinate for a grid of corners ``px (rows,
    cols, 2)`` (``ok (rows, cols)`` bool: usable corners); see the module docstring. Zero where
    the lattice term is not significant at ``alpha`` or fewer than 12 residual degrees of
    freedom remain."""
    from scipy.special import fdtrc
    px = np.asarray(px, dtype=np.float64)
    rows, cols = px.shape[:2]
    out = np.zeros((rows, cols, 2))
    m = np.asarray(ok, bool) & np.all(np.isfinite(px), -1)
    qb = _smooth_basis(m, degree)
    if qb is None:
        return out
    dof = int(m.sum()) - qb.shape[1] - 2
    if dof < 12:
        return out
    for a in range(2):
        y = px[..., a][m]
        r0 = y - qb @ (qb.T @ y)
        if _neighbour_correlated(r0, m):
            continue                    # the smooth model does not describe this grid
        # the lattice columns orthogonalised against the smooth model: the nested F test and
        # the coefficients' covariance from their 2×2 normal matrix
        h = np.stack([np.sin(np.pi * y), np.cos(np.pi * y)], 1)
        h = h - qb @ (qb.T @ h)
        n2 = h.T @ h
        if not np.linalg.det(n2) > 1e-24 * np.trace(n2) ** 2:   # cond(n2) < ~1e12
            continue
        n2i = np.linalg.inv(n2)
        beta = n2i @ (h.T @ r0)
        rss0 = float(r0 @ r0)
        rss1 = rss0 - float(beta @ (h.T @ r0))
        s2 = rss1 / dof
        if not s2 > 0:
            continue
        F = 0.5 * (rss0 - rss1) / s2
        if not fdtrc(2, dof, F) < alpha:
            continue
        out[..., a] = max(0.0, 0.5 * (float(beta @ beta) - s2 * float(np.trace(n2i))))
    return out


_BASES: dict = {}          # (mask, degree) -> basis: one board's grids share it from image to image


def _smooth_basis(m, degree):
    """Orthonormal basis ``(K, q)`` of the smooth model (monomials ``u^a v^b``, ``a + b ≤
    degree``, in the normalised indices) on the usable corners ``m (rows, cols)``; None when the
    grid is too small for any. Cached per mask: the same arrays as computed afresh."""
    key = (m.shape, m.tobytes(), degree)
    hit = _BASES.get(key, _BASES)           # one lookup (another thread may evict meanwhile)
    if hit is not _BASES:
        return hit
    rows, cols = m.shape
    jj, ii = np.nonzero(m)
    u = (ii - (cols - 1) / 2) / max(cols - 1, 1)
    v = (jj - (rows - 1) / 2) / max(rows - 1, 1)
    pa, pb = np.meshgrid(np.arange(min(degree, cols - 2)), np.arange(min(degree, rows - 2)),
                         indexing="ij")
    keep = (pa + pb <= degree).ravel()
    qb = None
    if keep.any():
        base = (u[:, None] ** pa.ravel()[keep]) * (v[:, None] ** pb.ravel()[keep])
        qb = np.linalg.qr(base)[0]
        qb.flags.writeable = False
    return memo.store(_BASES, key, qb)


def _neighbour_correlated(r, mask) -> bool:
    """Are the residuals ``r`` (of the grid's usable corners ``mask``) correlated between
    neighbouring corners along the rows or along the columns beyond three standard errors
    (1/√pairs)?"""
    g = np.full(mask.shape, np.nan)
    g[mask] = r
    ms = float(np.mean(r * r))
    for a, b in ((g[:, :-1], g[:, 1:]), (g[:-1], g[1:])):
        prod = (a * b)[np.isfinite(a * b)]
        if prod.size >= 10 and np.mean(prod) / ms > 3.0 / np.sqrt(prod.size):
            return True
    return False
