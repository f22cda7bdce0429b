"""The model-error test (issue 14): systematic structure in the residual field, pooled over views.

References: simulations whose truth is known — the model that generated the data must pass (at
α = 5 % in ≥ 95 % of seeds), a model that cannot represent the lens must be flagged: pinhole on
the 190° fisheye of 000 §5.1.3.1, Kannala–Brandt on the blob camera of 001 §7.3."""
from __future__ import annotations

import numpy as np
import pytest

from raycal.analysis.model_error import image_cells, model_error
from raycal.calibrate import calibrate
from raycal.sim import presets


def _test(preset, model, seed, views=12):
    sim = presets.simulate(preset, views=views, noise=0.1, seed=seed)
    return model_error(calibrate(sim.observations, model, force=True))


@pytest.mark.parametrize("preset,model", [("thesis-fisheye190", "pinhole"),
                                          ("thesis-mpc-blobs", "kannala-brandt")])
def test_flags_a_model_that_cannot_represent_the_lens(preset, model):
    me = _test(preset, model, 0)
    assert me["verdict"] == "systematic" and me["p_value"] < 0.05 and me["systematic_px"] > 0.02


def _exact_reference_p(sim, true, grid=(8, 6), min_count=5):
    """The p-value of an exact test on the noise of ``sim``: the offset test linearised at the
    truth (residual Qε, T exactly χ²(q)) with the cells of the exact pixels and every point —
    nothing in it depends on the noise (benchmarks/bench_statistics.py, the same reference)."""
    from scipy.stats import chi2
    from raycal.calibrate.problem import ReprojectionProblem
    from raycal.solver.redundancy import offset_test
    obs = sim.observations
    cells = [image_cells(np.asarray(q), obs.image_size, grid) for q in sim.truth.exact_pixels]
    used = np.flatnonzero(np.bincount(np.concatenate(cells), minlength=grid[0] * grid[1]) >= min_count)
    lut = np.full(grid[0] * grid[1], -1)
    lut[used] = np.arange(len(used))
    data = [(obs.object_points(v), np.asarray(v.pixels), v.cov_px) for v in obs.views]
    P = np.asarray(sim.truth.poses, float)
    t = offset_test(ReprojectionProblem(true, data), true.params, P, np.ones(len(P), bool),
                    [np.ones(len(v.ids), bool) for v in obs.views], np.ones(true.n_params, bool),
                    [lut[c] for c in cells], len(used))
    return chi2.sf(t["T"], t["q"])


def test_true_model_passes_in_95_percent_of_seeds():
    """Kannala–Brandt, the true model of the 190° equidistant fisheye (k = 0), on 20 seeds: it
    passes in ≥ 19 of them (issue 14: ≥ 95 % of seeds at α = 5 %; these seeds are fixed, so the
    count is deterministic), and its p-values are an exact test's on the same noise (the
    reference above): median difference ≤ 0.05 (1000 seeds in BENCHMARKS.md: 0.01; a statistic
    that miscounts what the fit absorbs is off by far more — the unprojected T at the truth was
    18 too large in the test below). Calibrated from the true camera (the least-squares minimum
    the pipeline also reaches: the same verdict on each of these seeds; the benchmark runs the
    pipeline)."""
    from raycal.models import registry
    rej, dp = 0, []
    for seed in range(20):
        sim = presets.simulate("thesis-fisheye190", views=12, noise=0.1, seed=seed)
        c = sim.camera
        true = registry.get("kannala-brandt")(np.r_[c.params, np.zeros(4)], c.image_size)
        me = model_error(calibrate(sim.observations, true.copy(), force=True))
        assert me["method"] == "chi2"
        rej += me["verdict"] == "systematic"
        dp.append(abs(me["p_value"] - _exact_reference_p(sim, true)))
    assert rej <= 1
    assert np.median(dp) <= 0.05


