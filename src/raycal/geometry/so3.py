"""Rotations as rotation vectors (axis × angle, radians) and poses ``T_cam_obj``.

``X_cam = R(r) X_obj + t`` (CONVENTIONS.md §1). All functions broadcast over leading dimensions.

Perturbation convention: Jacobians are with respect to the rotation *vector* itself
(``∂(R(r) X)/∂r``), the parameterisation the solvers update additively. The left Jacobian
``J_l(r)`` links it to a left-multiplied increment: ``R(r + δ) ≈ exp([J_l(r) δ]×) R(r)``, so
``∂(R X)/∂r = −[R X]× J_l(r)``.
"""
from __future__ import annotations

import math

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """``(..., 3) -> (..., 3, 3)`` with ``skew(a) @ b == a × b``."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))     # filled in place: the inner loop's hot path
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def _coeffs(theta):
    """a = sin θ/θ, b = (1−cos θ)/θ², c = (θ − sin θ)/θ³, series near 0."""
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    t2 = theta * theta
    a = np.where(small, 1 - t2 / 6 + t2 * t2 / 120, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - np.cos(t)) / (t * t))
    c = np.where(small, 1.0 / 6 - t2 / 120 + t2 * t2 / 5040, (t - np.sin(t)) / (t ** 3))
    return a, b, c


def _coeffs_one(theta):
    """:func:`_coeffs` of one angle in Python floats: the same operations (libm's sin, cos
    and pow, as numpy's), without a dozen 0-d array operations per rotation."""
    t2 = theta * theta
    if theta < 1e-4:
        return (1 - t2 / 6 + t2 * t2 / 120, 0.5 - t2 / 24 + t2 * t2 / 720,
                1.0 / 6 - t2 / 120 + t2 * t2 / 5040)
    t = theta
    st = math.sin(t)
    return st / t, (1 - math.cos(t)) / (t * t), (t - st) / (t ** 3)


def _norm3(x, y, z):
    """``np.linalg.norm`` of one 3-vector (its sum order)."""
    return math.sqrt((x * x + y * y) + z * z)


def exp(r: np.ndarray) -> np.ndarray:
    """Rotation vector ``(..., 3)`` → rotation matrix ``(..., 3, 3)`` (Rodrigues)."""
    r = np.asarray(r, dtype=np.float64)
    if r.shape == (3,):             # one rotation: the same values by scalar arithmetic
        x, y, z = r.tolist()
        a, b, _ = _coeffs_one(_norm3(x, y, z))
        K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        return np.eye(3) + a * K + b * (K @ K)
    th = np.linalg.norm(r, axis=-1)
    a, b, _ = _coeffs(th)
    K = skew(r)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(..., 3, 3)`` → rotation vector ``(..., 3)``, angle in ``[0, π]``.

    Robust at θ → 0 and θ → π (where the axis comes from the symmetric part)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (3, 3):           # one rotation away from π: the same values by scalar arithmetic
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
        a0, a1, a2 = r21 - r12, r02 - r20, r10 - r01
        s1 = _norm3(a0, a1, a2)
        th = math.atan2(s1, ((r00 + r11) + r22) - 1.0)
        if th < 1e-6:
            return np.array([0.5 * a0, 0.5 * a1, 0.5 * a2])
        if not th > np.pi - 1e-3:
            f = th / s1
            return np.array([f * a0, f * a1, f * a2])
    a = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], -1)
    tr = np.trace(R, axis1=-2, axis2=-1)
    s = np.linalg.norm(a, axis=-1)            # 2 sin θ
    th = np.arctan2(s, tr - 1.0)
    out = np.empty(R.shape[:-2] + (3,))
    small = th < 1e-6
    near_pi = th > np.pi - 1e-3
    regular = ~(small | near_pi)
    out[regular] = (th[regular] / s[regular])[..., None] * a[regular]
    out[small] = 0.5 * a[small]
    if np.any(near_pi):
        Rp = R[near_pi]
        B = (Rp + np.swapaxes(Rp, -1, -2)) / 2 - np.eye(3) * ((np.trace(Rp, axis1=-2, axis2=-1) - 1) / 2)[..., None, None]
        # B = (1 - cos θ) n nᵀ ; take the largest column
        idx = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        col = np.take_along_axis(B, idx[..., None, None].repeat(3, -2), -1)[..., 0]
        n = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sgn = np.sign(np.sum(n * a[near_pi], -1))
        sgn[sgn == 0] = 1.0
        out[near_pi] = (sgn * th[near_pi])[..., None] * n
    return out


def left_jacobian(r: np.ndarray) -> np.ndarray:
    """``J_l(r) = I + b [r]× + c [r]×²`` with b, c as in :func:`_coeffs`."""
    r = np.asarray(r, dtype=np.float64)
    if r.shape == (3,):             # one rotation: the same values by scalar arithmetic
        x, y, z = r.tolist()
        _, b, c = _coeffs_one(_norm3(x, y, z))
        K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        return np.eye(3) + b * K + c * (K @ K)
    th = np.linalg.norm(r, axis=-1)
    _, b, c = _coeffs(th)
    K = skew(r)
    return np.eye(3) + b[..., None, None] * K + c[..., None, None] * (K @ K)


def rotate(r, X, jacobian: bool = False):
    """``R(r) X`` for rotation vectors ``(..., 3)`` and points ``(..., 3)``; with ``jacobian``
    also ``∂(R X)/∂r`` ``(..., 3, 3)``."""
    R = exp(r)
    Y = np.einsum("...ij,...j->...i", R, X)
    if not jacobian:
        return Y
    return Y, -skew(Y) @ left_jacobian(r)


def transform(rvec, tvec, X, jacobian: bool = False):
    """``X_cam = R X_obj + t``. With ``jacobian``: ``(Y, ∂Y/∂r, ∂Y/∂X)`` (∂Y/∂t is identity)."""
    if not jacobian:
        return rotate(rvec, X) + np.asarray(tvec)
    Y, Jr = rotate(rvec, X, True)
    return Y + np.asarray(tvec), Jr, exp(rvec)


def compose(r1, t1, r2, t2):
    """Pose composition ``T1 ∘ T2``: ``X ↦ R1 (R2 X + t2) + t1``."""
    R1 = exp(r1)
    return log(R1 @ exp(r2)), np.einsum("...ij,...j->...i", R1, t2) + t1


def invert(r, t):
    """Inverse pose: ``X_obj = Rᵀ (X_cam − t)``."""
    R = exp(r)
    return -np.asarray(r), -np.einsum("...ji,...j->...i", R, t)
