"""Monte Carlo check of the surface adjustment's ray covariance (issue 12: predicted ray
uncertainty honest). The truth is a surface model itself (corners projected through it, so the
model class is exact and the only error is the noise); each draw adds σ = 0.1 px to the corners
and adjusts control points and poses from the truth. The predicted covariance of the ray
directions (tangent plane, 2-D: central) is compared with their scatter over the draws."""
from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_limits

from raycal.calibrate.init import plane_frame
from raycal.calibrate.surface import ba
from raycal.geometry import so3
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


def test_predicted_ray_covariance_matches_monte_carlo():
    """Trace of the predicted direction covariance over 100 observed pixels against the
    empirical one over 24 noise draws: within [0.8, 1.25] (the simulation's truth; 24 draws of
    2-D errors at 100 correlated pixels estimate the trace to ≈ ±10 %). 8 views on an 8×8 grid
    leave about half the control points to the prior: before the sandwich covariance
    (``ba.SANDWICH``), counting the prior as an observation, the ratio was 1.9."""
    surf, base, R0, t0 = _truth_problem()
    ref = int(np.argmax([len(b[1]) for b in base]))
    rng = np.random.default_rng(0)
    qe = np.concatenate([b[1] for b in base])
    qe = qe[rng.choice(len(qe), 100, replace=False)]
    dt = surf.backproject(qe)[:, :3]
    dt /= np.linalg.norm(dt, axis=1, keepdims=True)
    B = np.stack([np.linalg.svd(x[None, :])[2][1:] for x in dt])       # tangent bases (n, 2, 3)
    K = 24
    err, pred = [], []
    for _ in range(K):
        views = [(X, q + rng.normal(0.0, 0.1, q.shape), None) for X, q in base]
        prob = ba.SurfaceBA(surf, views, R0, t0, central=True, ref_view=ref)
        out = ba.adjust(prob, loss="linear", reject=False)
        m = surf.with_params(out.ctrl.reshape(-1))
        m.covariance = out.ctrl_cov
        with threadpool_limits(1, user_api="blas"):   # 100 small products: no thread waits
            L, C = m.backproject_cov(qe)
        d = L[:, :3] / np.linalg.norm(L[:, :3], axis=1, keepdims=True)
        err.append(np.einsum("nij,nj->ni", B, d - dt))
        pred.append(np.trace(B @ C[:, :3, :3] @ np.swapaxes(B, 1, 2), axis1=1, axis2=2))
    assert prob.regularised.sum() >= 16          # the prior is exercised
    err = np.array(err)
    ratio = np.mean(pred, 0).sum() / (np.sum(err ** 2) / K)
    assert 0.8 <= ratio <= 1.25, ratio