@pytest.mark.parametrize("with_cov", [False, True])
def test_noise_only_residuals_have_the_nominal_level(with_cov):
    """Without any fit, pure noise residuals give F ~ F(2C, 2(N − C)) (χ²(2C) with their
    covariances given): rejections at α = 5 % in 5 % of trials (binomial 3σ band, 400 trials)."""
    from types import SimpleNamespace
    from raycal.observations import Observations, Target, View
    rng = np.random.default_rng(0)
    t = Target("t", "points", np.arange(300), rng.uniform(size=(300, 3)), {})
    rej = 0
    for k in range(400):
        q = rng.uniform([0, 0], [640, 480], (300, 2))
        v = View("a", "t", np.arange(300), q, np.tile(np.eye(2) * 0.09, (300, 1, 1)) if with_cov else None)
        res = SimpleNamespace(observations=Observations((640, 480), {"t": t}, [v]),
                              residuals=[rng.normal(0, 0.3, (300, 2))], inliers=[np.ones(300, bool)])
        rej += model_error(res)["verdict"] == "systematic"
    assert abs(rej / 400 - 0.05) <= 3 * np.sqrt(0.05 * 0.95 / 400)


def _fitted(seed, cov, views=4, sigma=0.3):
    """A plain least-squares pinhole calibration from the truth's start on a small board (fast):
    the residuals a fit that is right leaves, with the correlations the fit induces."""
    from types import SimpleNamespace
    from raycal.calibrate.problem import ReprojectionProblem
    from raycal.models import registry
    from raycal.observations import Observations, View, chessboard_target
    from raycal.sim import observe, poses
    from raycal.solver import solve
    truth = registry.get("pinhole")([600.0, 602.0, 322.0, 238.0, -0.25, 0.1, 0.0, 0.0, 0.0], (640, 480))
    board = chessboard_target(8, 6, 0.04)
    P = poses.balanced(truth, board, views, (0.4, 0.5, 0.6), seed=seed)
    obs, tr = observe.observe(truth, board, P, noise=sigma, seed=seed)
    if not cov:
        obs = Observations(obs.image_size, obs.targets, [View(v.image, v.target, v.ids, v.pixels, None, {})
                                                         for v in obs.views], obs.units, obs.source)
    data = [(obs.object_points(v), np.asarray(v.pixels), v.cov_px) for v in obs.views]
    free = np.array([True] * 6 + [False] * 3)
    sol = solve(ReprojectionProblem(truth, data), truth.params, tr.poses, free=free, loss="linear",
                reject=False)
    m = truth.with_params(sol.g, covariance=sol.cov_global)
    return SimpleNamespace(model=m, poses=sol.L, residuals=sol.residuals, inliers=sol.inliers,
                           observations=obs)


@pytest.mark.parametrize("cov", [True, False])
def test_null_distribution_of_a_fitted_calibration(cov):
    """After a fit of the right model the test's p-values are uniform (KS, 24 seeds): its
    degrees of freedom count what the parameters absorb and its cofactor carries the fit's
    correlations between neighbouring residuals. The plain ANOVA of the same cell means (the
    test without either) is not uniform: it is conservative — the reason for the nested test
    (measured: mean p 0.80 with covariances, 0.72 without, over 30 seeds)."""
    from scipy import stats
    from types import SimpleNamespace
    ps, pa = [], []
    for seed in range(24):
        res = _fitted(seed, cov)
        me = model_error(res)
        assert me["method"] == ("chi2" if cov else "nested-F")
        ps.append(me["p_value"])
        bare = SimpleNamespace(observations=res.observations, residuals=res.residuals,
                               inliers=res.inliers)
        pa.append(model_error(bare)["p_value"])
    assert stats.kstest(ps, "uniform").pvalue > 0.01
    if cov:      # mean of uniform p: 0.5 ± 3 sd of the mean of 24
        assert np.mean(pa) > 0.5 + 3 * np.sqrt(1 / 12 / 24)      # conservative: p biased up


