"""Board warp (issue 14): mrcal's two-parameter paraboloid per physical target, estimated jointly
with the calibration; ``--warp none|paraboloid|auto``; ``raycal simulate --board-warp``.

References: the simulation's truth (the sag the board was warped by, the true camera), and the
warp's own predicted σ (a recovered warp lies within 3σ̂ of the truth)."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from raycal.calibrate import calibrate
from raycal.calibrate.warp import WarpProblem, warp_layout
from raycal.models import registry
from raycal.observations import Observations, View, chessboard_target
from raycal.sim import presets
from raycal.targets.warp import basis, warp_points
from conftest import cli_env, numeric_jacobian

SAG = (1.0e-3, 0.5e-3)


def test_sag_is_centre_minus_edge_along_board_normal():
    # 9×7 corners: corner (4, 3) is the centre, (0, 3) the middle of the left edge,
    # (4, 0) the middle of the top edge (the definition of module raycal.targets.warp)
    t = chessboard_target(9, 7, 0.05)
    W = warp_points(t.points, SAG)
    d = W - t.points
    assert np.allclose(d[:, :2], 0.0)                       # along the board's normal (+z) only
    c, left, top = 3 * 9 + 4, 3 * 9 + 0, 0 * 9 + 4
    assert d[c, 2] - d[left, 2] == pytest.approx(SAG[0], abs=1e-15)
    assert d[c, 2] - d[top, 2] == pytest.approx(SAG[1], abs=1e-15)
    assert d[0, 2] == pytest.approx(0.0, abs=1e-15)           # corners stay on the plane
    # a board in another plane (rotated, shifted) gets the same sag along its own normal
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    P2 = t.points @ R.T + [0.1, 0.2, 0.3]
    d2 = warp_points(P2, SAG) - P2
    assert np.allclose(np.abs(d2 @ (R @ [0, 0, 1.0])), np.abs(d[:, 2]), atol=1e-15)
    assert basis(np.random.default_rng(0).normal(size=(20, 3))) is None   # not planar


def test_warp_problem_jacobian_matches_finite_differences():
    m = registry.get("pinhole")([800.0, 810.0, 320.0, 240.0, -0.1, 0.02, 1e-3, -1e-3, 0.0],
                                (640, 480))
    t = chessboard_target(6, 5, 0.04)
    from raycal.observations import Observations, View
    poses = np.array([[0.1, -0.2, 0.05, -0.1, -0.08, 0.6], [-0.3, 0.1, 0.2, -0.05, -0.1, 0.7]])
    views, data = [], []
    for p in poses:
        from raycal.geometry import so3
        q = m.project(t.points @ so3.exp(p[:3]).T + p[3:])
        views.append(View("v.png", t.name, t.ids, q))
        data.append((t.points, q, None))
    obs = Observations((640, 480), {t.name: t}, views)
    offsets, per_view = warp_layout(obs, np.ones(2, bool))
    prob = WarpProblem(m, data, per_view, 2 * len(offsets))
    g = np.concatenate([m.params, [2e-3, -1e-3]])
    r, Jg, Jl, _ = prob.evaluate_stacked(g, poses, True)
    Ng = numeric_jacobian(lambda x: prob.evaluate_stacked(x, poses, False)[0].ravel(), g)
    assert np.allclose(Jg.reshape(-1, len(g)), Ng, rtol=1e-5, atol=1e-4)
    for b in range(2):
        def f(x, b=b):
            L = poses.copy()
            L[b] = x
            return prob.evaluate_stacked(g, L, False)[0][b * 30:(b + 1) * 30].ravel()
        Nl = numeric_jacobian(f, poses[b])
        assert np.allclose(Jl[b * 30:(b + 1) * 30].reshape(-1, 6), Nl, rtol=1e-5, atol=1e-4)


@pytest.fixture(scope="module")
def warped_fits():
    kw = dict(views=12, noise=0.1, seed=1)
    warped = presets.simulate("thesis-pinhole", board_warp=SAG, **kw).observations
    flat = presets.simulate("thesis-pinhole", **kw).observations
    return {"auto": calibrate(warped, "pinhole", warp="auto"),
            "none": calibrate(warped, "pinhole", warp="none"),
            "flat auto": calibrate(flat, "pinhole", warp="auto"),
            "flat none": calibrate(flat, "pinhole", warp="none")}


def test_warp_recovered_within_three_sigma(warped_fits):
    w = warped_fits["auto"].model.metadata["warp"]["board"]
    assert w["estimated"] and w["determined"] and w["p_value"] < 1e-3
    for k in range(2):
        # truth: the sag the simulation warped the board by; σ: the fit's own covariance
        assert abs(w["sag_mm"][k] - 1e3 * SAG[k]) <= 3 * w["sigma_mm"][k], w
        assert w["sigma_mm"][k] < 0.1 * 1e3 * SAG[k]           # and clearly determined
    assert warped_fits["auto"].info["warp"] == warped_fits["auto"].model.metadata["warp"]


def test_warp_estimation_removes_the_focal_bias(warped_fits):
    # truth: thesis-pinhole fx = fy = 1200 px (000 Table 4.2.1). Ignoring a 1 mm warp of the
    # 0.36 m board biases the focal length by many σ; estimating it leaves the error at the
    # noise level (within 3σ̂)
    auto, none = warped_fits["auto"].model, warped_fits["none"].model
    for i in (0, 1):
        s_auto = np.sqrt(auto.covariance[i, i])
        assert abs(auto.params[i] - 1200.0) <= 3 * s_auto
        assert abs(none.params[i] - 1200.0) >= 5 * np.sqrt(none.covariance[i, i])
    assert warped_fits["auto"].rms_px < 0.8 * warped_fits["none"].rms_px


def test_auto_keeps_a_flat_board_flat(warped_fits):
    w = warped_fits["flat auto"].model.metadata["warp"]["board"]
    assert not w["estimated"] and w["p_value"] > 1e-3
    assert w["sag_mm"] == [0.0, 0.0]
    assert all(abs(s) <= 3 * e for s, e in zip(w["tested_sag_mm"], w["tested_sigma_mm"]))
    # the flat fit is the fit without the warp stage, bit for bit
    assert np.array_equal(warped_fits["flat auto"].model.params, warped_fits["flat none"].model.params)
    assert warped_fits["flat none"].model.metadata["warp"] == {}


def _paired_noise(obs, sigma, seed):
    """Exact pixels plus noise drawn per (seed, view, point id): the flat and the warped board
    get the same noise at every point."""
    M = len(next(iter(obs.targets.values())).ids)
    views = []
    for v, vw in enumerate(obs.views):
        e = sigma * np.random.default_rng([seed, v]).standard_normal((M, 2))
        views.append(View(vw.image, vw.target, vw.ids, vw.pixels + e[vw.ids], None, vw.extra))
    return Observations(obs.image_size, obs.targets, views, obs.units, obs.source)


def test_warp_costs_only_its_two_unknowns():
    """Issue 14: with the warp estimated the intrinsics are within 10 % of the flat-board
    accuracy. The same noise on the flat and the warped board (paired): (a) the Cramér–Rao
    price of the two sags, σ̂ of fx, fy, cx, cy with the warp estimated over the flat fit's,
    is ≤ 1.10; (b) the warped board's estimate equals the flat board's with the warp estimated
    to a fraction of σ̂ (truth: the noise is the same, so only the warp's non-linearity may
    differ): the estimator reaches that bound, the board's shape costs nothing more."""
    kw = dict(views=12, noise=None, seed=1)
    flat = _paired_noise(presets.simulate("thesis-pinhole", **kw).observations, 0.1, 1)
    warped = _paired_noise(presets.simulate("thesis-pinhole", board_warp=SAG, **kw).observations, 0.1, 1)
    f = calibrate(flat, "pinhole", warp="none").model
    fw = calibrate(flat, "pinhole", warp="paraboloid").model
    w = calibrate(warped, "pinhole", warp="auto").model
    assert w.metadata["warp"]["board"]["estimated"]
    sd = lambda m: np.sqrt(np.diag(m.covariance))[:4]          # noqa: E731
    assert np.all(sd(w) / sd(f) <= 1.10)
    assert np.all(np.abs(w.params[:4] - fw.params[:4]) <= 0.25 * sd(w))


