"""The covariance of the surface *shrunk toward its parametric start* (issue 12: predicted ray
uncertainty honest). The surface pipeline fits a parametric start to the corners, converts it
to the grid and adjusts the surface with a prior toward it (:mod:`raycal.calibrate.surface.
shrinkage`); the start is itself a noisy estimate from the same corners, so the reported
covariance must carry its scatter (:func:`raycal.calibrate.surface.ba.start_aware_covariance`).
Checked here: the algebra of the pose-free reduction against the full formula, that formula
against a linear-Gaussian Monte Carlo, and the whole pipeline (start, shrinkage, adjustment)
against the truth of a simulation over noise draws."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from raycal.analysis.ray_mahalanobis import ray_mahalanobis
from raycal.calibrate import calibrate
from raycal.calibrate.surface.ba import start_aware_covariance
from raycal.calibrate.surface.frame_gauge import aligned_covariance
from raycal.geometry import so3
from raycal.sim import presets


def _linear_problem(rng, nc=14, npose=6, k=4, nobs=60):
    """A linear-Gaussian stand-in for the adjustment: data Jacobian ``J`` over ``nc`` control and
    ``npose`` pose columns, a start span ``F_c`` (k columns) on the controls, every pose column
    free in the start (as a parametric start's poses), a diagonal prior ``W`` on some controls."""
    J = rng.normal(size=(nobs, nc + npose))
    Fc = rng.normal(size=(nc, k))
    pc = np.array([0, 2, 3, 7, 8, 11, 13])
    pw = rng.uniform(0.5, 50.0, len(pc))
    W = np.zeros((nc + npose, nc + npose))
    W[pc, pc] = pw
    Ff = np.zeros((nc + npose, k + npose))
    Ff[:nc, :k] = Fc
    Ff[nc:, k:] = np.eye(npose)
    return J, Fc, Ff, pc, pw, W


def test_reduced_formula_equals_full_and_monte_carlo():
    """The control block computed from the poses' Schur complement (no pose block formed)
    equals the full formula ``Σ_s + H⁻¹ (A − A Σ_s A) H⁻¹`` to rounding, and that formula is the
    covariance over noise draws of ``θ̂ = argmin |Jθ − y|² + |θ − θ_s|²_W`` with ``θ_s`` the
    least-squares fit of the same ``y`` in the start's span (the simulation's truth: 20000 draws
    estimate each variance to ≈ 1 %, bound 5 %)."""
    rng = np.random.default_rng(4)
    J, Fc, Ff, pc, pw, W = _linear_problem(rng)
    nc = Fc.shape[0]
    A = J.T @ J
    H = A + W
    Hi = np.linalg.inv(H)
    Ss = Ff @ np.linalg.inv(Ff.T @ A @ Ff) @ Ff.T
    full = Ss + Hi @ (A - A @ Ss @ A) @ Hi
    S = H[:nc, :nc] - H[:nc, nc:] @ np.linalg.solve(H[nc:, nc:], H[nc:, :nc])
    red = start_aware_covariance(S, np.linalg.inv(S), pc, pw, Fc)
    assert np.allclose(red, full[:nc, :nc], rtol=1e-9, atol=1e-12 * np.abs(full).max())
    # Monte Carlo (truth θ = 0, unit noise): the start from the same draws, then the shrunk fit
    n = 20000
    y = rng.normal(size=(n, J.shape[0]))
    ks = np.linalg.solve(Ff.T @ A @ Ff, (J @ Ff).T @ y.T)            # (k + npose, n)
    th_s = Ff @ ks
    th = Hi @ (J.T @ y.T + W @ th_s)
    emp = np.cov(th[:nc])
    assert np.allclose(np.diag(emp) / np.diag(red), 1.0, atol=0.05), np.diag(emp) / np.diag(red)
    # the sandwich with the prior's centre taken as given (the covariance before) is not it
    sand = (Hi @ A @ Hi)[:nc, :nc]
    assert np.max(np.abs(np.diag(sand) / np.diag(emp) - 1)) > 0.2


def test_start_aligned_formula_equals_monte_carlo():
    """The covariance in the start's frame (:mod:`raycal.calibrate.surface.frame_gauge`): the
    estimate ``θ̂`` turned by the (linearised) Kabsch rotation ``P (θ_s − θ̂)`` onto its start
    ``θ_s = F_k β_k + G β_ω`` and measured against the truth in the start model's own frame
    (``− G β_ω``) is ``θ_c = (I − G P) θ̂ + G P F_k β_k``; the formula against 20000 draws of the
    linear-Gaussian problem (the simulation's truth: ≈ 1 % per variance, bound 5 %), and the
    reference-view gauge's covariance (the one reported before) is not it."""
    rng = np.random.default_rng(7)
    J, Fc, Ff, pc, pw, W = _linear_problem(rng, k=5)
    nc = Fc.shape[0]
    G = Fc[:, 2:]                                    # the last 3 span columns: the rotation
    P = rng.normal(size=(3, nc))
    P = np.linalg.solve(P @ G, P)                    # any left inverse of G, as Kabsch's
    A = J.T @ J
    H = A + W
    S = H[:nc, :nc] - H[:nc, nc:] @ np.linalg.solve(H[nc:, nc:], H[nc:, :nc])
    red, Sb = start_aware_covariance(S, np.linalg.inv(S), pc, pw, Fc, return_start=True)
    Fk = Fc[:, :2]
    pred = aligned_covariance(red, P, G, Fk, Sb[:2, :2])
    n = 20000
    y = rng.normal(size=(n, J.shape[0]))
    ks = np.linalg.solve(Ff.T @ A @ Ff, (J @ Ff).T @ y.T)
    th = np.linalg.solve(H, J.T @ y.T + W @ (Ff @ ks))[:nc]
    thc = th - G @ (P @ th) + G @ (P @ (Fk @ ks[:2]))
    emp = np.cov(thc)
    assert np.allclose(np.diag(emp) / np.diag(pred), 1.0, atol=0.05), np.diag(emp) / np.diag(pred)
    assert np.max(np.abs(np.diag(red) / np.diag(emp) - 1)) > 0.2


#: noise draws of the pipeline test and its scene (5 views of the simulated fisheye)
DRAWS = 10
VIEWS = 5


@pytest.fixture(scope="module")
def shrunk_draws():
    """``DRAWS`` noise draws (σ = 0.1 px, known) of one 5-view fisheye scene, each calibrated by
    the surface pipeline from a kannala-brandt start (central; plain least squares, no
    rejection, so that nothing but the noise differs between draws)."""
    sim = presets.simulate("thesis-fisheye190", views=VIEWS, noise=0.0, seed=3)
    obs = sim.observations
    rng = np.random.default_rng(0)
    q = np.concatenate([v.pixels for v in obs.views])
    qe = q[rng.choice(len(q), 100, replace=False)]
    out = []
    for _ in range(DRAWS):
        views = [dataclasses.replace(v, pixels=v.pixels + rng.normal(0.0, 0.1, v.pixels.shape),
                                     cov_px=np.broadcast_to(0.01 * np.eye(2), (v.n, 2, 2)).copy())
                 for v in obs.views]
        res = calibrate(dataclasses.replace(obs, views=views), "surface",
                        config={"central": "true", "init": "kannala-brandt"},
                        loss="linear", reject=False)
        out.append(res)
    return sim, qe, out


def test_shrunk_surface_ray_mahalanobis_is_honest(shrunk_draws):
    """The true rays' squared Mahalanobis distance from the calibrated ones (reduced 4-D line
    space, frame rotation removed; rank 2 per ray, a central surface) over the draws, each with
    its shrinkage step: mean d²/rank within 20 % of 1 (the χ² expectation; the truth is the
    simulation's camera). Measured 0.96 (10 draws). Not asserted: in the frame the model is
    reported in (``raycal compare``'s, no alignment) 1.32 ± 0.21 — there each draw's mean is
    dominated by the start's intrinsic error shared by every pixel, and the kannala-brandt start
    alone gives 1.60 on the same draws (1.39 ± 0.24 over 20): at 5 views the start's own
    covariance is that optimistic, not the surface's (its frame rotation:
    :func:`test_reported_frame_rotation_is_the_starts`). The covariance before, the data's (the unregularised adjustment's, its prior on the
    ~350 of ~380 unsupported control points taken as exact), gave 1.54 and 3.55: the start's
    scatter, where the estimate sits, was missing."""
    sim, qe, draws = shrunk_draws
    free, ref = [], []
    for res in draws:
        sh = res.info["prior_toward_start"]["directions"]
        assert sh["weight"] > 0                  # the shrinkage step is exercised
        assert res.info["covariance"].startswith("the estimate's shrunk toward the start")
        rv = res.info["reference_view"]
        Ra = so3.exp(res.poses[rv, :3]) @ so3.exp(sim.poses[rv, :3]).T
        r = ray_mahalanobis(sim.camera, res.model, qe, R=Ra, gauge="free", central=True)
        assert r["dropped"] == 0 and np.all(r["rank"] == 2)
        free.append(r["ratio"])
        ref.append(ray_mahalanobis(sim.camera, res.model, qe, R=Ra, central=True)["ratio"])
    # 10 draws: the per-draw ratio scatters by ≈ 0.22 (the start's ~10 determined directions
    # are shared by every pixel), the mean by ≈ 0.07: the bound is ≈ 3 standard errors; the
    # old covariance (1.54) lies ≈ 5 standard errors beyond it
    assert 0.8 <= np.mean(free) <= 1.2, (np.mean(free), free, np.mean(ref))


def _kabsch_rotation_cov(model, qe):
    """Covariance (rad²) of the frame rotation that a parametric ``model``'s parameter
    covariance implies for its rays at ``qe`` (the Kabsch rotation of the perturbed rays onto
    the estimated ones, linearised by central differences at 1e-3 σ per parameter)."""
    from raycal.analysis.compare import frame_alignment
    p0 = np.asarray(model.params, float)
    C = np.asarray(model.covariance, float)
    L0 = model.backproject(qe)
    Jw = np.zeros((3, len(p0)))
    for j in np.flatnonzero(np.diag(C) > 0):
        h = 1e-3 * np.sqrt(C[j, j])
        dp = np.zeros_like(p0)
        dp[j] = h
        w = [so3.log(frame_alignment(model.with_params(p0 + s * dp).backproject(qe), L0)[0])
             for s in (1, -1)]
        Jw[:, j] = (w[0] - w[1]) / (2 * h)
    return Jw @ C @ Jw.T


def test_reported_frame_rotation_is_the_starts(shrunk_draws):
    """The surface is reported in its start's frame (turned onto the start's rays by the Kabsch
    rotation over the observed pixels), so the uncertainty of that rotation is the start's own
    (kannala-brandt's principal point and focal lengths seen as a rotation of its rays), not the
    reference board's orientation that the adjustment's gauge holds (to first order the
    surface's own rotation cancels: ``P (I − G P) = 0``, :mod:`raycal.calibrate.surface.
    frame_gauge`). The surface's 3×3 covariance of that rotation against kannala-brandt's own,
    calibrated on the same draw with the same settings (its parameter covariance, which the
    start's span reproduces to 0.1 %, BENCHMARKS): generalised eigenvalues within 5 %. Measured
    0.990–0.999; the reference-view gauge's covariance (reported before) gave 1.6e3, 3.4 and 0.72
    (the roll about the optical axis: the board's, not the lens's)."""
    from raycal.calibrate.surface.frame_gauge import kabsch_operator
    _, _, draws = shrunk_draws
    res = draws[0]
    qa = np.concatenate([v.pixels for v in res.observations.views])
    kb = calibrate(res.observations, "kannala-brandt", loss="linear", reject=False)
    P = kabsch_operator(res.model, qa)
    Cs = P @ np.asarray(res.model.covariance) @ P.T
    Ck = _kabsch_rotation_cov(kb.model, qa)
    ev = np.linalg.eigvals(np.linalg.solve(Ck, Cs)).real
    assert np.all(np.abs(ev - 1) < 0.05), ev
