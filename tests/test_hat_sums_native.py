"""The compiled normal-matrix sums of data snooping's hat blocks (``raycal.core._normal.hat_sums``,
cpp/include/raycal/hat_sums.hpp) against the NumPy expressions of ``redundancy.hat_blocks`` they
replace: the same bits for the global-parameter counts of the models (with and without board-warp
columns), masked points (zero rows), blocks of 0, 1 and many points, terms over many decades; and
the hat blocks of a real calibration problem with and without the kernel."""
import numpy as np
import pytest

from raycal import observations
from raycal.calibrate import _view_data
from raycal.calibrate.problem import ReprojectionProblem
from raycal.models import registry
from raycal.solver import lm, redundancy

nat = getattr(lm._native_normal, "hat_sums", None)
pytestmark = pytest.mark.skipif(nat is None, reason="raycal.core._normal not built")


@pytest.mark.parametrize("nf", [3, 6, 8, 9, 12, 14, 16, 22])
def test_hat_sums_are_numpys(rng, nf):
    sizes = np.array([5, 0, 1, 48, 130, 7], np.int64)
    N, nl = int(sizes.sum()), 6
    G = rng.normal(size=(N, 2, nf)) * np.exp(rng.normal(size=(N, 2, nf)) * 3)
    H = rng.normal(size=(N, 2, nl)) * np.exp(rng.normal(size=(N, 2, nl)) * 3)
    keep = rng.random(N) > 0.2                       # masked points: zero rows, as hat_blocks
    G, H = G * keep[:, None, None], H * keep[:, None, None]
    A, Bb, Db = nat(G, H, sizes)
    assert np.array_equal(A, np.einsum("kdi,kdj->ij", G, G))
    assert np.array_equal(Bb, redundancy._block_sums(np.einsum("kdi,kdj->kij", G, H), sizes))
    assert np.array_equal(Db, redundancy._block_sums(np.einsum("kdi,kdj->kij", H, H), sizes))


def test_hat_blocks_with_and_without_the_kernel(real_data, rng, monkeypatch):
    obs = observations.load(real_data / "ocamcalib" / "Ladybug" / "urban_subpixel.obs.json")
    data = _view_data(obs)
    m = registry.get("rational").example_model()
    w, h = obs.image_size
    m.params[:4] = [w / 3, w / 3, w / 2, h / 2]
    L = np.zeros((len(data), 6))
    L[:, :3] = rng.normal(0, 0.05, (len(data), 3))
    L[:, 5] = 0.5
    prob = ReprojectionProblem(m.unrestricted(), data)
    active = np.ones(len(data), bool)
    active[2] = False
    masks = [rng.random(len(d[0])) > 0.1 for d in data]
    free = np.ones(m.n_params, bool)
    free[5] = False
    out = redundancy.hat_blocks(prob, m.params, L, active, masks, free)
    monkeypatch.setattr(lm._native_normal, "hat_sums", None)
    ref = redundancy.hat_blocks(prob, m.params, L, active, masks, free)
    assert out.keys() == ref.keys() and len(out) == len(data) - 1
    for b in out:
        assert np.array_equal(out[b][0], ref[b][0], equal_nan=True)
        assert np.array_equal(out[b][1], ref[b][1], equal_nan=True)
