"""The compiled normal-equation assembly of the sparse LM (cpp/python/_normal.cpp) against the
NumPy assembly of solver/lm.py on one evaluation point: whitened, robustly weighted residual
groups with masked and unprojectable points and a fixed global parameter — the same A, b, B_b,
D_b, l_b to round-off."""
import numpy as np
import pytest

import raycal.solver.lm as lm
from raycal.solver.problem import ResidualProblem

pytestmark = pytest.mark.skipif(lm._native_normal is None, reason="raycal.core._normal not built")


class _Random(ResidualProblem):
    """Random residuals and Jacobians per block (a fixed linear map of the parameters)."""

    n_global, n_local, n_blocks, dim = 5, 6, 4, 2

    def __init__(self, rng, white):
        self.K = [int(k) for k in rng.integers(5, 12, self.n_blocks)]
        self.Jg = [rng.normal(size=(k, 2, 5)) for k in self.K]
        self.Jl = [rng.normal(size=(k, 2, 6)) for k in self.K]
        self.r0 = [rng.normal(size=(k, 2)) * 3 for k in self.K]
        self.r0[1][2] = np.nan                      # an unprojectable point
        self.W = None
        if white:
            self.W = [np.linalg.inv(np.linalg.cholesky(
                np.einsum("kij,klj->kil", a, a) + np.eye(2)))
                for a in (rng.normal(size=(k, 2, 2)) for k in self.K)]

    def sqrt_info(self, b):
        return None if self.W is None else self.W[b]

    def evaluate(self, g, L, jac, blocks=None):
        blocks = range(self.n_blocks) if blocks is None else blocks
        out = []
        for b in blocks:
            r = self.r0[b] + self.Jg[b] @ g + self.Jl[b] @ L[b]
            out.append((r, self.Jg[b], self.Jl[b]) if jac else (r, None, None))
        return out


@pytest.mark.parametrize("white", [False, True])
@pytest.mark.parametrize("loss", ["linear", "huber"])
def test_native_assembly_matches_numpy(white, loss, monkeypatch):
    rng = np.random.default_rng(3)
    prob = _Random(rng, white)
    g, L = rng.normal(size=5) * 0.1, rng.normal(size=(4, 6)) * 0.1
    active = np.array([True, True, False, True])
    masks = [rng.uniform(size=k) > 0.2 for k in prob.K]
    free = np.array([True, True, False, True, True])
    args = (prob, g, L, active, masks, True, loss, 1.5, 0.8, free)
    st = lm._evaluate(*args)
    monkeypatch.setattr(lm, "_native_normal", None)
    ref = lm._evaluate(*args)
    assert st.cost == ref.cost and st.n == ref.n
    np.testing.assert_array_equal(st.pb, ref.pb)
    for k in ("A", "bg", "Bb", "Db", "lb"):
        a, b = getattr(st, k), getattr(ref, k)
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())


@pytest.mark.parametrize("lam", [1e-3, 10.0])
@pytest.mark.parametrize("n_local", [6, 0])
def test_native_schur_step_matches_numpy(lam, n_local, monkeypatch):
    """The compiled damped Schur step (``schur_step``) against the NumPy step of lm.py: the same
    δg, δl and predicted decrease to round-off; a non-SPD block gives ``None`` (the NumPy
    fallbacks then run)."""
    rng = np.random.default_rng(7)
    prob = _Random(rng, True)
    prob.n_local = n_local
    if n_local == 0:
        prob.Jl = [j[:, :, :0] for j in prob.Jl]
    g, L = rng.normal(size=5) * 0.1, rng.normal(size=(4, 6))[:, :n_local] * 0.1
    masks = [np.ones(k, bool) for k in prob.K]
    free = np.array([True, True, False, True, True])
    st = lm._evaluate(prob, g, L, np.ones(4, bool), masks, True, "huber", 1.5, 0.8, free)
    dg, dl, pred = lm._step(prob, st, lam, 4, n_local)
    monkeypatch.setattr(lm, "_native_normal", None)
    dg0, dl0, pred0 = lm._step(prob, st, lam, 4, n_local)
    assert dl.shape == dl0.shape
    np.testing.assert_allclose(dg, dg0, rtol=1e-9, atol=1e-12 * np.abs(dg0).max())
    if n_local:
        np.testing.assert_allclose(dl, dl0, rtol=1e-9, atol=1e-12 * np.abs(dl0).max())
    assert abs(pred - pred0) <= 1e-9 * abs(pred0)
    monkeypatch.undo()
    bad = st.Db.copy()
    if n_local:
        bad[0] = -np.eye(n_local)                      # not positive definite
        assert lm._native_normal.schur_step(st.A, st.bg, st.Bb, bad, st.lb, lam) is None


class _SparseGlobal(_Random):
    """A target-point adjustment's structure: 4 shared global columns (intrinsics) and three
    columns of each of 10 board points, every residual group touching the shared columns and
    its own point's only (the compiled assembly's sparse path: fewer than half the columns)."""

    n_global = 4 + 3 * 10

    def __init__(self, rng, white):
        super().__init__(rng, white)
        self.Jg = []
        for k in self.K:
            J = np.zeros((k, 2, self.n_global))
            J[:, :, :4] = rng.normal(size=(k, 2, 4))
            pts = rng.integers(0, 10, k)
            for i, p in enumerate(pts):
                J[i, :, 4 + 3 * p:7 + 3 * p] = rng.normal(size=(2, 3))
            self.Jg.append(J)


@pytest.mark.parametrize("white", [False, True])
def test_native_sparse_assembly_matches_numpy(white, monkeypatch):
    rng = np.random.default_rng(11)
    prob = _SparseGlobal(rng, white)
    g, L = rng.normal(size=prob.n_global) * 0.1, rng.normal(size=(4, 6)) * 0.1
    masks = [rng.uniform(size=k) > 0.2 for k in prob.K]
    free = np.ones(prob.n_global, bool)
    free[5] = False
    args = (prob, g, L, np.ones(4, bool), masks, True, "huber", 1.5, 0.8, free)
    st = lm._evaluate(*args)
    monkeypatch.setattr(lm, "_native_normal", None)
    ref = lm._evaluate(*args)
    for k in ("A", "bg", "Bb", "Db", "lb"):
        a, b = getattr(st, k), getattr(ref, k)
        assert a.shape == b.shape
        # zero where NumPy's is zero (the skipped products), the rest to round-off
        np.testing.assert_array_equal(a == 0, b == 0)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
