"""A nested model's calibration (``rational`` runs the whole ``pinhole`` one on the same views)
shares the model-independent generic initialisation and detection scatter with the outer
calibration (``raycal.calibrate.reuse``): each is computed once per outermost call, separate
calls share nothing, and the result is the one computed without sharing, bit for bit."""
import numpy as np

from raycal import observations
from raycal.calibrate import calibrate, init, quality, reuse


def test_nested_calibration_shares_the_init_and_the_result_is_unchanged(real_data, monkeypatch):
    obs = observations.load(real_data / "ocamcalib" / "Ladybug" / "urban_subpixel.obs.json")
    calls = {"init": 0, "scatter": 0}
    gi, ds = init.generic_init, quality.detection_scatter

    def count_init(*a, **k):
        calls["init"] += 1
        return gi(*a, **k)

    def count_scatter(*a, **k):
        calls["scatter"] += 1
        return ds(*a, **k)
    monkeypatch.setattr(init, "generic_init", count_init)
    monkeypatch.setattr(quality, "detection_scatter", count_scatter)
    res = calibrate(obs, "rational")
    assert res.info["start"] and calls == {"init": 1, "scatter": 1}   # not 2 each (nested pinhole)
    calibrate(obs, "rational")
    assert calls == {"init": 2, "scatter": 2}                       # a new call: computed again
    # without sharing: every call computes afresh; the same bits
    monkeypatch.setattr(reuse, "once", lambda kind, arrays, extra, compute: compute())
    ref = calibrate(obs, "rational")
    # (per call: one init — the nested pinhole's converged Zhang start needs no generic start —
    # and three scatters: that pinhole's start test and result check, the rational's check)
    assert calls == {"init": 3, "scatter": 5}
    assert np.array_equal(res.model.params, ref.model.params)
    assert np.array_equal(res.poses, ref.poses, equal_nan=True)
    assert res.rms_px == ref.rms_px and res.n_outliers == ref.n_outliers
