"""Data snooping (issue 14): Baarda's w-test / Pope's τ-test on standardised residuals after the
robust stage.

References: the dense hat matrix ``J (JᵀJ)⁻¹ Jᵀ`` of the same problem (the sparse Schur
computation must equal it); the exact null distributions of the tests (χ²(2) for w², Beta(1,
(f−2)/2) for τ²/f) on simulations with Gaussian noise of known σ; and simulations with injected
gross errors whose truth (which points are outliers) is known."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from raycal.calibrate import calibrate
from raycal.calibrate.problem import ReprojectionProblem
from raycal.calibrate.snooping import rejected_file, standardised
from raycal.models import registry
from raycal.observations import Observations, View, chessboard_target
from raycal.sim import observe, poses, presets
from raycal.solver import solve
from raycal.solver.redundancy import hat_blocks

from conftest import cli_env

TRUTH = registry.get("pinhole")([600.0, 602.0, 322.0, 238.0, -0.25, 0.1, 0.0, 0.0, 0.0], (640, 480))
FREE = np.array([True] * 5 + [False] * 4)           # fx fy cx cy k1


def _solution(seed, sigma=0.3, views=5, cols=4, rows=3, cov=True):
    """Plain least squares from the truth on a small board (few points per view: low
    redundancy, where raw and standardised residuals differ most)."""
    board = chessboard_target(cols, rows, 0.08)
    P = poses.balanced(TRUTH, board, views, (0.5, 0.6, 0.7), seed=seed)
    obs, truth = observe.observe(TRUTH, board, P, noise=sigma, seed=seed)
    data = [(obs.object_points(v), np.asarray(v.pixels), v.cov_px if cov else None) for v in obs.views]
    prob = ReprojectionProblem(TRUTH, data)
    sol = solve(prob, TRUTH.params, truth.poses, free=FREE, loss="linear", reject=False)
    return prob, sol


def test_hat_blocks_equal_the_dense_hat_matrix():
    """The per-point 2×2 blocks from the Schur structure equal those of the dense
    ``J N⁻¹ Jᵀ`` (in-fit points) and the prediction blocks of a point left out; the redundancy
    numbers sum to the redundancy f = n_obs − n_unknowns."""
    prob, sol = _solution(0)
    masks = [m.copy() for m in sol.inliers]
    masks[1][2] = False                                 # one point left out
    hb = hat_blocks(prob, sol.g, sol.L, sol.active, masks, FREE)
    # dense whitened Jacobian over every point: [global free | 6 per view]
    V, nf = prob.n_blocks, int(FREE.sum())
    rows, inrow = [], []
    for b, (r, Jg, Jl) in enumerate(prob.evaluate(sol.g, sol.L, True)):
        W = prob.sqrt_info(b)
        for k in range(len(r)):
            J = np.zeros((2, nf + 6 * V))
            J[:, :nf] = W[k] @ Jg[k][:, FREE]
            J[:, nf + 6 * b:nf + 6 * b + 6] = W[k] @ Jl[k]
            rows.append(J)
            inrow.append(masks[b][k])
    Jall = np.concatenate(rows)
    inr = np.repeat(inrow, 2)
    N = Jall[inr].T @ Jall[inr]
    H = Jall @ np.linalg.solve(N, Jall.T)
    k = 0
    tr = 0.0
    for b in range(V):
        h, _ = hb[b]
        for j in range(len(h)):
            np.testing.assert_allclose(h[j], H[2 * k:2 * k + 2, 2 * k:2 * k + 2], atol=1e-9)
            if masks[b][j]:
                tr += 2 - np.trace(h[j])
            k += 1
    assert tr == pytest.approx(int(inr.sum()) - nf - 6 * V, abs=1e-6)


def _pooled(cov, seeds=range(10)):
    out = []
    for s in seeds:
        prob, sol = _solution(s, cov=cov)
        t, known, s0, f = standardised(prob, sol, free=FREE)
        assert known == cov
        for b, d in t.items():
            e = sol.residuals[b]
            W = prob.sqrt_info(b)
            raw2 = np.sum(e ** 2, 1) / 0.3 ** 2 if W is not None else np.sum(e ** 2, 1) / s0 ** 2
            out.append(np.stack([d["T"] if known else d["T"] / s0 ** 2, d["p"], raw2], 1))
    return np.concatenate(out)


def test_baarda_w_has_its_chi2_null_distribution():
    """Known σ: w² = eᵀ Q⁻¹ e ~ χ²(2) for each point (the standardisation by the redundancy
    numbers); the raw |e|²/σ² is visibly smaller (mean 2·r̄ < 2) — the reason for standardising."""
    a = _pooled(cov=True)
    n = len(a)
    assert abs(a[:, 0].mean() - 2.0) < 4 * 2.0 / np.sqrt(n)        # χ²(2): mean 2, sd 2
    assert stats.kstest(a[:, 0], stats.chi2(2).cdf).pvalue > 1e-3
    assert a[:, 2].mean() < 2.0 - 4 * 2.0 / np.sqrt(n)              # unstandardised: biased low
    assert stats.kstest(a[:, 1], "uniform").pvalue > 1e-3           # p-values uniform


def test_pope_tau_has_its_beta_null_distribution():
    """σ estimated (no covariances): τ² = T/σ̂0², p-values from Beta(1, (f−2)/2) are uniform."""
    a = _pooled(cov=False)
    assert stats.kstest(a[:, 1], "uniform").pvalue > 1e-3
    assert abs(a[:, 0].mean() - 2.0) < 4 * 2.0 / np.sqrt(len(a))


def _inject(obs, frac, lo, hi, seed):
    """Gross errors of uniform magnitude in [lo, hi] px, uniform direction, on a fraction of the
    points; the truth flags."""
    rng = np.random.default_rng(seed)
    views, flags = [], []
    for v in obs.views:
        q = np.array(v.pixels, float)
        out = rng.uniform(size=len(q)) < frac
        ang = rng.uniform(0, 2 * np.pi, out.sum())
        q[out] += np.stack([np.cos(ang), np.sin(ang)], -1) * rng.uniform(lo, hi, out.sum())[:, None]
        views.append(View(v.image, v.target, v.ids, q, v.cov_px, {}))
        flags.append(out)
    return Observations(obs.image_size, obs.targets, views, obs.units, obs.source), flags


@pytest.mark.parametrize("cov", [True, False])
def test_injected_gross_errors_are_flagged(cov):
    """1 % gross errors of 3–30 px (10–100 σ at σ = 0.3 px) on the 190° fisheye: ≥ 95 % flagged,
    < 1 % of the inliers flagged, final RMS within 1.1× of the outlier-free calibration
    (issue 14's criterion); each reported point's test value exceeds the critical value."""
    sim = presets.simulate("thesis-fisheye190", views=12, noise=0.3, seed=4)
    o = sim.observations
    if not cov:
        o = Observations(o.image_size, o.targets, [View(v.image, v.target, v.ids, v.pixels, None, {})
                                                   for v in o.views], o.units, o.source)
    clean = calibrate(o, "kannala-brandt")
    obs, flags = _inject(o, 0.02, 3.0, 30.0, 5)
    res = calibrate(obs, "kannala-brandt")
    fl = np.concatenate(flags)
    rj = ~np.concatenate(res.inliers)
    assert fl.sum() >= 10
    assert rj[fl].mean() >= 0.95 and rj[~fl].mean() < 0.01
    assert res.rms_px <= 1.1 * clean.rms_px
    sn = res.info["snooping"]
    assert sn["test"] == ("baarda-w" if cov else "pope-tau")
    assert sn["rejected_points"] == int(rj.sum()) and sn["rejected_views"] == 0
    for p in sn["points"]:
        assert p["test"] > sn["critical"] and p["p_value"] < sn["alpha_point"]
        v = obs.views[p["view"]]
        assert p["image"] == v.image and p["id"] in v.ids
    assert res.model.metadata["snooping"]["rejected_points"] == sn["rejected_points"]
    assert clean.info["snooping"]["rejected_points"] <= 1        # α = 5 % family-wise


def test_snooping_rejects_a_low_redundancy_error_the_robust_stage_keeps():
    """A 7-point view of the pinhole camera: its point id 21 has redundancy r ≈ 0.37 along
    (0.18, −0.98) (the pose absorbs the rest of an error there). A 2.4 px error in that
    direction leaves a raw residual ≈ 0.37 · 2.4 = 0.9 px = 3σ, inside the robust stage's
    4.3 σ̂, but a standardised one ≈ √0.37 · 2.4 / 0.3 = 4.9 > the w-test's critical 4.2."""
    sim = presets.simulate("thesis-pinhole", views=10, noise=0.3, seed=3)
    o = sim.observations
    v = o.views[0]
    keep = np.array([0, 1, 2, 10, 11, 12, 21])
    q = np.array(v.pixels[keep], float)
    q[6] += 2.4 * np.array([0.178, -0.984])
    views = [View(v.image, v.target, v.ids[keep], q, v.cov_px[keep], {})] + list(o.views[1:])
    obs = Observations(o.image_size, o.targets, views, o.units, o.source)
    robust = calibrate(obs, "pinhole", snooping=False)
    res = calibrate(obs, "pinhole")
    assert robust.inliers[0][6]
    assert not res.inliers[0][6]
    hit = [p for p in res.info["snooping"]["points"] if p["view"] == 0]
    assert [p["id"] for p in hit] == [21] and hit[0]["stage"] == "snooping"
    assert hit[0]["test"] > res.info["snooping"]["critical"]


def _run(*args):
    return subprocess.run([sys.executable, "-m", "raycal", *map(str, args)], capture_output=True,
                          text=True, env=cli_env())


def test_cli_reports_rejections_in_json_and_beside_the_model(tmp_path):
    sim = presets.simulate("thesis-pinhole", views=6, noise=0.3, seed=1)
    obs, flags = _inject(sim.observations, 0.03, 5.0, 20.0, 2)
    from raycal import observations
    observations.save(obs, tmp_path / "obs.json")
    r = _run("calibrate", tmp_path / "obs.json", "--model", "pinhole", "-o", tmp_path / "m.json",
             "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    side = json.loads((tmp_path / "m.rejected.json").read_text())
    assert side["format"] == "raycal-rejected/1" and side["snooping"] is True
    assert out["snooping"]["rejected_points"] == len(side["points"]) == out["outliers"] >= 1
    truth = {(v.image, int(i)) for v, f in zip(obs.views, flags) for i in v.ids[f]}
    assert {(p["image"], p["id"]) for p in side["points"]} == truth
    # --no-snooping: the file says so (a stale list never stays beside a new model)
    side = rejected_file(calibrate(obs, "pinhole", snooping=False))
    assert side["snooping"] is False and side["points"] == []
    # the rejected-points file would replace the input: refused, nothing written
    (tmp_path / "x.rejected.json").write_text((tmp_path / "obs.json").read_text())
    r = _run("calibrate", tmp_path / "x.rejected.json", "--model", "pinhole", "-o",
             tmp_path / "x.json")
    assert r.returncode == 2 and "input" in r.stderr and not (tmp_path / "x.json").exists()


def test_a_garbage_view_is_rejected_and_reported_with_its_test():
    """One view's detections replaced by points 5–20 px off in random directions (a wrong
    correspondence of the whole board): the view is rejected and listed with its variance ratio
    against the final model (≫ 1, p ≪ α); no point of the good views is lost."""
    sim = presets.simulate("thesis-pinhole", views=8, noise=0.3, seed=2)
    o = sim.observations
    rng = np.random.default_rng(0)
    v = o.views[3]
    ang = rng.uniform(0, 2 * np.pi, len(v.ids))
    q = v.pixels + np.stack([np.cos(ang), np.sin(ang)], -1) * rng.uniform(5, 20, len(v.ids))[:, None]
    views = list(o.views)
    views[3] = View(v.image, v.target, v.ids, q, v.cov_px, {})
    res = calibrate(Observations(o.image_size, o.targets, views, o.units, o.source), "pinhole")
    sn = res.info["snooping"]
    assert [w["view"] for w in sn["views"]] == [3] and sn["views"][0]["image"] == v.image
    assert sn["views"][0]["test"] > 10 and sn["views"][0]["p_value"] < sn["alpha_point"]
    assert not np.isfinite(res.poses[3]).any()
    assert all(m.all() for i, m in enumerate(res.inliers) if i != 3)


def test_a_readjusted_solution_reports_the_final_convergence(tmp_path):
    """Camera 6 of the simulated fleet of tests/test_batch.py (seed 5): the snooping re-admits a
    point and re-adjusts; the round's few warm-started iterations stop early, the final
    re-adjustment converges, and the result says converged (before the fix: False, and the
    fleet batch failed that camera)."""
    from raycal import observations
    from raycal.batch.simulated import simulate_fleet
    simulate_fleet(tmp_path, 7, views=8, seed=5)
    res = calibrate(observations.load(tmp_path / "cam-006.json"), "kannala-brandt")
    assert res.info["snooping"]["readmitted"] + res.info["snooping"]["rejected_points"] >= 1
    assert res.converged


def test_snooping_tests_the_final_model_with_the_warp():
    """A 1.5 mm warped board (thesis-pinhole, σ = 0.1 px) with 2 % gross errors of 3–30 px:
    the snooping runs on the final model, board warp included, so its redundancy is the final
    model's (two fewer than the flat fit's: the two sag parameters), its rejected points are
    exactly the points the final fit leaves out, and the flagging criterion of issue 14 holds
    (≥ 95 % of the injected errors, < 1 % of the inliers; truth: the injection flags)."""
    sim = presets.simulate("thesis-pinhole", views=16, noise=0.1, seed=2, board_warp=(1.5e-3, 1.5e-3))
    obs, flags = _inject(sim.observations, 0.03, 3.0, 30.0, 7)
    res = calibrate(obs, "pinhole")
    assert res.model.metadata["warp"]["board"]["estimated"]
    sn = res.info["snooping"]
    assert sn["redundancy"] == res.model.metadata["redundancy"]
    rj = ~np.concatenate(res.inliers)
    listed = {(p["view"], p["id"]) for p in sn["points"]}
    left_out = {(b, int(obs.views[b].ids[k])) for b in range(len(obs.views))
                for k in np.flatnonzero(~res.inliers[b])}
    assert listed == left_out
    fl = np.concatenate(flags)
    assert fl.sum() >= 10
    assert rj[fl].mean() >= 0.95 and rj[~fl].mean() < 0.01