def test_auto_prefers_the_simplest_as_good_candidate_that_fits(monkeypatch):
    """Pinhole and Kannala–Brandt given the same held-out folds and pinhole the fewer parameters
    (so the one-SE rule alone takes pinhole): on the 190° fisheye pinhole leaves systematic error or cannot be fitted,
    Kannala–Brandt (the true model) fits — auto takes it and records both verdicts."""
    import importlib
    ev_mod = importlib.import_module("raycal.analysis.evaluate")
    select = importlib.import_module("raycal.analysis.select")
    f = [0.02, 0.03, 0.025]
    monkeypatch.setattr(ev_mod, "cross_validate", lambda obs, name, k, seed: {
        "rms_px": 0.15, "unprojectable": 0, "score_px": 0.15,
        "n_params": {"pinhole": 7, "kannala-brandt": 8}[name],     # pinhole made the simpler
        "folds": [{"mse_px2": x} for x in f]})
    sim = presets.simulate("thesis-fisheye190", views=8, noise=0.1, seed=0)
    sel = select.select_model(sim.observations, ["pinhole", "kannala-brandt"], k=3)
    rows = {t["model"]: t for t in sel["table"]}
    assert rows["pinhole"]["n_params"] < rows["kannala-brandt"]["n_params"]
    assert sel["model"] == "kannala-brandt" and rows["kannala-brandt"]["model_error"]["verdict"] == "fits"
    assert (rows["pinhole"]["model_error"] or {}).get("verdict") != "fits"
    assert not any("model-error" in w for w in sel["warnings"])


def test_auto_warns_when_no_candidate_fits(monkeypatch):
    """The blob camera (001 §7.3): no parametric candidate represents its local distortions;
    auto keeps the one-SE choice and says how much systematic error it leaves."""
    import importlib
    ev_mod = importlib.import_module("raycal.analysis.evaluate")
    select = importlib.import_module("raycal.analysis.select")
    monkeypatch.setattr(ev_mod, "cross_validate", lambda obs, name, k, seed: {
        "rms_px": 0.5, "unprojectable": 0, "score_px": 0.5, "n_params": 8,
        "folds": [{"mse_px2": x} for x in (0.2, 0.3, 0.25)]})
    sim = presets.simulate("thesis-mpc-blobs", views=8, noise=0.1, seed=0)
    sel = select.select_model(sim.observations, ["kannala-brandt"], k=3)
    assert sel["model"] == "kannala-brandt"
    assert sel["table"][0]["model_error"]["verdict"] == "systematic"
    assert any("model-error test" in w and "px of systematic error" in w for w in sel["warnings"])


def test_ff_applies_the_field_only_where_the_base_model_is_systematic():
    """Kannala–Brandt+ff on the 190° fisheye whose true model is Kannala–Brandt: the base fits,
    the field stays zero (the refined model projects as the base); on the blob camera the base is
    systematic, the field is applied and the systematic error left is smaller after."""
    sim = presets.simulate("thesis-fisheye190", views=8, noise=0.1, seed=0)
    res = calibrate(sim.observations, "kannala-brandt+ff")
    g = res.info["free_function_gate"]
    assert g["applied"] is False and g["before"]["verdict"] == "fits"
    P = np.array([[0.1, -0.2, 1.0], [0.5, 0.3, 0.4]])
    np.testing.assert_allclose(res.model.project(P), res.model.base.project(P), atol=1e-9)
    sim = presets.simulate("thesis-mpc-blobs", views=8, noise=0.1, seed=0)
    res = calibrate(sim.observations, "kannala-brandt+ff", force=True,
                    ff_options={"guard": False, "n": 16, "step": 8})
    g = res.info["free_function_gate"]
    assert g["applied"] is True and g["before"]["verdict"] == "systematic"
    assert g["after"]["systematic_px"] < 0.5 * g["before"]["systematic_px"]


def _small_problem(seed, sigma=0.3, views=4):
    """A small pinhole problem with its truth and its plain least-squares solution."""
    from raycal.calibrate.problem import ReprojectionProblem
    from raycal.models import registry
    from raycal.observations import chessboard_target
    from raycal.sim import observe, poses
    from raycal.solver import solve
    truth = registry.get("pinhole")([600.0, 602.0, 322.0, 238.0, -0.25, 0.1, 0.0, 0.0, 0.0], (640, 480))
    board = chessboard_target(8, 6, 0.04)
    P = poses.balanced(truth, board, views, (0.4, 0.5, 0.6), seed=seed)
    obs, tr = observe.observe(truth, board, P, noise=sigma, seed=seed)
    data = [(obs.object_points(v), np.asarray(v.pixels), v.cov_px) for v in obs.views]
    prob = ReprojectionProblem(truth, data)
    free = np.array([True] * 6 + [False] * 3)
    sol = solve(prob, truth.params, tr.poses, free=free, loss="linear", reject=False)
    groups = [image_cells(np.asarray(v.pixels), obs.image_size, (4, 3)) for v in obs.views]
    return prob, truth, tr, sol, free, groups


