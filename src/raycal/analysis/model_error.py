"""Is this model good enough for this lens? A test of the residual field for systematic structure.

A camera model that fits leaves residuals that are noise: their mean is zero everywhere in the
image. A model that cannot represent the lens leaves a smooth error field — the same at the same
image position in every view. The test pools the residuals of all views in cells of the image
(``grid`` cells; cells with fewer than ``min_count`` points are left out) and asks, by a one-way
analysis of variance, whether the cell means differ from zero more than the scatter within the
cells allows:

    F = [Σ_c n_c |m̄_c|² / (2C)] / [Σ_i |r_i − m̄_c(i)|² / (2(N − C))]  ~  F(2C, 2(N − C))

(``N`` points in ``C`` cells, 2 coordinates each). When the observations give covariances the
residuals are whitened by them and the noise level is known: the statistic is then
``Σ_c n_c |m̄_c|² ~ χ²(2C)``, which a smooth error field raises even where it also inflates the
within-cell scatter; without covariances the within-cell scatter estimates the noise (the F-test
above). The fitted parameters absorb part of any structure, which makes either test conservative
for a model that fits.

``systematic_px`` estimates the per-point RMS of the systematic field in pixels — the between-cell
sum of squares less what noise alone would contribute — so the verdict reads "this model leaves
about X px of systematic error here".
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

ALPHA = 0.05


def _whiten(r, cov):
    if cov is None:
        return r
    L = np.linalg.cholesky(cov)
    return np.linalg.solve(L, r[..., None])[..., 0]


def model_error(result, alpha: float = ALPHA, grid=(8, 6), min_count: int = 5) -> dict:
    """The model-error test of a :class:`~raycal.calibrate.result.CalibrationResult` (inlier
    residuals of every used view): ``{"p_value", "systematic_px", "verdict": "fits" |
    "systematic", "F", "dof", "cells", "points"}``."""
    obs = result.observations
    if obs is None:
        raise InputError("model-error test: the calibration result carries no observations")
    w, h = obs.image_size
    q, r, rw, tr = [], [], [], []
    known = all(v.cov_px is not None for v in obs.views)
    for v, res, inl in zip(obs.views, result.residuals, result.inliers):
        ok = np.asarray(inl, bool) & np.all(np.isfinite(res), axis=1)
        if not ok.any():
            continue
        q.append(np.asarray(v.pixels)[ok])
        r.append(res[ok])
        rw.append(_whiten(res[ok], None if v.cov_px is None else np.asarray(v.cov_px)[ok]))
        tr.append(np.zeros(ok.sum()) if v.cov_px is None else np.trace(np.asarray(v.cov_px)[ok], axis1=1, axis2=2))
    if not q:
        raise InputError("model-error test: no residuals to test")
    q, r, rw, tr = np.concatenate(q), np.concatenate(r), np.concatenate(rw), np.concatenate(tr)
    gx, gy = grid
    cx = np.clip((q[:, 0] + 0.5) / w * gx, 0, gx - 1e-9).astype(int)
    cy = np.clip((q[:, 1] + 0.5) / h * gy, 0, gy - 1e-9).astype(int)
    cell = cy * gx + cx
    counts = np.bincount(cell, minlength=gx * gy)
    keep = counts[cell] >= min_count
    cell, r, rw, tr = cell[keep], r[keep], rw[keep], tr[keep]
    used = np.unique(cell)
    C, N = len(used), len(cell)
    if C < 2 or N - C < 2:
        raise InputError(f"model-error test: too few points per image cell ({N} points in {C} "
                         f"cells of ≥ {min_count}); the test needs observations over the image")
    idx = np.searchsorted(used, cell)
    n_c = np.bincount(idx).astype(float)

    def sums(x):
        m = np.stack([np.bincount(idx, x[:, k]) for k in range(2)], -1) / n_c[:, None]
        return float(np.sum(n_c[:, None] * m ** 2)), float(np.sum((x - m[idx]) ** 2))
    ssb, ssw = sums(rw)
    d1, d2 = 2 * C, 2 * (N - C)
    from scipy.stats import chi2, f as fdist
    if known:          # whitened by the given covariances: the noise level is known, χ²(2C)
        F = ssb / d1
        p = float(chi2.sf(ssb, d1))
    else:              # the within-cell scatter estimates it: F(2C, 2(N − C))
        F = (ssb / d1) / (ssw / d2) if ssw > 0 else np.inf
        p = float(fdist.sf(F, d1, d2)) if np.isfinite(F) else 0.0
    ssb_px, ssw_px = sums(r)
    # what noise alone puts into the between-cell sum: Σ_c mean tr Σ_i over the cell (known
    # covariances), else 2C × the within-cell variance per coordinate
    noise_b = float(np.sum(np.bincount(idx, tr) / n_c)) if known else d1 * ssw_px / d2
    systematic = float(np.sqrt(max(0.0, ssb_px - noise_b) / N))
    return {"p_value": p, "systematic_px": systematic,
            "verdict": "fits" if p >= alpha else "systematic", "F": float(F), "dof": [d1, d2],
            "cells": C, "points": N, "alpha": alpha}
