"""The target points' σ estimated from the data (issue 11; calibrate/target_variance.py): the
variance-component estimate recovers the σ a simulated board was made with, a board without
point error stays flat, and the estimate reaches the model file and ``calibrate --json``.

References: the simulation's truth (the board's injected point σ; pixel noise equal to the
stated ``cov_px``, so that the pixel group's σ̂0 is 1 in expectation)."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from raycal.calibrate import calibrate
from raycal.observations import Observations, Target, View
from raycal.sim import presets
from conftest import cli_env


def _unstated(sigma, seed=2, views=8):
    """A simulated pinhole calibration (8 views, pixel noise 0.05 px stated as cov_px) of a
    board made with point error ``sigma`` (m), the board's stated accuracy removed."""
    sim = presets.simulate("thesis-pinhole", views=views, noise=0.05, seed=seed,
                           target_sigma=sigma or None)
    obs = sim.observations
    t = obs.targets["board"]
    extra = {k: v for k, v in t.extra.items() if k != "point_sigma"}
    return sim, Observations(obs.image_size, {t.name: Target(t.name, t.kind, t.ids, t.points, extra)},
                             obs.views)


@pytest.mark.parametrize("sigma", [5e-5, 1e-4])
def test_vce_recovers_the_injected_target_sigma(sigma):
    # truth: the board's points were made with σ per coordinate (50 / 100 µm); the estimate
    # lies within 3 of its own predicted standard deviations of it (measured 51.0 ± 3.1 and
    # 102.9 ± 5.9 µm), and that prediction is informative (≤ 10 % of σ)
    sim, obs = _unstated(sigma)
    res = calibrate(obs, "pinhole")
    ts = res.model.metadata["target_sigma_mm"]
    assert ts["estimated"] and ts["determined"] and ts["p_value"] < 1e-3, ts
    assert abs(ts["value"] - 1e3 * sigma) <= 3 * ts["sigma"], ts
    assert ts["sigma"] <= 0.1 * 1e3 * sigma, ts
    # the pixel covariances are the noise's (stated = true): the pixel group's σ̂0 is 1 within
    # its sampling spread (≈ ±0.05 at 3σ for ≈ 700 redundancy), the overall one too
    assert abs(ts["sigma0_px_group"] - 1.0) < 0.1, ts
    assert abs(res.sigma0 - 1.0) < 0.1, res.sigma0
    assert res.model.metadata["target_points"]["modelled"]
    # the flat fit of the same data is not honest (σ̂0 inflated by the board's error)
    assert calibrate(obs, "pinhole", target_sigma=0.0).sigma0 > 1.2
    # --warp none takes the nominal board as exact: not estimated
    assert "target_sigma_mm" not in calibrate(obs, "pinhole", warp="none").model.metadata


def test_flat_board_stays_flat():
    # truth: a board without point error. The test does not find repeated residuals, no σ is
    # estimated, and the calibration is exactly the flat one (target_sigma=0)
    _, obs = _unstated(0.0)
    res = calibrate(obs, "pinhole")
    ts = res.model.metadata["target_sigma_mm"]
    assert not ts["estimated"] and not ts["determined"] and ts["value"] is None, ts
    assert ts["p_value"] >= 1e-3 and "do not repeat" in ts["reason"], ts
    assert "target_points" not in res.model.metadata
    flat = calibrate(obs, "pinhole", target_sigma=0.0)
    assert np.array_equal(res.model.params, flat.model.params)
    assert res.sigma0 == flat.sigma0


def test_too_few_views_per_point_are_not_estimated():
    # each board point in only two views (every view keeps the board's left or right half,
    # alternately): a point's correction would take 3 of its 4 observations, too few to
    # separate a board error from the pixel noise — reported, not estimated
    _, obs = _unstated(1e-4, views=8)
    views = []
    for k, v in enumerate(obs.views[:4]):
        col = np.asarray(v.ids) % 9
        keep = col < 5 if k % 2 == 0 else col >= 4
        views.append(View(v.image, v.target, v.ids[keep], v.pixels[keep], v.cov_px[keep]))
    obs = Observations(obs.image_size, obs.targets, views)
    res = calibrate(obs, "pinhole", force=True)
    ts = res.model.metadata["target_sigma_mm"]
    assert not ts["estimated"] and ts["views_per_point"] == 2 and "at least 3" in ts["reason"], ts
    assert "target_points" not in res.model.metadata


def test_cli_reports_the_estimated_target_sigma(tmp_path):
    # the estimate in calibrate --json and in the model file's metadata (the simulation's σ,
    # 100 µm; the board's stated point_sigma removed from the observation file)
    run = lambda *a: subprocess.run([sys.executable, "-m", "raycal", *map(str, a)],
                                    capture_output=True, text=True, env=cli_env(), timeout=300)
    r = run("simulate", "thesis-pinhole", "--views", "8", "--noise", "0.05", "--seed", "2",
            "--target-sigma", "0.1", "-o", tmp_path / "sim")
    assert r.returncode == 0, r.stderr
    f = tmp_path / "sim" / "observations.json"
    d = json.loads(f.read_text())
    for t in d["targets"].values():
        assert t.pop("point_sigma", None) is not None
    f.write_text(json.dumps(d))
    r = run("calibrate", f, "--model", "pinhole", "-o", tmp_path / "m.json", "--json")
    assert r.returncode == 0, r.stderr
    ts = json.loads(r.stdout)["target_sigma_mm"]
    assert ts["estimated"] and abs(ts["value"] - 0.1) <= 3 * ts["sigma"], ts
    assert json.loads((tmp_path / "m.json").read_text())["metadata"]["target_sigma_mm"] == ts


def test_point_repeat_test_is_calibrated_and_has_power():
    # truth: 40 simulations of a flat board without point error (pixel noise = the stated
    # cov_px): the test's p-values are uniform — mean 0.5 within ±3.3 of its standard errors
    # (0.29/√40) and at most 8 of 40 below 0.05 (binomial, P = 7e-4 for a calibrated test;
    # measured 0.54 and 4). With a 50 µm board error (the same poses) every p is < 1e-3
    from raycal.calibrate.problem import ReprojectionProblem
    from raycal.calibrate.target_variance import point_repeat_test
    from raycal.sim.observe import observe
    from raycal.solver import solve
    base = presets.simulate("thesis-pinhole", views=6, noise=None, seed=3)
    cam = base.camera

    def p_value(s, true_points=None):
        obs, _ = observe(cam, base.target, base.truth.poses, noise=0.05, seed=100 + s,
                         true_points=true_points)
        data = [(obs.object_points(v), v.pixels, v.cov_px) for v in obs.views]
        sol = solve(ReprojectionProblem(cam, data), cam.params, base.truth.poses, loss="linear",
                    reject=False)
        return point_repeat_test(cam.with_params(sol.g), data, obs, sol)["p_value"]
    ps = np.array([p_value(s) for s in range(40)])
    assert abs(ps.mean() - 0.5) <= 3.3 * 0.2887 / np.sqrt(40), ps.mean()
    assert (ps < 0.05).sum() <= 8, ps
    rng = np.random.default_rng(4)
    for s in range(3):
        P = base.target.points + 5e-5 * rng.standard_normal(base.target.points.shape)
        assert p_value(s, P) < 1e-3
