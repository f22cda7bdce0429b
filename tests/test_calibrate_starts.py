"""The generic start is the fallback of the perspective one (issue 17): a model of the perspective
family whose Zhang start converges to a fit that explains the corners to their own scatter does
not run the generic initialisation; where the perspective fit does not converge or is worse than
the noise, the generic start runs and the result is the one of both starts, bit for bit."""
import numpy as np

import raycal.calibrate as cal
from raycal import observations
from raycal.calibrate import calibrate, init


def _load(real_data, cam):
    return observations.load(real_data / "ocamcalib" / cam / "urban_subpixel.obs.json")


def _count_init(monkeypatch):
    calls = {"init": 0}
    gi = init.generic_init

    def count(*a, **k):
        calls["init"] += 1
        return gi(*a, **k)
    monkeypatch.setattr(init, "generic_init", count)
    return calls


def test_converged_perspective_start_skips_the_generic_start_and_ends_where_both_do(
        real_data, monkeypatch):
    obs = _load(real_data, "Ladybug")
    calls = _count_init(monkeypatch)
    res = calibrate(obs, "pinhole")
    assert calls["init"] == 0
    assert res.info["start"] == "perspective" and set(res.info["starts_whitened_rms"]) == {"perspective"}
    monkeypatch.setattr(cal, "_settled", lambda *a: False)      # both starts, as before
    both = calibrate(obs, "pinhole")
    assert calls["init"] == 1 and set(both.info["starts_whitened_rms"]) == {"generic", "perspective"}
    # the figures BENCHMARKS.md reports (RMS to 4 decimals, outliers, LM iterations within the
    # round's confirmation) are those of the two-start fit, and the parameters agree far inside
    # their own standard deviations (the same minimum reached from two starts)
    assert round(res.rms_px, 4) == round(both.rms_px, 4) and res.n_outliers == both.n_outliers
    sd = np.sqrt(np.diag(both.model.covariance))
    assert np.all(np.abs(res.model.params - both.model.params) <= 1e-3 * sd)


def test_perspective_fit_above_the_scatter_falls_back_to_both_starts(real_data, monkeypatch):
    # a pinhole on the ~180° Fisheye2: the perspective fit converges, but to an RMS above the
    # corners' scatter (the generic start's basin is lower: BENCHMARKS.md, issue 17 fourth round)
    obs = _load(real_data, "Fisheye2")
    calls = _count_init(monkeypatch)
    res = calibrate(obs, "pinhole")
    assert calls["init"] == 1 and "generic" in res.info["starts_whitened_rms"]
    monkeypatch.setattr(cal, "_settled", lambda *a: False)
    both = calibrate(obs, "pinhole")
    assert np.array_equal(res.model.params, both.model.params)
    assert res.rms_px == both.rms_px and res.n_outliers == both.n_outliers


def test_unconverged_perspective_fit_falls_back_to_the_generic_start(real_data, monkeypatch):
    obs = _load(real_data, "Ladybug")
    calls = _count_init(monkeypatch)
    res = calibrate(obs, "pinhole", max_iter=2, force=True)      # no LM run can converge in 2
    assert calls["init"] == 1 and "generic" in res.info["starts_whitened_rms"]
