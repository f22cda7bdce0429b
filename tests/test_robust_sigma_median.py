"""``loss.robust_sigma``'s median (the partition without ``np.median``'s generic handling) is
``np.median``'s value bit for bit: odd and even sizes, ties, magnitudes over decades."""
import numpy as np

from raycal.solver import loss


def test_median_is_numpys(rng):
    for n in list(range(1, 40)) + [319, 320, 767, 768]:
        for _ in range(20):
            x = np.abs(rng.normal(size=n)) * np.exp(rng.normal(size=n) * 3)
            if rng.random() < 0.3:
                x = np.round(x, 1)                      # ties
            assert np.float64(loss._median(x)).tobytes() == np.median(x).tobytes()


def test_robust_sigma_drops_non_finite_norms(rng):
    x = np.abs(rng.normal(size=101))
    y = np.concatenate([x, [np.nan, np.inf]])
    # σ of a 2-D Gaussian from the median norm: median / √(χ²₂⁻¹(½)) = median / √(2 ln 2)
    assert loss.robust_sigma(y) == float(np.median(x) / np.sqrt(loss.chi2_quantile(0.5, 2)))
    assert abs(loss.chi2_quantile(0.5, 2) - 2 * np.log(2)) < 1e-15
