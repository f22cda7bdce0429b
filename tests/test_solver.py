"""The sparse LM engine: exactness on linear problems (solution and covariance vs dense least
squares), Schur complement, fixed parameters, bounds, robust losses, outlier rejection,
whitening, and a Monte Carlo check of the covariance on a small nonlinear problem."""
from __future__ import annotations

import numpy as np
import pytest

from raycal.solver import ResidualProblem, solve
from raycal.solver import loss as L
from conftest import numeric_jacobian


class LinearBlocks(ResidualProblem):
    """r_b = y_b − (A_b g + C_b l_b), groups of 2."""

    dim = 2

    def __init__(self, A, C, y, W=None):
        self.A, self.C, self.y, self.W = A, C, y, W
        self.n_global = A[0].shape[-1]
        self.n_local = C[0].shape[-1]
        self.n_blocks = len(A)

    def sqrt_info(self, b):
        return None if self.W is None else self.W[b]

    def evaluate(self, g, Lp, jac, blocks=None):
        blocks = range(self.n_blocks) if blocks is None else blocks
        out = []
        for b in blocks:
            r = self.y[b] - (self.A[b] @ g + self.C[b] @ Lp[b])
            out.append((r, -self.A[b], -self.C[b]) if jac else (r, None, None))
        return out


def _linear(rng, B=5, K=30, ng=4, nl=3, sigma=0.5):
    A = [rng.normal(size=(K, 2, ng)) for _ in range(B)]
    C = [rng.normal(size=(K, 2, nl)) for _ in range(B)]
    g = rng.normal(size=ng)
    Lp = rng.normal(size=(B, nl))
    y = [A[b] @ g + C[b] @ Lp[b] + sigma * rng.normal(size=(K, 2)) for b in range(B)]
    return A, C, y, g, Lp


def _dense(A, C):
    B = len(A)
    K, _, ng = A[0].shape
    nl = C[0].shape[-1]
    J = np.zeros((B * K * 2, ng + B * nl))
    for b in range(B):
        J[b * 2 * K:(b + 1) * 2 * K, :ng] = A[b].reshape(-1, ng)
        J[b * 2 * K:(b + 1) * 2 * K, ng + b * nl: ng + (b + 1) * nl] = C[b].reshape(-1, nl)
    return J


def test_linear_problem_matches_dense_least_squares(rng):
    A, C, y, g, Lp = _linear(rng)
    prob = LinearBlocks(A, C, y)
    sol = solve(prob, np.zeros(4), np.zeros((5, 3)), loss="linear", reject=False)
    J = _dense(A, C)
    x = np.linalg.lstsq(J, np.concatenate([yy.reshape(-1) for yy in y]), rcond=None)[0]
    assert np.allclose(sol.g, x[:4], atol=1e-9)
    assert np.allclose(sol.L, x[4:].reshape(5, 3), atol=1e-9)
    res = np.concatenate([yy.reshape(-1) for yy in y]) - J @ x
    s2 = res @ res / (len(res) - J.shape[1])
    cov = s2 * np.linalg.inv(J.T @ J)
    assert np.isclose(sol.sigma0 ** 2, s2, rtol=1e-9)
    assert np.allclose(sol.cov_global, cov[:4, :4], rtol=1e-7, atol=1e-12)
    for b in range(5):
        sl = slice(4 + 3 * b, 7 + 3 * b)
        assert np.allclose(sol.cov_local[b], cov[sl, sl], rtol=1e-7, atol=1e-12)


