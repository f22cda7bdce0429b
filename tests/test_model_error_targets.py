"""The model-error test of a calibration that adjusted its target points (issue 14's model-error
test with issue 14's uncertain target points; issue 11's σ̂0 verdicts rest on it).

A board whose points are off their nominal positions, σ not stated: the calibration estimates
the points' σ (variance components, raycal.calibrate.target_variance) and corrects the points
(raycal.calibrate.warp). The model-error test must test that same estimation problem — the
residuals of the corrected points, the corrections' degrees of freedom counted — not the
nominal board at the adjusted solution. References: the simulation's truth (the exact test
linearised at the true camera, poses and point errors) and issue 14's Done-when (the true model
passes at α = 5 %, pinhole on the 190° fisheye is flagged)."""
from __future__ import annotations

import numpy as np

from raycal.analysis.model_error import image_cells, model_error
from raycal.calibrate import calibrate
from raycal.sim import presets

#: 1 mm point error on the 40 mm squares of the fisheye scene, 0.1 px pixel noise: the board's
#: error is several times the pixel noise in the image (it must be estimated to fit)
TARGET_SIGMA_M = 1e-3


def _board_with_errors(preset, seed, views=8, understated=1.0):
    """``raycal simulate --target-sigma`` data with the stated σ removed: the calibration must
    find and estimate it from the data. ``understated``: the pixel noise is this many times the
    σ its ``cov_px`` states (as the detector's covariances on real images)."""
    from raycal.observations import Observations, View
    sim = presets.simulate(preset, views=views, noise=0.1 * understated, seed=seed,
                           target_sigma=TARGET_SIGMA_M)
    for t in sim.observations.targets.values():
        t.extra.pop("point_sigma")
    if understated != 1.0:
        o = sim.observations
        sim.observations = Observations(o.image_size, o.targets, [
            View(v.image, v.target, v.ids, v.pixels, np.asarray(v.cov_px) / understated ** 2,
                 v.extra) for v in o.views], o.units, o.source)
    return sim


def _exact_reference_p(sim, adj, grid=(8, 6), min_count=5, pixel_factor=1.0):
    """The p-value of the exact test on this noise: the offset test of the calibration's own
    target-point adjustment linearised at the truth (true camera, true poses, corrections = the
    true point errors; the cells of the exact pixels), where the whitened residual is Qε and T
    is χ²(q) — nothing in it depends on the fit. ``pixel_factor``: the pixel rows' true variance
    factor (T / factor ~ χ²(q) up to the priors' share of the offsets' cofactor)."""
    from scipy.stats import chi2
    from raycal.solver.redundancy import offset_test
    obs = sim.observations
    cells = [image_cells(np.asarray(q), obs.image_size, grid) for q in sim.truth.exact_pixels]
    used = np.flatnonzero(np.bincount(np.concatenate(cells), minlength=grid[0] * grid[1]) >= min_count)
    lut = np.full(grid[0] * grid[1], -1)
    lut[used] = np.arange(len(used))
    prob = adj.problem
    g = np.array(adj.g, float)
    g[:prob.n_model] = np.r_[sim.camera.params, np.zeros(prob.n_model - len(sim.camera.params))]
    for v, col in prob.pose_col.items():
        g[col:col + 6] = sim.truth.poses[v]
    nominal = np.asarray(next(iter(obs.targets.values())).points)
    true_points = np.asarray(sim.truth.extra["true_points"])
    delta = np.array([true_points[p] - nominal[p] for _, p in prob.blocks])
    rows = np.full(prob.n_rows, -1)
    rows[prob.obs_row] = [lut[cells[v][k]] for v, k in zip(prob.o_view, prob.o_k)]
    t = offset_test(prob, g, delta, np.ones(prob.n_blocks, bool),
                    [np.ones(int(s), bool) for s in prob.sizes], adj.free,
                    [rows[a:a + s] for a, s in zip(prob.start, prob.sizes)], len(used))
    return chi2.sf(t["T"] / pixel_factor, t["q"])


