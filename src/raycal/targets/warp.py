"""The paraboloid deformation of a planar board (mrcal's two-parameter board warp).

A planar target's points ``P`` (object frame) get the in-plane coordinates ``(u, v)`` of the
board's plane frame (the object frame itself when every point has ``z = 0``, which is how every
board of :mod:`raycal.targets` is defined) and their normalised coordinates over the board's
extent, ``x_r = 2 (u − u_min)/(u_max − u_min) − 1`` and likewise ``y_r``, both in ``[−1, 1]``.
The warped points are::

    X = P + (s_x (1 − x_r²) + s_y (1 − y_r²)) n

with ``n`` the plane's unit normal (``+z`` of the board frame). ``s_x`` is the sag of the
board's centre relative to its edges along ``x`` (the displacement at ``x_r = 0`` minus that at
``x_r = ±1``), ``s_y`` likewise along ``y``; both in metres. The displacement is linear in
``(s_x, s_y)``, so :func:`basis` is the exact Jacobian ``∂X/∂(s_x, s_y)``.
"""
from __future__ import annotations

import numpy as np

N_PARAMS = 2


def plane_axes(points):
    """``(o, Q)`` with ``P = o + Q [u, v, w]`` and ``w ≈ 0`` on the board: the identity frame
    for boards in ``z = 0``; otherwise the points' principal axes. ``None`` if not planar."""
    P = np.asarray(points, dtype=np.float64)
    ext = float(np.ptp(P, axis=0).max()) if len(P) else 0.0
    if len(P) < 3 or ext <= 0:
        return None
    if np.all(np.abs(P[:, 2]) <= 1e-9 * ext):
        return np.zeros(3), np.eye(3)
    o = P.mean(axis=0)
    _, s, Vt = np.linalg.svd(P - o, full_matrices=False)
    if len(s) < 3 or s[2] > 1e-6 * s[0]:
        return None
    Q = Vt.T.copy()
    if np.linalg.det(Q) < 0:
        Q[:, 2] *= -1
    return o, Q


def board_coordinates(points, reference=None):
    """``(r, Q)``: ``points``' in-plane coordinates scaled to [−1, 1] over the board's extent
    (``(K, 2)``) and the plane's axes ``Q`` (its normal ``Q[:, 2]``), extent and plane from
    ``reference`` (all the target's points; default ``points``); ``None`` for a non-planar
    target."""
    ref = np.asarray(points if reference is None else reference, dtype=np.float64)
    fr = plane_axes(ref)
    if fr is None:
        return None
    o, Q = fr
    uv_ref = (ref - o) @ Q[:, :2]
    lo, hi = uv_ref.min(axis=0), uv_ref.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    uv = (np.asarray(points, dtype=np.float64) - o) @ Q[:, :2]
    return 2.0 * (uv - lo) / span - 1.0, Q


def basis(points, reference=None):
    """``(K, 3, 2)`` displacement of each of ``points`` per unit ``(s_x, s_y)`` (metres per
    metre of sag); the board's extent and plane come from ``reference`` (all the target's
    points; default ``points``). ``None`` for a non-planar target."""
    bc = board_coordinates(points, reference)
    if bc is None:
        return None
    r, Q = bc
    f = 1.0 - r ** 2                                 # (K, 2)
    return Q[:, 2][None, :, None] * f[:, None, :]


def warp_points(points, sag, reference=None):
    """``points`` displaced by the paraboloid of sag ``(s_x, s_y)`` metres (see module)."""
    B = basis(points, reference)
    if B is None:
        raise ValueError("warp_points: the target is not planar")
    return np.asarray(points, dtype=np.float64) + B @ np.asarray(sag, dtype=np.float64)
