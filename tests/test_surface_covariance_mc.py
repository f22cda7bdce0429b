"""Monte Carlo check of the surface adjustment's ray covariance (issue 12: predicted ray
uncertainty honest). The truth is a surface model itself (corners projected through it, so the
model class is exact and the only error is the noise); each draw adds σ = 0.1 px to the corners
and adjusts control points and poses from the truth. The predicted covariance of the ray
directions (tangent plane, 2-D: central) is compared with their scatter over the draws."""
from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from raycal.analysis.ray_mahalanobis import pinv_mahalanobis2, ray_mahalanobis
from raycal.calibrate.init import plane_frame
from raycal.calibrate.surface import ba
from raycal.geometry import so3, uncertain_lines
from raycal.models.surface import SurfaceModel
from raycal.sim import presets


def _truth_problem(views=8, control=(8, 8), seed=3):
    sim = presets.simulate("thesis-fisheye190", views=views, noise=0.0, seed=seed)
    obs = sim.observations
    q = np.concatenate([v.pixels for v in obs.views])
    lo, hi = q.min(0) - 20, q.max(0) + 20
    w, h = obs.image_size
    region = (max(lo[0], 0.0), max(lo[1], 0.0), min(hi[0], w - 1.0), min(hi[1], h - 1.0))
    surf = SurfaceModel.from_model(sim.camera, region=region, spacing=40.0, control=control,
                                   mask_step=2.0)
    o, Q, _ = plane_frame(next(iter(obs.targets.values())).points)
    base, R0, t0 = [], [], []
    for v, p in zip(obs.views, sim.poses):
        X = obs.object_points(v)
        R = so3.exp(p[:3])
        qs = surf.project(X @ R.T + p[3:])
        ok = np.all(np.isfinite(qs), 1)
        base.append((((X - o) @ Q[:, :2])[ok], qs[ok]))
        R0.append(R @ Q)
        t0.append(R @ o + p[3:])
    return surf, base, np.array(R0), np.array(t0)


@pytest.fixture(scope="module")
def draws():
    """24 noise draws of the 8-view scene, each adjusted from the truth: ``(truth, pixels,
    [calibrated surface with its covariance], regularised count)``. The reference view's
    rotation is held at the truth's, so truth and calibrations share one frame."""
    surf, base, R0, t0 = _truth_problem()
    ref = int(np.argmax([len(b[1]) for b in base]))
    rng = np.random.default_rng(0)
    qe = np.concatenate([b[1] for b in base])
    qe = qe[rng.choice(len(qe), 100, replace=False)]
    models = []
    for _ in range(24):
        views = [(X, q + rng.normal(0.0, 0.1, q.shape), None) for X, q in base]
        prob = ba.SurfaceBA(surf, views, R0, t0, central=True, ref_view=ref)
        out = ba.adjust(prob, loss="linear", reject=False)
        m = surf.with_params(out.ctrl.reshape(-1))
        m.covariance = out.ctrl_cov
        models.append(m)
    return surf, qe, models, int(prob.regularised.sum())


def test_predicted_ray_covariance_matches_monte_carlo(draws):
    """Trace of the predicted direction covariance over 100 observed pixels against the
    empirical one over 24 noise draws: within [0.8, 1.25] (the simulation's truth; 24 draws of
    2-D errors at 100 correlated pixels estimate the trace to ≈ ±10 %). 8 views on an 8×8 grid
    leave about half the control points to the prior: before the sandwich covariance
    (``ba.SANDWICH``), counting the prior as an observation, the ratio was 1.9."""
    surf, qe, models, n_reg = draws
    dt = surf.backproject(qe)[:, :3]
    dt /= np.linalg.norm(dt, axis=1, keepdims=True)
    B = np.stack([np.linalg.svd(x[None, :])[2][1:] for x in dt])       # tangent bases (n, 2, 3)
    err, pred = [], []
    for m in models:
        with threadpool_limits(1, user_api="blas"):   # 100 small products: no thread waits
            L, C = m.backproject_cov(qe)
        d = L[:, :3] / np.linalg.norm(L[:, :3], axis=1, keepdims=True)
        err.append(np.einsum("nij,nj->ni", B, d - dt))
        pred.append(np.trace(B @ C[:, :3, :3] @ np.swapaxes(B, 1, 2), axis1=1, axis2=2))
    assert n_reg >= 16          # the prior is exercised
    err = np.array(err)
    ratio = np.mean(pred, 0).sum() / (np.sum(err ** 2) / len(models))
    assert 0.8 <= ratio <= 1.25, ratio


