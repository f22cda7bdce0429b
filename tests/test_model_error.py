"""The model-error test (issue 14): systematic structure in the residual field, pooled over views.

References: simulations whose truth is known — the model that generated the data must pass (at
α = 5 % in ≥ 95 % of seeds), a model that cannot represent the lens must be flagged: pinhole on
the 190° fisheye of 000 §5.1.3.1, Kannala–Brandt on the blob camera of 001 §7.3."""
from __future__ import annotations

import numpy as np
import pytest

from raycal.analysis.model_error import model_error
from raycal.calibrate import calibrate
from raycal.sim import presets


def _test(preset, model, seed, views=12):
    sim = presets.simulate(preset, views=views, noise=0.1, seed=seed)
    return model_error(calibrate(sim.observations, model, force=True))


@pytest.mark.parametrize("preset,model", [("thesis-fisheye190", "pinhole"),
                                          ("thesis-mpc-blobs", "kannala-brandt")])
def test_flags_a_model_that_cannot_represent_the_lens(preset, model):
    me = _test(preset, model, 0)
    assert me["verdict"] == "systematic" and me["p_value"] < 0.05 and me["systematic_px"] > 0.02


def test_true_model_passes_in_95_percent_of_seeds():
    passed = sum(_test("thesis-fisheye190", "kannala-brandt", seed)["verdict"] == "fits"
                 for seed in range(20))
    assert passed >= 19


@pytest.mark.parametrize("with_cov", [False, True])
def test_noise_only_residuals_have_the_nominal_level(with_cov):
    """Without any fit, pure noise residuals give F ~ F(2C, 2(N − C)) (χ²(2C) with their
    covariances given): rejections at α = 5 % in 5 % of trials (binomial 3σ band, 400 trials)."""
    from types import SimpleNamespace
    from raycal.observations import Observations, Target, View
    rng = np.random.default_rng(0)
    t = Target("t", "points", np.arange(300), rng.uniform(size=(300, 3)), {})
    rej = 0
    for k in range(400):
        q = rng.uniform([0, 0], [640, 480], (300, 2))
        v = View("a", "t", np.arange(300), q, np.tile(np.eye(2) * 0.09, (300, 1, 1)) if with_cov else None)
        res = SimpleNamespace(observations=Observations((640, 480), {"t": t}, [v]),
                              residuals=[rng.normal(0, 0.3, (300, 2))], inliers=[np.ones(300, bool)])
        rej += model_error(res)["verdict"] == "systematic"
    assert abs(rej / 400 - 0.05) <= 3 * np.sqrt(0.05 * 0.95 / 400)
