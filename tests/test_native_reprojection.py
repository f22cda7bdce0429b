"""The fused compiled reprojection pass (``reproject_posed``, cpp/include/raycal/reprojection.hpp):
residuals and Jacobians of the calibration problem (ReprojectionProblem, WarpProblem) against the
NumPy reference evaluation to round-off with the same NaN pattern, and its pose and warp
Jacobians against central finite differences of the residual."""
import numpy as np
import pytest

from raycal.calibrate.problem import ReprojectionProblem
from raycal.calibrate.warp import WarpProblem
from raycal.models import _native, registry
from raycal.targets.warp import basis

pytestmark = pytest.mark.skipif(not _native.available(), reason="raycal.core._models not built")

MODELS = [registry.get("pinhole").example_model().unrestricted(),
          registry.get("rational").example_model().unrestricted(),
          registry.get("rational").example_model(),
          registry.get("kannala-brandt").example_model()]
IDS = ["pinhole-unrestricted", "rational-unrestricted", "rational", "kannala-brandt"]


def _views(m, rng, V=5):
    """A 9×6 board (4 cm) in V poses in front of the camera, noisy pixels; the last view is
    turned or placed so that some corners fall behind the camera or off the valid domain."""
    gx, gy = np.meshgrid(np.arange(9) * 0.04, np.arange(6) * 0.04)
    X = np.c_[gx.ravel() - 0.16, gy.ravel() - 0.1, np.zeros(54)]
    L = np.zeros((V, 6))
    views = []
    for v in range(V):
        L[v, :3] = rng.normal(0, 0.3, 3)
        L[v, 3:] = [rng.normal(0, 0.05), rng.normal(0, 0.05), rng.uniform(0.3, 0.6)]
        if v == V - 1:
            L[v] = [0.0, 1.4, 0.0, 0.15, 0.0, 0.05] if v % 2 else [0.0, 0.0, 0.0, 0.0, 0.0, -0.5]
        q = rng.uniform(0, 600, (54, 2))
        views.append((X, q, None))
    return views, L


def _reference(prob, g, L, jac):
    with _native.python_only():
        return prob.evaluate_stacked(g, L, jac)


@pytest.mark.parametrize("m", MODELS, ids=IDS)
@pytest.mark.parametrize("warped", [False, True], ids=["flat", "warp"])
def test_fused_reprojection_matches_numpy_reference(m, warped):
    rng = np.random.default_rng(3)
    views, L = _views(m, rng)
    if warped:
        X = views[0][0]
        per_view = [(basis(X), 0)] * (len(views) - 1) + [None]
        prob = WarpProblem(m, views, per_view, 2)
        g = np.r_[m.params, 0.002, -0.001]
    else:
        prob = ReprojectionProblem(m, views)
        g = m.params.copy()
    assert m.reproject_posed(L[:1], views[0][0], np.zeros(54, np.int64), views[0][1]) is not None
    r, Jg, Jl, sizes = prob.evaluate_stacked(g, L, True)
    r0, Jg0, Jl0, sizes0 = _reference(prob, g, L, True)
    rn = prob.evaluate_stacked(g, L, False)[0]
    assert np.array_equal(sizes, sizes0)
    assert np.isfinite(r0).sum() > 300
    if m.domain_enforced:                    # points off the valid domain (NaN) too
        assert np.isnan(r0).any()
    for a, b in ((r, r0), (Jg, Jg0), (Jl, Jl0), (rn, r0)):
        assert a.shape == b.shape
        assert np.array_equal(np.isnan(a), np.isnan(b))
        f = np.isfinite(b)
        assert np.all(np.abs(a[f] - b[f]) <= 1e-9 * (1 + np.abs(b[f])))


@pytest.mark.parametrize("m", MODELS, ids=IDS)
def test_fused_reprojection_jacobians_match_finite_differences(m):
    rng = np.random.default_rng(4)
    views, L = _views(m, rng, V=4)
    L = L[:3]
    views = views[:3]
    X = views[0][0]
    prob = WarpProblem(m, views, [(basis(X), 0)] * 3, 2)
    g = np.r_[m.params, 0.003, -0.002]
    r, Jg, Jl, _ = prob.evaluate_stacked(g, L, True)
    ok = np.all(np.isfinite(r), axis=1)
    assert ok.all()
    # central differences of the residual; steps 1e-6 (pose) / 1e-6 of the parameter's size:
    # truncation ~ h², round-off ~ ε |q| / h ≈ 1e-7
    for j in range(len(g)):
        h = 1e-6 * max(abs(g[j]), 1e-2)
        gp, gm = g.copy(), g.copy()
        gp[j] += h
        gm[j] -= h
        fd = (prob.evaluate_stacked(gp, L, False)[0] - prob.evaluate_stacked(gm, L, False)[0]) / (2 * h)
        assert np.all(np.abs(fd - Jg[:, :, j]) <= 1e-5 * (1 + np.abs(Jg[:, :, j]))), j
    rep = np.repeat(np.arange(3), 54)
    for j in range(6):
        h = 1e-6
        Lp, Lm = L.copy(), L.copy()
        Lp[:, j] += h
        Lm[:, j] -= h
        fd = (prob.evaluate_stacked(g, Lp, False)[0] - prob.evaluate_stacked(g, Lm, False)[0]) / (2 * h)
        assert np.all(np.abs(fd - Jl[:, :, j]) <= 1e-5 * (1 + np.abs(Jl[:, :, j]))), j
        assert rep.shape[0] == len(fd)


@pytest.mark.parametrize("m", MODELS, ids=IDS)
def test_fused_pose_problem_matches_numpy_reference(m):
    """FixedModelPoseProblem (resection with fixed intrinsics) through the fused pass: the
    residuals and pose Jacobian of the NumPy reference."""
    from raycal.calibrate.problem import FixedModelPoseProblem
    rng = np.random.default_rng(6)
    views, L = _views(m, rng, V=2)
    X, q, _ = views[0]
    prob = FixedModelPoseProblem(m, X, q)
    (r, J, Jl), = prob.evaluate(L[0], None, True)
    (rn, _, _), = prob.evaluate(L[0], None, False)
    with _native.python_only():
        (r0, J0, Jl0), = prob.evaluate(L[0], None, True)
    assert J.shape == J0.shape == (54, 2, 6) and Jl.shape == Jl0.shape == (54, 2, 0)
    for a, b in ((r, r0), (J, J0), (rn, r0)):
        assert np.array_equal(np.isnan(a), np.isnan(b))
        f = np.isfinite(b)
        assert f.sum() > 50
        assert np.all(np.abs(a[f] - b[f]) <= 1e-9 * (1 + np.abs(b[f])))
