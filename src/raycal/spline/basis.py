"""B-spline basis functions on clamped knot vectors (000 §2.3; Piegl & Tiller, *The NURBS Book*).

* :func:`uniform_clamped_knots` — (2.3.3) with uniform interior knots (2.3.21):
  ``t = [0]*(p+1) + [j/(n_c - p) for j = 1 … n_c-p-1] + [1]*(p+1)`` for ``n_c`` control points.
* :func:`uniform_parameters` — the data parameters ``ū_k = k/(n_q - 1)`` (2.3.20).
* :func:`find_span` — the knot span ``t_s ≤ u < t_{s+1}`` (the last span is closed, L628).
* :func:`ders_basis` — the ``p+1`` non-zero basis functions and their derivatives up to order
  ``nder`` at ``u`` (P&T algorithm A2.3; this is the correct form of the derivative recursion,
  the thesis's (2.3.7) has a sign typo: ``N' = p (N_{i,p-1}/(t_{i+p}-t_i) − N_{i+1,p-1}/(t_{i+p+1}-t_{i+1}))``,
  with 0/0 := 0).
* :func:`design_matrix` — the dense collocation matrix ``A[k, i] = N_i^{(der)}(u_k)`` (2.3.22).

Everything is vectorised over the parameter array ``u`` (any shape); valid domain ``u ∈ [0, 1]``
(values outside are clamped to the end spans, i.e. the polynomial pieces are extrapolated).
"""
from __future__ import annotations

import math

import numpy as np


def uniform_clamped_knots(n_ctrl: int, p: int = 3) -> np.ndarray:
    """Clamped knot vector on ``[0, 1]`` with uniform interior knots, ``n_ctrl + p + 1`` entries."""
    if n_ctrl < p + 1:
        raise ValueError(f"need at least p+1 = {p + 1} control points, got {n_ctrl}")
    inner = np.arange(1, n_ctrl - p) / (n_ctrl - p)
    return np.concatenate([np.zeros(p + 1), inner, np.ones(p + 1)])


def uniform_parameters(n_data: int) -> np.ndarray:
    """Uniform data parameters ``k / (n_data - 1)``, (2.3.20)."""
    return np.linspace(0.0, 1.0, n_data)


def n_ctrl_of(knots, p: int = 3) -> int:
    return len(knots) - p - 1


def find_span(u, knots, p: int = 3) -> np.ndarray:
    """Index ``s`` with ``t_s ≤ u < t_{s+1}``, in ``[p, n_ctrl - 1]`` (last span closed)."""
    knots = np.asarray(knots, dtype=np.float64)
    n = n_ctrl_of(knots, p)
    s = np.searchsorted(knots, np.asarray(u, dtype=np.float64), side="right") - 1
    return np.clip(s, p, n - 1)


def ders_basis(u, knots, p: int = 3, nder: int = 0):
    """Non-zero basis functions and derivatives at ``u``.

    Returns ``(span, D)``: ``span`` the knot span per parameter (shape of ``u``) and ``D`` of shape
    ``u.shape + (nder + 1, p + 1)`` with ``D[..., k, r] = d^k N_{span-p+r, p}(u) / du^k``.
    """
    knots = np.asarray(knots, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    shape = u.shape
    u = u.reshape(-1)
    span = find_span(u, knots, p)
    N = u.size
    ndu = np.zeros((p + 1, p + 1, N))
    ndu[0, 0] = 1.0
    left = np.zeros((p + 1, N))
    right = np.zeros((p + 1, N))
    for j in range(1, p + 1):
        left[j] = u - knots[span + 1 - j]
        right[j] = knots[span + j] - u
        saved = np.zeros(N)
        for r in range(j):
            ndu[j, r] = right[r + 1] + left[j - r]
            temp = ndu[r, j - 1] / ndu[j, r]
            ndu[r, j] = saved + right[r + 1] * temp
            saved = left[j - r] * temp
        ndu[j, j] = saved
    ders = np.zeros((nder + 1, p + 1, N))
    ders[0] = ndu[:, p]
    for r in range(p + 1):
        a = np.zeros((2, p + 1, N))
        a[0, 0] = 1.0
        s1, s2 = 0, 1
        for k in range(1, nder + 1):
            d = np.zeros(N)
            rk, pk = r - k, p - k
            if r >= k:
                a[s2, 0] = a[s1, 0] / ndu[pk + 1, rk]
                d = a[s2, 0] * ndu[rk, pk]
            j1 = 1 if rk >= -1 else -rk
            j2 = k - 1 if r - 1 <= pk else p - r
            for j in range(j1, j2 + 1):
                a[s2, j] = (a[s1, j] - a[s1, j - 1]) / ndu[pk + 1, rk + j]
                d = d + a[s2, j] * ndu[rk + j, pk]
            if r <= pk:
                a[s2, k] = -a[s1, k - 1] / ndu[pk + 1, r]
                d = d + a[s2, k] * ndu[r, pk]
            ders[k, r] = d
            s1, s2 = s2, s1
    for k in range(1, nder + 1):
        ders[k] *= math.factorial(p) / math.factorial(p - k) if k <= p else 0.0
    ders = np.moveaxis(ders, -1, 0)            # (N, nder+1, p+1)
    return span.reshape(shape), ders.reshape(shape + (nder + 1, p + 1))


def design_matrix(u, knots, p: int = 3, der: int = 0) -> np.ndarray:
    """Dense ``(len(u), n_ctrl)`` matrix of the ``der``-th derivative of every basis function."""
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    n = n_ctrl_of(knots, p)
    span, D = ders_basis(u, knots, p, der)
    A = np.zeros((u.size, n))
    rows = np.repeat(np.arange(u.size), p + 1)
    cols = (span[:, None] - p + np.arange(p + 1)[None, :]).reshape(-1)
    A[rows, cols] = D[:, der, :].reshape(-1)
    return A
