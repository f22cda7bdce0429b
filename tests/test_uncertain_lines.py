"""Uncertain lines: reduced coordinates, caustic centre (D5), line through uncertain points (D6),
each covariance against Monte Carlo."""
from __future__ import annotations

import numpy as np

from raycal.geometry import plucker
from raycal.geometry.uncertain_lines import (caustic_centre, from_reduced, line_through_points,
                                             reduced, reduced_cov, reduced_to_cov)


def _lines_through(P, n, rng):
    d = rng.normal(size=(n, 3)) + [0, 0, 3]
    return plucker.from_point_direction(np.broadcast_to(P, (n, 3)), d)


def test_reduced_round_trip_and_cov_consistency(rng):
    L0 = _lines_through(np.array([0.1, -0.2, 0.3]), 5, rng)
    r = 1e-3 * rng.normal(size=(5, 4))
    L = from_reduced(L0, r)
    assert np.abs(plucker.constraint(L)).max() < 1e-14
    np.testing.assert_allclose(reduced(L, L0), r, rtol=1e-4, atol=1e-9)
    A = rng.normal(size=(5, 4, 4))
    Cr = A @ np.swapaxes(A, 1, 2)
    C6 = reduced_to_cov(L0, Cr)
    np.testing.assert_allclose(reduced_cov(L0, C6), Cr, rtol=1e-9, atol=1e-12)
    # C6 lives in the tangent space of |d| = 1 and d·m = 0: [d, 0] and [m, d] are null vectors
    for v in (np.concatenate([L0[:, :3], 0 * L0[:, 3:]], 1), np.concatenate([L0[:, 3:], L0[:, :3]], 1)):
        assert np.abs(np.einsum("ni,nij,nj->n", v, C6, v)).max() < 1e-12 * np.abs(C6).max()
    # Monte Carlo: lines from reduced noise have the predicted 6x6 covariance
    runs = 20000
    rr = np.einsum("ij,rj->ri", np.linalg.cholesky(Cr[0] * 1e-8), rng.normal(size=(runs, 4)))
    Ls_mc = from_reduced(np.broadcast_to(L0[0], (runs, 6)), rr)
    D = Ls_mc - Ls_mc.mean(0)
    C_mc = D.T @ D / runs
    assert np.linalg.norm(C_mc - C6[0] * 1e-8) / np.linalg.norm(C6[0] * 1e-8) < 0.04


def test_caustic_centre_exact_and_monte_carlo():
    rng = np.random.default_rng(3)
    P0 = np.array([0.0, 0.0, 0.05128])
    L0 = _lines_through(P0, 40, rng)
    X, _ = caustic_centre(L0)
    np.testing.assert_allclose(X, P0, atol=1e-14)
    # uncertain lines: reduced-coordinate noise with known covariance
    Cr = np.diag([1.0, 2.0, 0.5, 1.5]) * 1e-8
    C6 = reduced_to_cov(L0, np.broadcast_to(Cr, (40, 4, 4)))
    Xp, CX = caustic_centre(L0, C6)
    np.testing.assert_allclose(Xp, P0, atol=1e-14)
    runs = 2000
    est = np.empty((runs, 3))
    Lc = np.linalg.cholesky(Cr)
    for k in range(runs):
        Ln = from_reduced(L0, rng.normal(size=(40, 4)) @ Lc.T)
        est[k] = caustic_centre(Ln, C6, iterations=3)[0]
    D = est - est.mean(0)
    C_mc = D.T @ D / runs
    assert np.linalg.norm(C_mc - CX) / np.linalg.norm(CX) < 0.08    # 2000 runs: ≈ 3-4 % noise


def test_line_through_points_exact_and_monte_carlo():
    rng = np.random.default_rng(4)
    L_true = plucker.from_point_direction(np.array([0.2, -0.1, 1.0]), np.array([0.3, 0.1, 1.0]))
    s = np.linspace(0.5, 3.0, 8)
    X0 = plucker.point_at(L_true, s)
    L, _ = line_through_points(X0)
    np.testing.assert_allclose(L, L_true, atol=1e-12)
    A = rng.normal(size=(8, 3, 3)) * 1e-3
    covs = A @ np.swapaxes(A, 1, 2) + 1e-7 * np.eye(3)
    Lp, CL = line_through_points(X0, covs)
    np.testing.assert_allclose(Lp, L_true, atol=1e-12)
    runs = 1500
    R = np.empty((runs, 4))
    chol = np.linalg.cholesky(covs)
    for k in range(runs):
        Xn = X0 + np.einsum("nij,nj->ni", chol, rng.normal(size=(8, 3)))
        R[k] = reduced(line_through_points(Xn, covs, iterations=5)[0], L_true)
    D = R - R.mean(0)
    C_mc = D.T @ D / runs
    Cr = reduced_cov(L_true, CL)
    assert np.linalg.norm(C_mc - Cr) / np.linalg.norm(Cr) < 0.08    # 1500 runs: ≈ 3-4 % noise


def test_unweighted_line_is_orthogonal_regression(rng):
    X = rng.normal(size=(30, 3)) * [1, 0.01, 0.01] + [0, 0, 2]
    L, C = line_through_points(X)
    _, _, Vt = np.linalg.svd(X - X.mean(0))
    assert abs(abs(L[:3] @ Vt[0]) - 1) < 1e-12
    assert plucker.point_distance(L[None], X.mean(0)[None])[0] < 1e-12
    assert np.all(np.linalg.eigvalsh(C) > -1e-15)
