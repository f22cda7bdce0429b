"""The ``X+ff`` fit's own σ̂0 (issue 11): its residuals weighted by the detections' covariances over
its effective redundancy (calibrate/freefunction/redundancy.py), not the base model's σ̂0."""
from __future__ import annotations

import numpy as np

from raycal import tables as ft
from raycal.calibrate import calibrate, freefunction as ff
from raycal.calibrate.synthetic import simulate_views
from raycal.models import registry
from raycal.models.freefunction import FreeFunctionModel
from test_freefunction import blob_field


def _sim(amp, seed, views=6):
    """A pinhole camera (+ ``amp`` px local y-blobs) seen with Gaussian noise of 0.1 px whose
    covariance the views state exactly, and its plain least-squares pinhole calibration."""
    base = registry.get("pinhole").example_model()
    w, h = base.image_size
    truth = (FreeFunctionModel.wrap(base, ft.fit_field(blob_field(w, h, amp, 350.0), w, h, 16, 8,
                                                       "svd")) if amp else base)
    obs, _ = simulate_views(truth, n_views=views, cols=15, rows=10, spacing=0.025, sigma_px=0.1,
                            seed=seed, give_sigma=True)
    return calibrate(obs, "pinhole", loss="linear", reject=False, warp="none", target_sigma=0.0,
                     force=True, snooping=False)


def test_ff_sigma0_is_its_own():
    """A pinhole camera with 4 px blobs: the pinhole leaves them (σ̂0 > 2, the simulation's
    covariances are exact), the free-function refinement takes them up and reports its OWN
    σ̂0, near 1 (the simulation's truth); the base's σ̂0 stays in ``base_sigma0``. Upper limit
    1.12: the field's ridge shrinks the blobs' peaks a little (a bias that can only raise
    σ̂0; measured 1.06–1.07 over seeds 0, 1), the lower limit 0.95 three standard deviations
    (√(1/2r), r ≈ 1100) below 1."""
    base = _sim(4.0, 0)
    assert base.sigma0 > 2.0, base.sigma0
    out = ff.refine(base, guard=False)
    own = out.info["free_function"]["sigma0"]
    assert out.model.metadata["base_sigma0"] == base.sigma0
    assert out.sigma0 == own["sigma0"] == out.model.metadata["sigma0"]
    assert 0.95 <= out.sigma0 <= 1.12, own
    # the field took effective parameters (between 0 and its column count) from the redundancy
    assert 20 < own["field_effective_params"] < own["observations"] / 2, own
    assert own["redundancy"] == own["observations"] - own["effective_params"]


def test_ff_redundancy_counts_the_field_monte_carlo():
    """No systematic error (the pinhole fits), the field forced on (``guard=False``): the field
    then follows the noise, and its effective parameters must be subtracted from the
    redundancy — the pooled σ̂0² of three seeds is 1 within three standard deviations
    (√(2/Σr)), the simulation's truth. The zero field's redundancy is the parametric count
    ``n − free intrinsics − 6 V`` exactly."""
    om, red = 0.0, 0.0
    for seed in range(3):
        base = _sim(0.0, seed, views=4)
        out = ff.refine(base, guard=False)
        own = out.info["free_function"]["sigma0"]
        assert own["field_effective_params"] > 5, own
        om += own["sigma0"] ** 2 * own["redundancy"]
        red += own["redundancy"]
    assert abs(om / red - 1.0) <= 3 * np.sqrt(2.0 / red), (om / red, red)
    z = ff.refine_if_systematic(base)
    assert z.info["free_function_gate"]["applied"] is False       # the pinhole fits
    zo = z.info["free_function"]["sigma0"]
    nfree = base.model.n_params
    assert abs(zo["redundancy"] - (zo["observations"] - nfree - 6 * base.views_used)) < 1e-6, zo


# measured on the repository subset (bench_ff_sigma0): kannala-brandt on Fisheye2 is systematic
# by the model-error test (p = 3e-5, σ̂0 1.76), kannala-brandt+ff fits (p = 0.85) with its own
# σ̂0 1.46. (scaramuzza+ff on MiniOmni stays systematic, p = 2e-6, own σ̂0 6.28: MiniOmni's open
# case is test_corner_covariance.py::test_real_sigma0[MiniOmni].)
def test_real_fisheye2_ff_fits_with_sigma0_in_band(real_data):
    """Done-when on Fisheye2, with a model that fits: kannala-brandt leaves a systematic field
    (model-error test at α = 5 %), kannala-brandt+ff passes the test, and the refined fit's own
    σ̂0 (weighted by the detector's covariances, over its effective redundancy) lies in
    [0.5, 2] (σ̂0 = 1 when the covariances describe the errors)."""
    from raycal.analysis.model_error import model_error
    from test_corner_covariance import _real_obs
    res = calibrate(_real_obs("Fisheye2", real_data), "kannala-brandt+ff")
    gate = res.info["free_function_gate"]
    assert gate["applied"] and gate["before"]["verdict"] == "systematic", gate
    assert model_error(res)["verdict"] == "fits"
    assert res.sigma_known and 0.5 <= res.sigma0 <= 2.0, res.sigma0
    assert res.model.metadata["base_sigma0"] != res.sigma0          # its own, not the base's
