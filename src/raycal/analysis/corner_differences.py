"""Second differences of a calibration's residuals along the board's rows and columns.

A second difference ``r[i-1] − 2 r[i] + r[i+1]`` of neighbouring corners' residuals cancels any
field that is linear over three corners (lens-model error, board warp, a shared pose error), so
what is left is the corner-to-corner part of the error: a lens-model-free check of the
detector's per-corner covariances. For independent errors its covariance is
``C[i-1] + 4 C[i] + C[i+1]``; ``rms_ratio`` (measured RMS over predicted) is then 1, and
``var_ratio`` = Var(d2)/Var(d1) = 3 (6σ²/2σ²); below 3, neighbouring errors are positively
correlated.
"""
from __future__ import annotations

import numpy as np


def _view_sums(v, r, inl, cols, rows):
    """One view's ``(Σ|d2|², Σ tr Cov(d2), Σ|d2|², n2, Σ|d1|², n1)`` along rows and columns."""
    rr = np.full((rows * cols, 2), np.nan)
    cc = np.full((rows * cols, 2, 2), np.nan)
    rr[v.ids] = np.where(np.asarray(inl, bool)[:, None], r, np.nan)
    cc[v.ids] = v.cov_px
    rr, cc = rr.reshape(rows, cols, 2), cc.reshape(rows, cols, 2, 2)
    num = den = a1 = a2 = 0.0
    n1 = n2 = 0
    for g, c in ((rr, cc), (rr.transpose(1, 0, 2), cc.transpose(1, 0, 2, 3))):
        x2 = g[:, :-2] - 2 * g[:, 1:-1] + g[:, 2:]
        c2 = c[:, :-2] + 4 * c[:, 1:-1] + c[:, 2:]
        x1 = g[:, 1:] - g[:, :-1]
        ok2, ok1 = np.all(np.isfinite(x2), -1), np.all(np.isfinite(x1), -1)
        num += np.sum(x2[ok2] ** 2)
        den += np.sum(np.trace(c2[ok2], axis1=1, axis2=2))
        a2, n2 = a2 + np.sum(x2[ok2] ** 2), n2 + ok2.sum()
        a1, n1 = a1 + np.sum(x1[ok1] ** 2), n1 + ok1.sum()
    return np.array([num, den, a2, n2, a1, n1], dtype=np.float64)


def _grid_size(obs):
    t = next(iter(obs.targets.values()))
    return int(t.extra["cols"]), int(t.extra["rows"])


def second_differences(obs, result):
    """``(rms_ratio, var_ratio)`` over every view of a grid board (target ``extra`` ``cols`` and
    ``rows``) with per-corner ``cov_px``; rejected points count as missing."""
    cols, rows = _grid_size(obs)
    num, den, a2, n2, a1, n1 = sum(_view_sums(v, r, inl, cols, rows)
                                   for v, r, inl in zip(obs.views, result.residuals, result.inliers))
    if n2 == 0 or den <= 0:
        raise ValueError("second differences: no three neighbouring corners with covariances")
    return float(np.sqrt(num / den)), float((a2 / n2) / (a1 / n1))


def view_ratios(obs, result) -> list[float]:
    """:func:`second_differences`' ``rms_ratio`` per view (NaN: no three neighbouring corners)."""
    cols, rows = _grid_size(obs)
    out = []
    for v, r, inl in zip(obs.views, result.residuals, result.inliers):
        num, den = _view_sums(v, r, inl, cols, rows)[:2]
        out.append(float(np.sqrt(num / den)) if den > 0 else float("nan"))
    return out