def test_fixed_parameters_and_bounds(rng):
    A, C, y, g, Lp = _linear(rng)
    prob = LinearBlocks(A, C, y)
    g0 = np.array([0.3, 0.0, 0.0, 0.0])
    free = np.array([False, True, True, True])
    sol = solve(prob, g0, np.zeros((5, 3)), free=free, loss="linear", reject=False)
    assert sol.g[0] == 0.3
    assert np.all(sol.cov_global[0] == 0) and np.all(sol.cov_global[:, 0] == 0)
    # dense reference with column 0 fixed
    J = _dense(A, C)
    yv = np.concatenate([yy.reshape(-1) for yy in y]) - J[:, 0] * 0.3
    x = np.linalg.lstsq(J[:, 1:], yv, rcond=None)[0]
    assert np.allclose(sol.g[1:], x[:3], atol=1e-9)
    # a bound that is active
    hi = np.full(4, np.inf)
    hi[1] = g[1] - 0.5
    sol = solve(prob, np.zeros(4), np.zeros((5, 3)), bounds=(np.full(4, -np.inf), hi), loss="linear",
                reject=False)
    assert sol.g[1] <= hi[1] + 1e-12
    assert np.isclose(sol.g[1], hi[1], atol=1e-6)


def test_outliers_rejected_and_inliers_kept(rng):
    A, C, y, g, Lp = _linear(rng, B=6, K=50, sigma=0.1)
    bad = [(0, 3), (2, 10), (2, 11), (5, 40)]
    for b, k in bad:
        y[b][k] += np.array([5.0, -4.0])
    prob = LinearBlocks(A, C, y)
    sol = solve(prob, np.zeros(4), np.zeros((6, 3)), loss="huber")
    flagged = {(b, k) for b in range(6) for k in np.flatnonzero(~sol.inliers[b])}
    assert set(bad) <= flagged
    assert len(flagged) <= len(bad) + 3          # p = 1e-4 false rejections are rare
    assert np.allclose(sol.g, g, atol=0.05)
    assert 0.07 < sol.sigma0 < 0.13


@pytest.mark.parametrize("kind", ["huber", "cauchy", "linear"])
def test_loss_weight_is_derivative(kind):
    s = np.linspace(0.01, 30, 50)
    num = numeric_jacobian(lambda x: L.rho(x, kind, 2.0), s, eps=1e-7).diagonal()
    assert np.allclose(L.weight(s, kind, 2.0), num, rtol=1e-5)


def test_whitening_known_sigma_gives_unscaled_covariance(rng):
    A, C, y, g, Lp = _linear(rng, sigma=1.0)
    cov = np.array([[4.0, 1.0], [1.0, 2.0]])
    Lc = np.linalg.cholesky(cov)
    y = [A[b] @ g + C[b] @ Lp[b] + rng.normal(size=(30, 2)) @ Lc.T for b in range(5)]
    W = [np.broadcast_to(np.linalg.inv(Lc), (30, 2, 2)) for _ in range(5)]
    prob = LinearBlocks(A, C, y, W)
    sol = solve(prob, np.zeros(4), np.zeros((5, 3)), loss="linear", reject=False)
    assert sol.sigma_known
    # dense weighted least squares
    J = _dense(A, C)
    Wd = np.kron(np.eye(150), np.linalg.inv(Lc))
    ref = np.linalg.inv((Wd @ J).T @ (Wd @ J))
    assert np.allclose(sol.cov_global, ref[:4, :4], rtol=1e-7)
    assert 0.8 < sol.sigma0 < 1.2


class Circles(ResidualProblem):
    """Nonlinear: points on circles with a common radius (global) and per-block centres."""

    dim = 2
    n_global = 1
    n_local = 2

    def __init__(self, phis, obs):
        self.phis, self.obs = phis, obs
        self.n_blocks = len(obs)

    def evaluate(self, g, Lp, jac, blocks=None):
        blocks = range(self.n_blocks) if blocks is None else blocks
        out = []
        for b in blocks:
            u = np.stack([np.cos(self.phis[b]), np.sin(self.phis[b])], -1)
            pred = Lp[b] + g[0] * u
            r = self.obs[b] - pred
            if jac:
                out.append((r, -u[:, :, None], -np.broadcast_to(np.eye(2), (len(u), 2, 2))))
            else:
                out.append((r, None, None))
        return out


