"""Safeguarded Newton for monotonic 1-D maps, vectorised over arrays.

Solves ``f(x) = target`` for an increasing ``f`` on a bracket ``[0, hi]``: Newton steps that leave
the current bracket (or are not finite) are replaced by bisection, so it always converges where a
root exists. Used by the radial inverses of the Brown family and Kannala–Brandt.
"""
from __future__ import annotations

import numpy as np


def bracketed_newton(fd, target, start, ok, hi, iters: int, rtol: float) -> np.ndarray:
    """``fd(x) -> (f(x), f'(x))``; ``target``, ``start`` arrays; ``ok`` mask of solvable entries;
    ``hi`` the upper end of the bracket (scalar or array). Stops when every solvable step is below
    ``rtol * (1 + x)``; returns ``x`` (unsolvable entries are left as they are)."""
    lo = np.zeros_like(target)
    hi = np.broadcast_to(np.asarray(hi, dtype=np.float64), target.shape).copy()
    x = start
    for _ in range(iters):
        f, df = fd(x)
        f = f - target
        lo = np.where(f < 0, x, lo)
        hi = np.where(f > 0, x, hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = x - f / df
        out = ~((xn > lo) & (xn < hi)) | ~np.isfinite(xn)
        xn = np.where(out, 0.5 * (lo + hi), xn)
        done = np.abs(xn - x) <= rtol * (1 + x)
        x = xn
        if np.all(done | ~ok):
            break
    return x
