"""Plücker lines ``L = [d; m]`` (CONVENTIONS.md §1): ``d`` the direction, ``m = P × d`` for any
point ``P`` on the line, so ``d · m = 0``. All functions broadcast over leading dimensions.

Thesis references (000): two points (2.1.2)–(2.1.4), constraint (2.1.5), Förstner's
orthogonalisation (2.1.6)–(2.1.7), dual matrix (2.1.8) (the sign of (2.1.8) is right; (5.2.1)'s
``+S(d)`` is an erratum), line–plane intersection (2.1.10), translation (2.1.11)–(2.1.12).
Note the thesis writes ``m = X × Y`` for the line from X to Y, which equals ``X × d`` with
``d = Y − X``: the same convention as ours.
"""
from __future__ import annotations

import numpy as np

from .so3 import skew


def from_point_direction(P, d, normalise: bool = True) -> np.ndarray:
    """Line through ``P`` with direction ``d``: ``[d, P × d]`` (``|d| = 1`` if ``normalise``)."""
    P = np.asarray(P, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    if normalise:
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.concatenate([d, np.cross(P, d)], axis=-1)


def from_points(X, Y) -> np.ndarray:
    """Line from ``X`` towards ``Y`` (Euclidean-normalised)."""
    X = np.asarray(X, dtype=np.float64)
    return from_point_direction(X, np.asarray(Y, dtype=np.float64) - X)


def direction(L):
    return np.asarray(L)[..., :3]


def moment(L):
    return np.asarray(L)[..., 3:]


def euclidean_normalise(L) -> np.ndarray:
    """``L / |d|`` (so that ``|d| = 1``)."""
    L = np.asarray(L, dtype=np.float64)
    return L / np.linalg.norm(L[..., :3], axis=-1, keepdims=True)


def spherical_normalise(L) -> np.ndarray:
    """``L / |L|``."""
    L = np.asarray(L, dtype=np.float64)
    return L / np.linalg.norm(L, axis=-1, keepdims=True)


def constraint(L) -> np.ndarray:
    """The Plücker constraint ``d · m`` (zero for a valid line)."""
    L = np.asarray(L, dtype=np.float64)
    return np.sum(L[..., :3] * L[..., 3:], axis=-1)


def enforce_constraint(L, eps: float = 1e-12) -> np.ndarray:
    """The nearest valid line to an arbitrary 6-vector (Förstner's orthogonalisation, 000
    (2.1.6)–(2.1.7)), returned Euclidean-normalised.

    ``d`` and ``m`` are rotated symmetrically in their common plane until orthogonal, keeping their
    norms. Where ``|m| ≈ 0`` (central rays) the line is only normalised (the correction is
    unnecessary, 000 L1777) and where ``d ∥ m`` the direction is kept and ``m`` dropped.
    """
    L = np.asarray(L, dtype=np.float64)
    d, m = L[..., :3], L[..., 3:]
    nd = np.linalg.norm(d, axis=-1, keepdims=True)
    nm = np.linalg.norm(m, axis=-1, keepdims=True)
    dn = d / nd
    with np.errstate(invalid="ignore", divide="ignore"):
        mn = m / nm
        # rotate dn, mn apart symmetrically: a = (dn + mn)/2 stays, the perpendicular part is
        # rescaled so that the two become orthogonal unit vectors
        s = dn + mn
        t = dn - mn
        ns = np.linalg.norm(s, axis=-1, keepdims=True)
        nt = np.linalg.norm(t, axis=-1, keepdims=True)
        d_new = (s / ns + t / nt) / np.sqrt(2.0)
        m_new = (s / ns - t / nt) / np.sqrt(2.0)
    out_d = d_new * 1.0
    out_m = m_new * (nm / nd)
    small = (nm[..., 0] <= eps * nd[..., 0]) | (ns[..., 0] <= eps) | (nt[..., 0] <= eps) \
        | ~np.all(np.isfinite(out_m), axis=-1)
    out_d = np.where(small[..., None], dn, out_d)
    out_m = np.where(small[..., None], 0.0, out_m)
    return np.concatenate([out_d, out_m], axis=-1)


def dual_matrix(L) -> np.ndarray:
    """The dual Plücker matrix ``Γ̄ = [[−S(d), −m], [mᵀ, 0]]`` (4×4, 000 (2.1.8)):
    ``Γ̄ [X; 1] = 0`` for every point ``X`` on the line."""
    L = np.asarray(L, dtype=np.float64)
    d, m = L[..., :3], L[..., 3:]
    top = np.concatenate([-skew(d), -m[..., :, None]], axis=-1)
    bottom = np.concatenate([m, np.zeros(m.shape[:-1] + (1,))], axis=-1)[..., None, :]
    return np.concatenate([top, bottom], axis=-2)


def foot_point(L) -> np.ndarray:
    """The point of the line closest to the origin: ``d × m / |d|²``."""
    L = np.asarray(L, dtype=np.float64)
    d, m = L[..., :3], L[..., 3:]
    return np.cross(d, m) / np.sum(d * d, axis=-1, keepdims=True)


def point_at(L, s) -> np.ndarray:
    """The point at signed distance ``s`` along a Euclidean-normalised line from its foot point."""
    L = np.asarray(L, dtype=np.float64)
    return foot_point(L) + np.asarray(s, dtype=np.float64)[..., None] * L[..., :3]


def point_distance(L, X) -> np.ndarray:
    """Distance of points ``X`` from lines ``L``: ``|X × d − m| / |d|``."""
    L = np.asarray(L, dtype=np.float64)
    d, m = L[..., :3], L[..., 3:]
    return np.linalg.norm(np.cross(X, d) - m, axis=-1) / np.linalg.norm(d, axis=-1)


def intersect_plane(L, plane) -> np.ndarray:
    """Intersection with planes ``[v, v_h]`` (``v · X + v_h = 0``): 000 (2.1.10),
    ``X = (v × m − d v_h) / (v · d)``. NaN where the line is parallel to the plane."""
    L = np.asarray(L, dtype=np.float64)
    plane = np.asarray(plane, dtype=np.float64)
    d, m = L[..., :3], L[..., 3:]
    v, vh = plane[..., :3], plane[..., 3:4]
    den = np.sum(v * d, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        X = (np.cross(v, m) - d * vh) / den
    return np.where(np.abs(den) > 1e-15, X, np.nan)


def transform(L, R, t) -> np.ndarray:
    """The line after the rigid motion ``X ↦ R X + t``: ``d' = R d``, ``m' = R m + t × R d``."""
    L = np.asarray(L, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    d2 = np.einsum("...ij,...j->...i", R, L[..., :3])
    m2 = np.einsum("...ij,...j->...i", R, L[..., 3:]) + np.cross(t, d2)
    return np.concatenate([d2, m2], axis=-1)


def closest_point(L, weights=None) -> np.ndarray:
    """Least-squares point closest to a bundle of lines (unweighted, or with per-line weights):
    minimises ``Σ w_i |(I − d_i d_iᵀ)(X − F_i)|²``. The uncertainty-weighted caustic centre of
    000 (2.4.61)–(2.4.69) builds on this as its start value."""
    L = euclidean_normalise(np.asarray(L, dtype=np.float64).reshape(-1, 6))
    w = np.ones(len(L)) if weights is None else np.asarray(weights, dtype=np.float64)
    d = L[:, :3]
    F = foot_point(L)
    Pm = np.eye(3) - d[:, :, None] * d[:, None, :]
    A = np.einsum("n,nij->ij", w, Pm)
    b = np.einsum("n,nij,nj->i", w, Pm, F)
    return np.linalg.solve(A, b)


def nearest_valid(L, rho: float = 1.0, jacobian: bool = False):
    """The minimum-norm correction of an arbitrary 6-vector onto the Plücker quadric in the
    conditioned coordinates ``[d, m/ρ]``, Euclidean-normalised (used by the surface model; the
    same formula as ``cpp/include/raycal/surface_project.hpp``)::

        m~ = m/ρ, c = d·m~, S = |d|² + |m~|², λ = 2c / (S + √(S² − 4c²))
        a = d − λ m~, b = m~ − λ d,   L = [a/|a|, ρ b/|a|]

    (the Lagrange conditions of ``min |Δd|² + |Δm~|²`` s.t. ``(d+Δd)·(m~+Δm~) = 0``). Unlike
    Förstner's symmetric rotation (:func:`enforce_constraint`), which turns ``d`` by half the
    angular violation whatever the magnitudes, it moves the part that is small relative to ``ρ``
    (e.g. ``m`` of a nearly central ray) and is smooth at ``m = 0``. With ``jacobian=True`` also
    returns ``∂L/∂L' (…, 6, 6)``.
    """
    L = np.asarray(L, dtype=np.float64)
    d = L[..., :3]
    mt = L[..., 3:] / rho
    c = np.sum(d * mt, -1)[..., None]
    S = (np.sum(d * d, -1) + np.sum(mt * mt, -1))[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        q = np.sqrt(S * S - 4 * c * c)
        lam = 2 * c / (S + q)
        a = d - lam * mt
        b = mt - lam * d
        n = np.linalg.norm(a, axis=-1, keepdims=True)
        out = np.concatenate([a / n, rho * b / n], -1)
    if not jacobian:
        return out
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = S + q
        lc = 2 / sq + 8 * c * c / (sq * sq * q)
        lS = -2 * c / (sq * sq) * (1 + S / q)
        gd = lc * mt + 2 * lS * d
        gm = lc * d + 2 * lS * mt
        I = np.eye(3)
        lam2 = lam[..., None]
        Da = np.concatenate([I - mt[..., :, None] * gd[..., None, :],
                             -mt[..., :, None] * gm[..., None, :] - lam2 * I], -1)
        Db = np.concatenate([-d[..., :, None] * gd[..., None, :] - lam2 * I,
                             I - d[..., :, None] * gm[..., None, :]], -1)
        ah = a / n
        adot = np.einsum("...i,...ij->...j", ah, Da)
        n2 = n[..., None]
        Jd = (Da - ah[..., :, None] * adot[..., None, :]) / n2
        Jm = rho * (Db / n2 - b[..., :, None] * adot[..., None, :] / n2 ** 2)
        J = np.concatenate([Jd, Jm], -2)
        J[..., 3:] /= rho
    return out, J


def tangent_basis(L) -> np.ndarray:
    """An orthonormal basis ``J (…, 6, 4)`` of the tangent space of the valid, spherically
    normalised lines at ``L``: ``null([L, L̄]ᵀ)`` with ``L̄ = [m; d]`` (000 (2.4.78), (5.1.49)).
    The reduced 4-D coordinates of a nearby line ``L'`` are ``Jᵀ (L'/|L'| − L/|L|)``."""
    L = np.asarray(L, dtype=np.float64)
    Ls = L / np.linalg.norm(L, axis=-1, keepdims=True)
    Lb = np.concatenate([Ls[..., 3:], Ls[..., :3]], -1)
    M = np.stack([Ls, Lb], -1)                               # (…, 6, 2)
    U, _, _ = np.linalg.svd(M, full_matrices=True)
    return U[..., :, 2:]