def test_true_model_passes_with_estimated_target_sigma():
    """Kannala–Brandt (the true model of the 190° equidistant fisheye) on boards with 1 mm point
    errors, σ estimated (≈ 1 mm, within 15 % on every seed): the test is of the adjusted problem
    — its covariances agree with the residuals (the χ² reference applies; against the nominal
    board they did not: an F test whose σ̂ absorbed the board's error), its p-values are the
    exact test's on the same noise (median difference ≤ 0.05, as for the flat board in
    tests/test_model_error.py; measured 0.003; the nominal board's differed by 0.3) and it
    passes on ≥ 5 of 6 fixed seeds (issue 14: the true model passes at α = 5 %; 2 or more
    rejections in 6 have probability 3 % for a test at its level)."""
    from raycal.models import registry
    rej, dp = 0, []
    for seed in range(6):
        sim = _board_with_errors("thesis-fisheye190", seed)
        c = sim.camera
        true = registry.get("kannala-brandt")(np.r_[c.params, np.zeros(4)], c.image_size)
        res = calibrate(sim.observations, true.copy(), force=True)
        ts = res.model.metadata["target_sigma_mm"]
        assert ts["estimated"] and abs(ts["value"] / (1e3 * TARGET_SIGMA_M) - 1) < 0.15
        assert res.target_adjustment is not None
        me = model_error(res)
        assert me["method"] == "chi2"
        rej += me["verdict"] == "systematic"
        dp.append(abs(me["p_value"] - _exact_reference_p(sim, res.target_adjustment)))
    assert rej <= 1
    assert np.median(dp) <= 0.05


def test_flags_pinhole_on_the_fisheye_with_adjusted_target_points():
    """Pinhole on the 190° fisheye (issue 14's Done-when: flagged) with the same imperfect
    board: the target points' σ is estimated and the points adjusted (their corrections cannot
    take up the lens's misfit, which is the same at the same image position in every view, not
    at the same board point), and the test of the adjusted problem still flags it."""
    sim = _board_with_errors("thesis-fisheye190", 1, views=12)
    res = calibrate(sim.observations, "pinhole", force=True)
    assert res.target_adjustment is not None
    me = model_error(res)
    assert me["method"] in ("chi2", "nested-F")
    assert me["verdict"] == "systematic" and me["p_value"] < 1e-6 and me["systematic_px"] > 0.1


def test_pixel_noise_level_is_the_pixel_groups_own():
    """The same boards with the pixel covariances stating half the pixel noise's σ (0.1 px for
    0.2 px: the detector's covariances on real images are too small, issue 11). The target σ's
    estimate sets the priors' variance factor to 1 and keeps the pixel covariances, so the two
    groups' factors differ (≈ 4 and 1): the test must take the pixel group's own (the offsets
    compete with the pixel noise). Reference: the exact test at the truth with the true pixel
    factor 4. The F test estimates the factor the reference knows, so each seed's p scatters
    about the reference's (by ≈ 0.1 here, ~850 degrees of freedom) but without bias: the mean
    of p − p_ref over the 6 seeds lies within ±0.1 (measured −0.02; 12 seeds: +0.02). A factor
    pooled with the priors' was too small and biased p low (measured −0.27; over 12 seeds
    −0.20, the true model rejected in 3 of them)."""
    from raycal.models import registry
    dp = []
    for seed in range(6):
        sim = _board_with_errors("thesis-fisheye190", seed, understated=2.0)
        c = sim.camera
        true = registry.get("kannala-brandt")(np.r_[c.params, np.zeros(4)], c.image_size)
        res = calibrate(sim.observations, true.copy(), force=True)
        assert res.model.metadata["target_sigma_mm"]["estimated"]
        me = model_error(res)
        assert me["method"] == "nested-F"       # the covariances disagree with the residuals
        dp.append(me["p_value"] - _exact_reference_p(sim, res.target_adjustment,
                                                     pixel_factor=4.0))
    assert abs(np.mean(dp)) <= 0.1
