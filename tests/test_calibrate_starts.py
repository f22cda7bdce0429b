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


def _count(monkeypatch, module, name, key):
    """``{key: n}``: how often ``module.name`` is called from here on."""
    calls = {key: 0}
    fn = getattr(module, name)

    def count(*a, **k):
        calls[key] += 1
        return fn(*a, **k)
    monkeypatch.setattr(module, name, count)
    return calls


def _count_init(monkeypatch):
    return _count(monkeypatch, init, "generic_init", "init")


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


def test_ray_fit_stops_at_the_first_start_that_is_good_enough(real_data, monkeypatch):
    # the perspective start's exactness test (zhang.EXACT_PX) needs one exact fit, not the best
    # of five focal starts: the first start that reaches it is returned, and it is exact
    from raycal.calibrate import zhang
    from raycal.models import registry
    from raycal import solver
    obs = _load(real_data, "Ladybug")
    views = [(obs.object_points(v), np.asarray(v.pixels, float)) for v in obs.views]
    K, _ = zhang.zhang_init(views, obs.image_size)
    q = np.concatenate([p for _, p in views])
    d = np.c_[q, np.ones(len(q))] @ np.linalg.inv(K).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    kw = dict(centre=K[:2, 2], focal=float(np.sqrt(K[0, 0] * K[1, 1])))
    n = _count(monkeypatch, solver, "solve", "solve")
    cls = registry.get("pinhole")
    m_all, rms_all = init.fit_model_to_rays(cls, obs.image_size, q, d, **kw)
    n_all, n["solve"] = n["solve"], 0
    m1, rms1 = init.fit_model_to_rays(cls, obs.image_size, q, d, good_px=zhang.EXACT_PX, **kw)
    assert rms1 <= zhang.EXACT_PX and rms_all <= zhang.EXACT_PX
    assert n["solve"] < n_all                     # the other focal starts were not run
    # the same pinhole to round-off (the rays are an exact pinhole's: K)
    np.testing.assert_allclose(m1.params, m_all.params, rtol=1e-9)
