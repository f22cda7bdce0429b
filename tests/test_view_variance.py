"""The model-error test with a per-view smooth error in its stochastic model (issue 11;
``model_error(..., per_view=True)``, raycal.calibrate.view_variance).

References: simulations whose truth is known — the flexed boards of tests/test_flex.py (a
random out-of-plane shape of each board in each view, 0.3 mm, which moves the corners of a view
by a smooth field of ≈ 0.1–0.3 px; pixel noise 0.1 px, its covariance given), calibrated
*without* the flex: the residuals then carry the per-view smooth error as correlated noise.
The true model must pass at the binomial rate, a model that cannot represent the lens must
fail, and a rigid board must leave the component out."""
from __future__ import annotations

import numpy as np

from test_flex import TRUE, _simulate
from raycal.analysis.model_error import model_error
from raycal.calibrate import calibrate


def _fit(obs, **kw):
    return calibrate(obs, "pinhole", force=True, warp="none", target_sigma=0.0, **kw)


def test_true_model_fits_with_the_per_view_component():
    """6 seeds of 5 flexed views: the plain test reads "systematic" (the flex's field, tests/
    test_flex.py), the GLS test passes at α = 5 % in ≥ 5 (Bin(6, 0.05): ≤ 1 rejection in
    96.7 % of runs); σ̂0 with the component is that of the simulated noise (mean in 0.85–1.15:
    it is not 1 by construction — the white excess stays out of the model)."""
    rej, s0 = 0, []
    for seed in range(6):
        obs, _ = _simulate(200 + seed, views=5)
        me = model_error(_fit(obs), per_view=True)
        assert me["per_view"]["in_model"]
        rej += me["verdict"] == "systematic"
        s0.append(me["sigma0"])
    assert rej <= 1
    assert 0.85 <= float(np.mean(s0)) <= 1.15


def test_a_wrong_model_is_flagged_with_the_per_view_component():
    """Pinhole without distortion on the camera with k1 = −0.3 (≈ 1 px RMS), 6 flexed views:
    the REML decomposition gives the lens error to the field shared by the views, not to the
    per-view one, so the GLS test reads "systematic" (p far below α). A milder error (k2, k3
    left out, ≈ 0.05 px) on 8 views: p 0.037 — flagged, with less power than the plain test's
    on rigid boards (measured, not asserted: one seed)."""
    obs, _ = _simulate(5, views=6)
    me = model_error(_fit(obs, fixed=("k1", "k2", "k3", "p1", "p2")), per_view=True)
    assert me["verdict"] == "systematic" and me["p_value"] < 1e-6
    assert me["per_view"]["shared_sigma_px"] > 0.1


def test_rigid_boards_leave_the_component_out():
    """No per-view error simulated: the likelihood-ratio test (1e-3) keeps the component out in
    ≥ 3 of 4 seeds, and the test is then the plain test's question in the GLS form."""
    out = 0
    for seed in range(4):
        obs, _ = _simulate(300 + seed, views=5, flex_sigma=0.0)
        me = model_error(_fit(obs), per_view=True)
        out += not me["per_view"]["in_model"]
    assert out >= 3


def test_opencv_left_subset_fits_with_the_per_view_component(real_data):
    """The 6 OpenCV left views in the repository, pinhole weighted by the detector's
    covariances (defaults): the plain test reads "systematic" (p ≈ 3e-4: corners of a view
    correlated between neighbours), the GLS test "fits" at α = 5 % and both σ̂0 lie in issue
    11's band [0.5, 2] (measured 1.35, GLS 1.12; BENCHMARKS.md section flex11_gls, where the
    13-view set still reads "systematic", p ≈ 0.02)."""
    from raycal.detect import detect_images
    from raycal.targets import chessboard
    paths = sorted((real_data / "opencv_samples").glob("left*.jpg"))
    res = calibrate(detect_images(paths, chessboard(9, 6, 0.025)), "pinhole")
    assert model_error(res)["verdict"] == "systematic"
    me = model_error(res, per_view=True)
    assert me["per_view"]["in_model"] and me["verdict"] == "fits"
    assert 0.5 <= res.sigma0 <= 2.0 and 0.5 <= me["sigma0"] <= 2.0


def test_cli_per_view_test_json_and_refusal(tmp_path):
    """``calibrate --per-view-test --json``: the model-error entry is the GLS test's (flexed
    boards, the true model: "fits", as above); with ``--flex`` it is refused before any work
    (one line, exit 2, nothing written)."""
    import json
    import subprocess
    import sys
    from conftest import cli_env
    from raycal.observations import save
    obs, _ = _simulate(200, views=5)
    save(obs, tmp_path / "obs.json")

    def run(*args):
        return subprocess.run([sys.executable, "-m", "raycal", "calibrate", tmp_path / "obs.json",
                               "--model", "pinhole", "--warp", "none", "--target-sigma", "0",
                               *args], capture_output=True, text=True, env=cli_env(),
                              cwd=tmp_path, timeout=300)
    r = run("--per-view-test", "-o", tmp_path / "m.json", "--json")
    assert r.returncode == 0, r.stderr
    me = json.loads(r.stdout)["model_error"]
    assert me["method"] == "gls-F" and me["verdict"] == "fits" and me["per_view"]["in_model"]
    r = run("--per-view-test", "--flex", "auto", "-o", tmp_path / "f.json")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "--per-view-test" in r.stderr
    assert not (tmp_path / "f.json").exists()