def test_model_error_test_sees_the_estimated_board(warped_fits):
    """The model-error test of a calibration with an estimated warp tests the residuals of the
    warped board (its sags among the estimated parameters): the true camera family (pinhole, the
    simulation's) passes — at α = 5 % a seed fails in 5 % of cases, so the limit is p > 1e-3 —
    while the fit that ignores the 1 mm warp is flagged (the warp's residual field)."""
    from raycal.analysis.model_error import model_error
    assert model_error(warped_fits["auto"])["p_value"] > 1e-3
    assert model_error(warped_fits["none"])["verdict"] == "systematic"
    assert model_error(warped_fits["none"])["p_value"] < 1e-3


def test_free_function_stage_uses_the_estimated_board(warped_fits):
    """``pinhole+ff`` on the warped board: the free-function stage works with the board points
    as the calibration estimated them (warped). The true camera family leaves no systematic
    error, so the gate applies no field and the result is the base calibration's (same RMS; a
    stage on flat points would see the warp as lens error and end near the unwarped fit's RMS)."""
    auto = warped_fits["auto"]
    ff = calibrate(auto.observations, "pinhole+ff")
    gate = ff.info["free_function_gate"]
    assert not gate["applied"] and gate["before"]["verdict"] == "fits"
    assert ff.rms_px == pytest.approx(auto.rms_px, rel=1e-6)
    assert ff.model.metadata["warp"]["board"]["estimated"]


