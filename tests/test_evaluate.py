"""Held-out evaluation, cross-validation, the CLI contract of calibrate/evaluate, projection
uncertainty, and the BabelCalib held-out comparison with OpenCV."""
from __future__ import annotations

import io
import json
from contextlib import redirect_stdout

import numpy as np
import pytest

from raycal.analysis import cross_validate, evaluate, projection_covariance, uncertainty_map
from raycal.calibrate import calibrate
from raycal.calibrate.synthetic import simulate_views
from raycal.cli.main import main
from raycal.errors import InputError
from raycal.models import registry
from raycal.observations import save as save_obs


def kb():
    return registry.get("kannala-brandt")([300.0, 300.5, 511.2, 383.7, 0.012, -0.004, 0.0008, -5e-5],
                                          (1024, 768))


def test_evaluate_truth_gives_noise_level_and_ignores_outliers():
    truth = kb()
    obs, _ = simulate_views(truth, n_views=6, sigma_px=0.1, seed=21)
    ev = evaluate(truth, obs)
    assert ev["views"] == 6 and ev["points"] == obs.n_points
    # per-point RMS of 2-D noise with σ = 0.1, 6 pose parameters fitted per view
    assert 0.11 < ev["rms_px"] < 0.16
    obs.views[2].pixels[3] += [8.0, 8.0]
    ev2 = evaluate(truth, obs)
    assert ev2["outliers"] >= 1
    assert ev2["rms_inliers_px"] < 0.16
    assert ev2["rms_px"] > ev["rms_px"]          # all-point RMS includes the outlier


def test_evaluate_rejects_other_camera():
    truth = kb()
    obs, _ = simulate_views(truth, n_views=3, sigma_px=0.1, seed=1)
    other = truth.__class__(truth.params, (640, 480))
    with pytest.raises(InputError, match="image size"):
        evaluate(other, obs)


def test_cross_validation_held_out_error():
    truth = kb()
    obs, _ = simulate_views(truth, n_views=8, sigma_px=0.1, seed=8)
    cv = cross_validate(obs, "kannala-brandt", k=4)
    assert cv["k"] == 4 and len(cv["folds"]) == 4
    assert 0.11 < cv["rms_px"] < 0.19            # slightly above the noise: model estimated on 6 views


def test_projection_uncertainty_matches_project_cov():
    truth = kb()
    obs, _ = simulate_views(truth, n_views=8, sigma_px=0.1, seed=3)
    res = calibrate(obs, "kannala-brandt")
    q = np.array([[512.0, 384.0], [100.0, 300.0], [900.0, 700.0]])
    C = projection_covariance(res.model, q)
    d = res.model.backproject(q)[:, :3]
    _, C2 = res.model.project_cov(d)
    assert np.allclose(C, C2)
    xs, ys, sig = uncertainty_map(res.model, step=64)
    assert sig.shape == (len(ys), len(xs)) and np.all(np.isfinite(sig))
    # uncertainty grows away from the data-rich centre towards the corners
    assert sig[0, 0] > sig[len(ys) // 2, len(xs) // 2]


def _cli(args):
    buf = io.StringIO()
    with redirect_stdout(buf):
        code = main(args)
    return code, buf.getvalue()


def test_cli_calibrate_and_evaluate_json(tmp_path, capsys):
    truth = kb()
    obs, _ = simulate_views(truth, n_views=6, sigma_px=0.1, seed=5)
    p = tmp_path / "obs.json"
    save_obs(obs, p)
    code, out = _cli(["calibrate", str(p), "--model", "kannala-brandt", "-o", str(tmp_path / "m.json"), "--json"])
    assert code == 0
    d = json.loads(out)
    # the CONVENTIONS §3 keys (with the board warp of --warp, issue 14), the honesty extensions
    # of issue 11 and the snooping of issue 14
    assert set(d) == {"model", "rms_px", "views", "points", "outliers", "converged",
                      "unprojectable", "outside_domain", "undetermined", "fit_failure",
                      "model_error", "parameters", "sigma", "per_view", "warp", "snooping",
                      "target_sigma_mm"}
    assert [v["view"] for v in d["per_view"]] == [v.image for v in obs.views]    # named by image
    assert set(d["warp"]) == {"board"} and not d["warp"]["board"]["estimated"]   # a flat board
    assert set(d["parameters"]) == set(d["sigma"]) and all(s > 0 for s in d["sigma"].values())
    assert d["unprojectable"] == 0 and d["undetermined"] == [] and d["fit_failure"] is None
    # the simulated camera is the model: the exact test rejects it in α = 5 % of seeds (this
    # seed is one: p = 0.026); at 0.1 % it must not
    assert d["model_error"]["p_value"] > 1e-3
    # and the verdict is the test's at its α = 5 % (here "systematic", the 5 % of seeds)
    assert d["model_error"]["verdict"] == ("fits" if d["model_error"]["p_value"] >= 0.05
                                           else "systematic")
    assert d["model"] == "kannala-brandt" and d["views"] == 6 and d["converged"] is True
    assert 0.1 < d["rms_px"] < 0.17        # simulation truth: σ = 0.1 px per coordinate → √2σ = 0.141
    code, out = _cli(["evaluate", str(tmp_path / "m.json"), str(p), "--json"])
    e = json.loads(out)
    assert code == 0 and set(e) == {"rms_px", "views", "points", "unprojectable", "failed_views"}
    assert e["points"] == obs.n_points and e["unprojectable"] == 0 and e["failed_views"] == 0
    # unknown model → exit 2, one line, no output file
    code, out = _cli(["calibrate", str(p), "--model", "no-such", "-o", str(tmp_path / "x.json"), "--json"])
    assert code == 2 and out == "" and not (tmp_path / "x.json").exists()
    assert "unknown model" in capsys.readouterr().err


def test_model_auto_picks_lowest_held_out_error():
    from raycal.analysis import select_model
    truth = kb()
    obs, _ = simulate_views(truth, n_views=6, sigma_px=0.1, seed=12)
    sel = select_model(obs, ["pinhole", "kannala-brandt"], k=3)
    table = {t["model"]: t["cv_rms_px"] for t in sel["table"]}
    assert sel["model"] == "kannala-brandt"
    assert table["kannala-brandt"] < 0.3 and table["pinhole"] > 2 * table["kannala-brandt"]
