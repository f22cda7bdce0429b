"""A planar target's per-view flex: its out-of-plane shape in one view (the ``flex`` of
:mod:`raycal.calibrate.flex`).

The board's points ``P`` get their normalised in-plane coordinates ``(x_r, y_r) ∈ [−1, 1]²``
over the board's extent (as :mod:`raycal.targets.warp`), and the flexed points are::

    X = P + Σ_(a+b = 2 … degree) c_ab x_r^a y_r^b n

with ``n`` the board plane's unit normal: the low-order shape of a bent board (degree 2: the
two sags and the twist of mrcal's paraboloid family, degree 3 adds the four cubic terms).
Constant and linear terms are left out: the view's pose takes them (a shift along the normal
and a tilt). The displacement is linear in the coefficients, so :func:`basis` is the exact
Jacobian ``∂X/∂c`` (coefficients in metres, monomials by total degree then descending power of
``x_r``).
"""
from __future__ import annotations

import numpy as np

from .warp import board_coordinates

DEGREES = (2, 3)


def monomials(degree):
    """The exponents ``(a, b)`` of ``x_r^a y_r^b`` of the deformation of ``degree`` (2 or 3)."""
    if degree not in DEGREES:
        raise ValueError(f"flex degree {degree}: choose one of {DEGREES}")
    return [(a, d - a) for d in range(2, degree + 1) for a in range(d, -1, -1)]


def n_params(degree):
    """Coefficients per view: one per monomial."""
    return len(monomials(degree))


def basis(points, degree, reference=None):
    """``(K, 3, n_params(degree))`` displacement of each of ``points`` per unit coefficient;
    extent and plane from ``reference`` (all the target's points; default ``points``).
    ``None`` for a non-planar target."""
    bc = board_coordinates(points, reference)
    if bc is None:
        return None
    r, Q = bc
    f = np.stack([r[:, 0] ** a * r[:, 1] ** b for a, b in monomials(degree)], axis=-1)
    return Q[:, 2][None, :, None] * f[:, None, :]
