"""Robust losses for iteratively reweighted least squares.

A loss acts on the squared norm ``s = |W r|² / σ̂²`` of one whitened residual group (one observed
point, i.e. a 2-vector), in units of the current noise scale ``σ̂``; the cost of a group is
``σ̂² ρ(s)`` and its IRLS weight ``ρ'(s)``:

* ``"linear"`` (plain least squares): ``ρ(s) = s``, weight 1.
* ``"huber"``: ``ρ(s) = s`` for ``s ≤ c²``, ``2 c √s − c²`` beyond; weight ``min(1, c/√s)``.
* ``"cauchy"``: ``ρ(s) = c² log(1 + s/c²)``; weight ``1 / (1 + s/c²)``.

``c`` is the loss scale in σ units (default 2: a 2-D Gaussian point lies beyond 2σ with
probability e⁻² ≈ 13.5 %).
"""
from __future__ import annotations

import numpy as np

LOSSES = ("linear", "huber", "cauchy")


def rho(s: np.ndarray, kind: str, c: float) -> np.ndarray:
    s = np.asarray(s, dtype=np.float64)
    if kind == "linear":
        return s
    if kind == "huber":
        rs = np.sqrt(s)
        return np.where(rs <= c, s, 2.0 * c * rs - c * c)
    if kind == "cauchy":
        return c * c * np.log1p(s / (c * c))
    raise ValueError(f"unknown loss {kind!r}; use one of {LOSSES}")


def weight(s: np.ndarray, kind: str, c: float) -> np.ndarray:
    """IRLS weight ``ρ'(s)``."""
    s = np.asarray(s, dtype=np.float64)
    if kind == "linear":
        return np.ones_like(s)
    if kind == "huber":
        rs = np.sqrt(s)
        return np.where(rs <= c, 1.0, c / np.maximum(rs, 1e-300))
    if kind == "cauchy":
        return 1.0 / (1.0 + s / (c * c))
    raise ValueError(f"unknown loss {kind!r}; use one of {LOSSES}")


def robust_sigma(norms: np.ndarray, dim: int = 2) -> float:
    """Noise σ from residual norms of ``dim``-vectors by the median (robust to outliers).

    For isotropic Gaussian noise of σ per coordinate, ``|r|`` follows a χ distribution with
    ``dim`` degrees of freedom; its median is ``σ √(χ²_dim⁻¹(½))`` (√(2 ln 2) = 1.1774 for 2-D)."""
    norms = np.asarray(norms, dtype=np.float64)
    norms = norms[np.isfinite(norms)]
    if norms.size == 0:
        return 1.0
    return float(_median(norms) / np.sqrt(chi2_quantile(0.5, dim)))


def _median(x):
    """``np.median`` of a finite 1-D array (the middle order statistic, or the mean of the
    two: the same value) without its generic axis and NaN handling, which cost more than the
    partition on the few hundred norms of a calibration's rounds."""
    n = x.size
    h = n // 2
    if n % 2:
        return np.partition(x, h)[h]
    v = np.partition(x, [h - 1, h])
    return (v[h - 1] + v[h]) / 2.0


def chi2_quantile(p: float, dim: int) -> float:
    """``χ²_dim⁻¹(p)``; closed form ``−2 ln(1 − p)`` for ``dim = 2`` (no scipy.stats import)."""
    if dim == 2:
        return float(-2.0 * np.log1p(-p))
    from scipy.stats import chi2
    return float(chi2.ppf(p, dim))