def test_covariance_matches_monte_carlo():
    rng = np.random.default_rng(7)
    phis = [rng.uniform(0, np.pi / 2, 15) for _ in range(4)]
    centres = rng.normal(size=(4, 2))
    est, pred = [], []
    for s in range(300):
        obs = [centres[b] + 2.0 * np.stack([np.cos(p), np.sin(p)], -1) + 0.05 * rng.normal(size=(15, 2))
               for b, p in enumerate(phis)]
        sol = solve(Circles(phis, obs), np.array([1.5]), centres + 0.1, loss="linear", reject=False)
        est.append(sol.g[0])
        pred.append(sol.cov_global[0, 0])
    ratio = np.mean(pred) / np.var(est)
    assert 0.8 < ratio < 1.25, ratio
    assert abs(np.mean(est) - 2.0) < 4 * np.std(est) / np.sqrt(300)


class _Counting(LinearBlocks):
    """LinearBlocks made nonlinear (r = y − (A g + C l) − 0.05 (A g)²) that counts evaluations."""

    calls = 0

    def evaluate(self, g, Lp, jac, blocks=None):
        self.calls += 1
        blocks = range(self.n_blocks) if blocks is None else blocks
        out = []
        for b in blocks:
            u = self.A[b] @ g
            r = self.y[b] - (u + self.C[b] @ Lp[b]) - 0.05 * u ** 2
            Jg = -(self.A[b] * (1.0 + 0.1 * u)[..., None])
            out.append((r, Jg, -self.C[b]) if jac else (r, None, None))
        return out


def test_evaluations_reused_without_changing_the_solution(rng, monkeypatch):
    """The start point, each rejection round's start and the polish assemble the normal
    equations from the evaluation already made at that point: the same solution as evaluating
    afresh (to round-off), with fewer problem evaluations."""
    import raycal.solver.lm as lm
    A, C, y, g, Lp = _linear(rng, B=6, K=40)
    y[2][5] += 25.0                                   # an outlier for the rejection rounds
    sols, calls = [], []
    for reuse in (True, False):
        if not reuse:
            monkeypatch.setattr(lm._Raw, "subset", lambda self, blocks: None)
        prob = _Counting(A, C, y)
        sols.append(solve(prob, np.zeros(4), np.zeros((6, 3)), loss="huber", reject=True))
        calls.append(prob.calls)
    a, b = sols
    assert not a.inliers[2][5] and a.inliers[2].sum() == 39
    np.testing.assert_allclose(a.g, b.g, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.L, b.L, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.cov_global, b.cov_global, rtol=1e-10)
    assert [x.sum() for x in a.inliers] == [x.sum() for x in b.inliers]
    assert calls[0] < calls[1], calls


def test_undetermined_survives_a_column_without_information():
    """A normal matrix with a column of zero diagonal (no information) beside entries of
    1e170 (the unrestricted pinhole on a 190° fisheye: Jacobians near the camera plane) made the
    scaled matrix overflow (S / √1e-300) and LAPACK's eigh fail ("Eigenvalues did not
    converge", a traceback in calibrate); that column is now reported as undetermined, the
    others are not, and the pseudo-inverse of the rest is the inverse."""
    from raycal.solver.lm import _undetermined
    from raycal.solver.redundancy import _pinv_scaled
    rng = np.random.default_rng(3)
    A = rng.normal(size=(40, 5))
    S = A.T @ A
    S[4, :] = S[:, 4] = 0.0
    S[4, 0] = S[0, 4] = 1e170
    S[4, 4] = -1e-310
    und = _undetermined(S, np.linalg.pinv(S))
    assert und.tolist() == [False, False, False, False, True]
    P = _pinv_scaled(S)
    assert np.all(np.isfinite(P))
    np.testing.assert_allclose(P[1:4, 1:4], np.linalg.inv(S[:4, :4])[1:, 1:], rtol=1e-6)