def _run(args, cwd):
    return subprocess.run([sys.executable, "-m", "raycal"] + [str(a) for a in args],
                          capture_output=True, text=True, env=cli_env(), cwd=cwd, timeout=300)


def test_cli_simulate_board_warp_and_calibrate_json(tmp_path):
    r = _run(["simulate", "thesis-pinhole", "--views", "8", "--noise", "0.1", "--seed", "2",
              "--board-warp", "1.0,0.5", "-o", tmp_path / "sim", "--json"], tmp_path)
    assert r.returncode == 0, r.stderr
    truth = json.loads((tmp_path / "sim" / "poses.json").read_text())
    assert truth["board_warp_mm"] == [1.0, 0.5]
    r = _run(["calibrate", tmp_path / "sim" / "observations.json", "--model", "pinhole",
              "--warp", "paraboloid", "-o", tmp_path / "m.json", "--json"], tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    w = out["warp"]["board"]
    assert len(w["sag_mm"]) == 2 and len(w["sigma_mm"]) == 2
    assert all(abs(s - t) <= 3 * e for s, t, e in zip(w["sag_mm"], (1.0, 0.5), w["sigma_mm"]))
    info = json.loads(_run(["info", tmp_path / "m.json", "--json"], tmp_path).stdout)
    assert info["warp"] == out["warp"] == info["metadata"]["warp"]


@pytest.mark.parametrize("args", [["--board-warp", "1"], ["--board-warp", "a,b"],
                                  ["--target-sigma", "-1"]])
def test_simulate_refuses_bad_warp_flags(tmp_path, args):
    r = _run(["simulate", "thesis-pinhole", "--views", "3", "-o", tmp_path / "s"] + args, tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and args[0] in r.stderr
    assert not (tmp_path / "s").exists()


def test_auto_declines_a_warp_that_does_not_refine_the_flat_fit(real_data):
    """`pinhole` on Fisheye2 (a 185° fisheye no pinhole fits): the warp test is significant
    (the sag takes up model error), but the robust re-solve with the warp went to another
    compromise — 0.767 px over 39 outliers, 0.70 px on the flat fit's own inliers, where the
    flat fit has 0.115 px. `auto` now keeps the flat fit and says why; on the same corners
    `kannala-brandt`, which fits, keeps its warp (measured sag −0.49 / −1.18 mm) and lowers
    the RMS (0.0953 → 0.0731 px)."""
    from raycal.observations import load
    obs = load(real_data / "ocamcalib" / "Fisheye2" / "urban_subpixel.obs.json")
    flat = calibrate(obs, "pinhole", warp="none", force=True)
    auto = calibrate(obs, "pinhole", warp="auto", force=True)
    wb = auto.info["warp"]["board"]
    assert not wb["estimated"] and "not a refinement" in wb["declined"]
    assert auto.rms_px == pytest.approx(flat.rms_px, rel=1e-9)
    kb_flat = calibrate(obs, "kannala-brandt", warp="none")
    kb = calibrate(obs, "kannala-brandt", warp="auto")
    assert kb.info["warp"]["board"]["estimated"] and "declined" not in kb.info["warp"]["board"]
    assert kb.rms_px < kb_flat.rms_px