def test_offset_statistic_is_the_linearised_models_wherever_it_is_linearised():
    """``offset_test`` at the truth, where the whitened residual is the noise ε itself, must give
    the linear model's statistic εᵀ QC (CᵀQC)⁺ CᵀQ ε (Q = I − J (JᵀJ)⁺ Jᵀ: computed densely
    here from the problem's Jacobian) — exactly χ²(q) — and at the least-squares solution the
    same up to the model's nonlinearity. (Without the Gauss–Newton projection of the residual it
    used Cᵀε at the truth: a statistic with the parameters' part of the noise in it.)"""
    from raycal.solver.redundancy import offset_test
    prob, truth, tr, sol, free, groups = _small_problem(3)
    B = prob.n_blocks
    act, masks = np.ones(B, bool), [np.ones(len(g), bool) for g in groups]
    at_truth = offset_test(prob, truth.params, tr.poses, act, masks, free, groups, 12)
    at_sol = offset_test(prob, sol.g, sol.L, act, masks, free, groups, 12)
    # dense: whitened residual, Jacobian (free globals | 6 pose columns per view) and offsets' design
    ev = prob.evaluate(truth.params, tr.poses, True)
    n = sum(len(r) for r, _, _ in ev)
    J = np.zeros((2 * n, int(free.sum()) + 6 * B))
    C = np.zeros((2 * n, 2 * 12))
    eps = np.zeros(2 * n)
    k = 0
    for b, (r, Jg, Jl) in enumerate(ev):
        W = prob.sqrt_info(b)
        for i in range(len(r)):
            rows = slice(2 * k, 2 * k + 2)
            J[rows, :free.sum()] = W[i] @ Jg[i][:, free]
            J[rows, free.sum() + 6 * b:free.sum() + 6 * b + 6] = W[i] @ Jl[i]
            C[rows, 2 * groups[b][i]:2 * groups[b][i] + 2] = W[i]
            eps[rows] = W[i] @ r[i]
            k += 1
    U = np.linalg.svd(J, full_matrices=False)[0]
    QC = C - U @ (U.T @ C)
    w = QC.T @ eps
    T_dense = float(w @ np.linalg.pinv(C.T @ QC, rcond=1e-9) @ w)
    assert at_truth["q"] == np.linalg.matrix_rank(C.T @ QC) == at_sol["q"]
    np.testing.assert_allclose(at_truth["T"], T_dense, rtol=1e-8)
    # the model's nonlinearity over σ = 0.3 px (k1 = −0.25, boards at 0.4 m) moves T by less
    # than a tenth of its null spread √(2q) (measured 0.19 of 6.3): p by a few per mille
    assert abs(at_sol["T"] - at_truth["T"]) < 0.1 * np.sqrt(2 * at_sol["q"])


def test_a_test_without_power_is_not_a_fit():
    # a grid so fine (32 × 24 cells, one point each may count) that the per-cell offsets leave
    # the fit of 3 simulated views (134 points) no redundancy (240 testable offsets against a
    # redundancy of 241; the F test needs ≥ 2 beside them): the test has no power and says so
    # (one line, InputError) instead of the cell means' analysis of variance, which ignores
    # what the fit absorbs, reading "fits" (what a 4-view surface fit reported: p = 1 at σ̂0
    # 9.6). (That analysis's rejection still stands: test_flags_a_model_that_cannot_represent)
    from raycal.calibrate import calibrate
    from raycal.errors import InputError
    from raycal.sim import presets
    sim = presets.simulate("thesis-pinhole", views=3, noise=0.05, seed=1)
    res = calibrate(sim.observations, "pinhole", target_sigma=0.0)
    with pytest.raises(InputError, match="no redundancy"):
        model_error(res, grid=(32, 24), min_count=1)
    assert model_error(res)["verdict"] in ("fits", "systematic")     # the default grid tests
