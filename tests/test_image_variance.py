"""The image-fixed error as a variance component (issue 11; calibrate/image_variance.py): a
field fixed in the image, shared by all views, injected into a simulated calibration is
recovered by REML with its σ and support, the calibration's σ̂0 with it in the stochastic model
is 1, and without a field it is not switched on.

References: the simulation's truth (pixel noise equal to the stated ``cov_px``; the injected
field's σ and support radius)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from raycal.calibrate import calibrate
from raycal.calibrate.image_variance import (LENGTH_FRACTIONS, corner_spacing,
                                             image_fixed_component, wendland)
from raycal.observations import Observations, View
from raycal.sim import presets

NOISE = 0.05     # px, stated as cov_px (the detector's covariance is the truth)


def _with_field(sigma, frac, seed=4, views=10):
    """A simulated pinhole calibration with an image-fixed field of σ ``sigma`` px (per
    coordinate) and Wendland support ``frac`` × the corner spacing added to every view's corners
    (one sample of the field at all corners of all views: the same error at the same pixel)."""
    sim = presets.simulate("thesis-pinhole", views=views, noise=NOISE, seed=seed)
    obs = sim.observations
    q = np.concatenate([np.asarray(v.pixels, float) for v in obs.views])
    view = np.concatenate([np.full(len(v.pixels), a) for a, v in enumerate(obs.views)])
    h = corner_spacing(q, view)
    ell = frac * h
    if not sigma:
        return obs, ell
    pairs = cKDTree(q).query_pairs(ell, output_type="ndarray")
    K = np.eye(len(q))
    k = wendland(np.linalg.norm(q[pairs[:, 0]] - q[pairs[:, 1]], axis=1) / ell)
    K[pairs[:, 0], pairs[:, 1]] = K[pairs[:, 1], pairs[:, 0]] = k
    f = sigma * np.linalg.cholesky(K + 1e-10 * np.eye(len(q))) @ \
        np.random.default_rng(seed).standard_normal((len(q), 2))
    out, s = [], 0
    for v in obs.views:
        n = len(v.pixels)
        out.append(View(v.image, v.target, v.ids, np.asarray(v.pixels) + f[s:s + n], v.cov_px, {}))
        s += n
    return Observations(obs.image_size, obs.targets, out, obs.units, obs.source), ell


def test_no_field_is_not_switched_on():
    # truth: no field; pixel noise = the stated cov_px. The component is not switched on, with
    # the reason reported, and σ̂0 (detector as given) is 1 within ±0.1 (as above)
    obs, _ = _with_field(0.0, 0.5)
    rep = image_fixed_component(calibrate(obs, "pinhole", target_sigma=0.0))
    assert not rep["determined"] and rep["reason"], rep
    assert abs(rep["sigma0"] - 1.0) < 0.1, rep["sigma0"]


def test_smooth_shared_error_is_not_absorbed():
    # truth: an error shared by the views but smooth (support 4 corner spacings: what a camera
    # model that does not fit leaves). It is reported as the smooth shared component, the
    # short image-fixed field is not switched on, and σ̂0 keeps showing it (> 1.5; the
    # detector's share of the variance is 1/5 at σ 0.1 px beside 0.05 px noise)
    obs, _ = _with_field(0.1, 4.0)
    rep = image_fixed_component(calibrate(obs, "pinhole", target_sigma=0.0))
    assert rep["smooth"]["in_decomposition"] and rep["smooth"]["p_value"] < 1e-3, rep["smooth"]
    assert not rep["determined"], rep
    assert rep["sigma0"] > 1.5, rep["sigma0"]


def test_injected_image_fixed_field_is_recovered(tmp_path):
    # truth: a field of σ 0.1 px (2× the detector noise) and support half a corner spacing.
    # Through calibrate --image-fixed --json: the estimate lies within 3 of its own standard
    # deviations of 0.1 px, the support chosen by the REML profile is the injected one (a grid
    # value), and the calibration's σ̂0 with the field in its stochastic model is 1 within ±0.1
    # (sampling spread 1/√(2r) ≈ 0.02 at r ≈ 1000, plus the components' estimation) — without
    # it σ̂0 ≈ √(1 + 4) ≈ 2.2; the report and σ̂0 also in the model file
    import json
    import subprocess
    import sys
    from conftest import cli_env
    from raycal.observations import save
    assert 0.5 in LENGTH_FRACTIONS
    obs, ell = _with_field(0.1, 0.5)
    f = tmp_path / "obs.json"
    save(obs, f)
    r = subprocess.run([sys.executable, "-m", "raycal.cli.main", "calibrate", str(f), "--model",
                        "pinhole", "--target-sigma", "0", "--image-fixed", "-o",
                        str(tmp_path / "m.json"), "--json"],
                       capture_output=True, text=True, env=cli_env(), timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)["image_fixed"]
    assert rep["determined"] and rep["p_value"] < 1e-3, rep
    assert abs(rep["sigma_px"] - 0.1) <= 3 * rep["sigma_sd_px"], rep
    assert rep["sigma_sd_px"] < 0.03, rep                # informative (≤ 30 % of σ)
    assert abs(rep["length_px"] / rep["spacing_px"] - 0.5) < 1e-9, rep["profile"]
    assert abs(rep["spacing_px"] - ell / 0.5) < 0.01 * rep["spacing_px"]   # the same corners
    assert abs(rep["sigma0"] - 1.0) < 0.1, rep["sigma0"]
    assert rep["sigma0_without"] > 1.5, rep["sigma0_without"]
    # the white excess of the decomposition is 0 within its spread: the detector is honest
    ex = rep["decomposition"]["excess"]
    assert ex["sigma"] < 0.02 or ex["sigma"] <= 3 * ex["sigma_sd"], ex
    md = json.loads((tmp_path / "m.json").read_text())["metadata"]
    assert md["image_fixed"]["determined"] and md["sigma0_without_image_fixed"] > 1.5, md
    assert md["sigma0"] == rep["sigma0"], md["sigma0"]