def test_pinv_mahalanobis_expectation_is_the_rank():
    """Errors drawn from rank-deficient covariances (the truth): the mean squared distance on
    the determined subspace is the rank (here 2 of 4), no error lies outside it, and an error
    put into the null space is reported there, not counted."""
    rng = np.random.default_rng(1)
    n = 4000
    A = rng.normal(size=(n, 4, 2)) * np.array([1.0, 1e-3])          # condition 1e6 inside
    C = A @ np.swapaxes(A, 1, 2)
    e = np.einsum("nij,nj->ni", A, rng.normal(size=(n, 2)))
    d2, rank, outside = pinv_mahalanobis2(e, C)
    assert np.all(rank == 2)
    assert np.max(outside) < 1e-12
    # the χ²₂ mean over 4000 draws: 2 ± 0.045 (1 standard error); 3.5 standard errors
    assert abs(d2.mean() - 2.0) < 0.16, d2.mean()
    null = np.linalg.svd(np.swapaxes(A[:1], 1, 2))[2][0, 2:]           # (2, 4)
    _, _, out1 = pinv_mahalanobis2(e[:1] + 10 * null[0] * np.linalg.norm(e[0]), C[:1])
    assert out1[0] > 0.9


def test_ray_mahalanobis_central_rank_2_and_honest(draws):
    """The true rays' squared Mahalanobis distance from the calibrated ones, reduced 4-D line
    space, over the 24 draws (issue 12, "predicted ray uncertainty is honest"): a central
    surface's 4×4 blocks have rank 2 (its rays pass through the origin: the moments carry no
    freedom), so the expectation is 2, not 4; the mean over draws and pixels is within 20 % of
    it, in the calibration's gauge and with the frame rotation projected out (measured 0.97 and
    1.11). Before the sandwich covariance (``ba.SANDWICH = False``) the ratios were 0.48 and
    0.72: the covariance was pessimistic (the trace test)."""
    surf, qe, models, _ = draws
    ref, free = [], []
    for m in models:
        r = ray_mahalanobis(surf, m, qe, central=True)
        assert r["dropped"] == 0 and np.all(r["rank"] == 2), np.unique(r["rank"])
        assert np.max(r["outside"]) < 1e-6
        ref.append(r["d2"])
        f = ray_mahalanobis(surf, m, qe, central=True, gauge="free")
        assert np.all(f["rank"] == 2)
        free.append(f["d2"])
    # the 4×4 block itself is singular: a plain inverse has no meaning here
    L, C = models[0].backproject_cov(qe[:5])
    w = np.linalg.eigvalsh(uncertain_lines.reduced_cov(L, C))
    assert np.all(w[:, 1] < 1e-9 * w[:, 3])
    # the bound (20 %). 24 draws × 100 correlated pixels: the draws are the independent
    # units; a per-draw mean is ≈ 2 χ²₂ draws pooled (sd ≈ 0.7 of the ratio), so the 24-draw
    # mean has a standard error ≈ 0.15: the bound is ≈ 1.3 standard errors (the fixed seeds
    # make the test deterministic; the sandwich-less covariance fails it by 3.5 and 1.9)
    ratio_ref = np.mean(ref) / 2.0
    ratio_free = np.mean(free) / 2.0
    assert 0.8 <= ratio_ref <= 1.2, ratio_ref
    assert 0.8 <= ratio_free <= 1.2, ratio_free
