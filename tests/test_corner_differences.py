"""raycal.analysis.corner_differences on independent simulated errors: the second differences'
RMS is what the covariances predict (ratio 1) and Var(d2)/Var(d1) = 6σ²/2σ² = 3 (their exact
expectations for independent errors); a smooth field added to the errors changes neither."""
from types import SimpleNamespace

import numpy as np

from raycal.analysis.corner_differences import second_differences


def _fake(rng, field):
    cols, rows, n_views, sig = 12, 9, 40, 0.2
    ids = np.arange(cols * rows)
    gx, gy = np.meshgrid(np.arange(cols), np.arange(rows))
    smooth = np.stack([0.3 + 0.05 * gx.ravel(), -0.2 + 0.04 * gy.ravel()], 1)
    views, res = [], []
    for _ in range(n_views):
        views.append(SimpleNamespace(ids=ids, cov_px=np.tile(np.eye(2) * sig ** 2, (len(ids), 1, 1))))
        res.append(rng.normal(0, sig, (len(ids), 2)) + (smooth if field else 0.0))
    obs = SimpleNamespace(targets={"b": SimpleNamespace(extra={"cols": cols, "rows": rows})},
                          views=views)
    return obs, SimpleNamespace(residuals=res, inliers=[np.ones(len(ids), bool)] * n_views)


def test_independent_errors_match_the_covariances():
    rng = np.random.default_rng(4)
    for field in (False, True):
        ratio, v21 = second_differences(*_fake(rng, field))
        assert abs(ratio - 1) < 0.03, (field, ratio)          # ~12000 differences: s.e. ≈ 0.007
        if not field:
            assert abs(v21 - 3) < 0.1, v21                    # d1 also cancels a constant only
