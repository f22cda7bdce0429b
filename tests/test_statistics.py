"""The statistical report of a calibration (001 Appendix 10, Eq 10.11–10.14).

References: simulations with known truth — Student-t intervals must cover the true parameters at
their nominal rate over repeated calibrations, and the significance test must tell a real
distortion from a zero one."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from raycal.analysis.statistics import redundancy, report
from raycal.calibrate import calibrate
from raycal.models import registry
from raycal.observations import chessboard_target
from raycal.sim import observe, poses

from conftest import cli_env

TRUTH = registry.get("pinhole")([600.0, 602.0, 322.0, 238.0, -0.25, 0.0, 0.0, 0.0, 0.0], (640, 480))


def _calibrated(seed, sigma=0.2, views=6):
    board = chessboard_target(8, 6, 0.04)
    P = poses.balanced(TRUTH, board, views, (0.5, 0.6, 0.7), seed=1)
    obs, _ = observe.observe(TRUTH, board, P, noise=sigma, seed=seed)
    return calibrate(obs, "pinhole", loss="linear", reject=False)


def test_report_structure_and_redundancy():
    res = _calibrated(0)
    m = res.model
    st = report(m)
    n = m.n_params
    assert st["redundancy"] == redundancy(m) == 2 * res.n_points - n - 6 * res.views_used
    C = np.array(st["correlation"]["matrix"], float)
    np.testing.assert_allclose(np.diag(C), 1.0, atol=1e-12)
    np.testing.assert_allclose(C, C.T, atol=1e-12)
    for a, b, r in st["high_correlations"]:
        i, j = m.names().index(a), m.names().index(b)
        assert abs(r) >= 0.9 and abs(C[i, j] - r) < 1e-12
    # k1 = −0.25 is real distortion, k2…k3 and the tangential terms are zero in the truth
    assert st["parameters"]["k1"]["significant"]
    assert "k1" not in st["insignificant"]
    assert m.metadata["statistics"]["insignificant"] == st["insignificant"]


def test_student_t_intervals_cover_the_truth_at_their_rate():
    """Over 60 calibrations with σ known (0.2 px, weights from it) the 95 % intervals of the 9
    parameters must cover the truth in 95 % of the cases: binomial 3σ band for 540 trials."""
    hits, trials = 0, 0
    for seed in range(60):
        st = report(_calibrated(100 + seed).model)
        for n, x in zip(TRUTH.names(), TRUTH.params):
            lo, hi = st["parameters"][n]["interval"]
            hits += lo <= x <= hi
            trials += 1
    rate = hits / trials
    band = 3 * np.sqrt(0.95 * 0.05 / trials)
    assert abs(rate - 0.95) <= band, rate


def test_info_json_reports_statistics(tmp_path):
    from raycal.io.modelfile import save
    res = _calibrated(1)
    save(res.model, tmp_path / "m.json")
    r = subprocess.run([sys.executable, "-m", "raycal.cli.main", "info", str(tmp_path / "m.json"), "--json"],
                       capture_output=True, text=True, env=cli_env())
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)["statistics"]
    assert set(st) >= {"sigma0", "redundancy", "parameters", "correlation", "high_correlations", "insignificant"}
    assert st["parameters"]["fx"]["interval"][0] < res.model.params[0] < st["parameters"]["fx"]["interval"][1]
