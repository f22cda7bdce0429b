"""The compiled sums of the generic initialisation's centre-grid pass (``raycal.core._initgrid``,
cpp/include/raycal/centre_grid.hpp) against the NumPy expressions of
``init._fit_at_centres_planar`` they replace (the reference, ``RAYCAL_NATIVE=0``): the same bits —
on random terms with segments of 1 to 300 points (numpy's reduceat: first term plus the pairwise
sum of the rest, with its 8-way blocks and the halving above 128 terms), and the whole
initialisation (polynomial, centre, every pose) on the real OCamCalib subsets."""
import numpy as np
import pytest

from raycal import observations
from raycal.calibrate import init

pytestmark = pytest.mark.skipif(init._native_grid is None, reason="raycal.core._initgrid not built")
G = init._native_grid


def _segments(rng):
    sizes = np.array([1, 2, 7, 8, 9, 17, 128, 129, 300, 48])
    starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    return sizes, starts, starts[:-1], int(starts[-1])


def _terms(rng, n, k=None):
    # magnitudes over many decades: any change of the summation order shows in the bits
    shape = (n,) if k is None else (n, k)
    return rng.normal(size=shape) * np.exp(rng.normal(size=shape) * 3)


def test_stage1_sums_are_numpys(rng):
    sizes, seg, st, n = _segments(rng)
    u, v, x, y = (_terms(rng, n) for _ in range(4))
    sc, Gl = G.stage1(u, v, x, y, seg)
    M = np.stack([v * x, v * y, -u * x, -u * y, v, -u], -1)
    sc_ref = np.sqrt(np.add.reduceat(M * M, st, axis=0))
    sc_ref[sc_ref == 0] = 1.0
    Ms = M / np.repeat(sc_ref, sizes, axis=0)
    i, j = np.tril_indices(6)
    assert np.array_equal(sc, sc_ref)
    assert np.array_equal(Gl, np.add.reduceat(Ms[:, i] * Ms[:, j], st, axis=0))


def test_basis_is_numpys(rng, monkeypatch):
    p = _terms(rng, 500, 2)
    b = init._stage2_basis(p)
    monkeypatch.setattr(init, "_native_grid", None)
    assert np.array_equal(b, init._stage2_basis(p))


def test_candidate_sums_are_numpys(rng):
    sizes, seg, st, n = _segments(rng)
    S = len(sizes)
    x, y, u, v = (_terms(rng, n) for _ in range(4))
    c = rng.normal(size=(S, 6))
    rep = np.repeat(np.arange(S), sizes)
    A = c[rep, 0] * x + c[rep, 1] * y + c[rep, 2]
    B = c[rep, 3] * x + c[rep, 4] * y + c[rep, 5]
    assert np.array_equal(G.flip_sums(c, x, y, u, v, seg), np.add.reduceat(A * u + B * v, st))
    R = rng.normal(size=(S, 3, 3))
    Xl = _terms(rng, n, 3)
    tt = rng.normal(size=(S, 2))
    p = np.stack([u, v], 1)
    basis = init._stage2_basis(p)
    pp = u * u + v * v
    MtM, Mm, Mb, mb, bb = G.stage2(R, Xl, tt, u, v, basis, pp, seg)
    Y = np.einsum("kij,kj->ki", R[rep], Xl)
    A, B, Z = Y[:, 0] + tt[rep, 0], Y[:, 1] + tt[rep, 1], Y[:, 2]
    AB, Ap = A * A + B * B, A * u + B * v
    i, j = np.tril_indices(4)
    s = lambda a: np.add.reduceat(a, st, axis=0)   # noqa: E731
    assert np.array_equal(MtM, s(basis[:, i] * basis[:, j] * AB[:, None]))
    assert np.array_equal(Mm, -s(basis * Ap[:, None]))
    assert np.array_equal(Mb, s(basis * (Ap * Z)[:, None]))
    assert np.array_equal(mb, -s(pp * Z))
    assert np.array_equal(bb, s(pp * Z * Z))


@pytest.mark.parametrize("cam", ["Fisheye2", "Ladybug", "KaidanOmni", "MiniOmni"])
def test_generic_init_is_the_numpy_one(real_data, cam, monkeypatch):
    obs = observations.load(real_data / "ocamcalib" / cam / "urban_subpixel.obs.json")
    views = [(obs.object_points(v), np.asarray(v.pixels, float)) for v in obs.views]
    poly, P = init.generic_init(views, obs.image_size)
    monkeypatch.setattr(init, "_native_grid", None)
    poly_ref, P_ref = init.generic_init(views, obs.image_size)
    assert np.array_equal(poly.c, poly_ref.c) and np.array_equal(poly.a, poly_ref.a)
    assert poly.focal_px == poly_ref.focal_px
    assert np.array_equal(P, P_ref)


def test_centre_grid_level_is_the_numpy_one(real_data, monkeypatch):
    # one grid level of centres: every centre's polynomial, poses and angular cost (the cost
    # picks the centre, so it must have the same bits too)
    obs = observations.load(real_data / "ocamcalib" / "Fisheye2" / "urban_subpixel.obs.json")
    views = [(obs.object_points(v), np.asarray(v.pixels, float)) for v in obs.views]
    w, h = obs.image_size
    N = 0.5 * np.hypot(w, h)
    pk = init._PlanarPack(views, [init.plane_frame(X) for X, _ in views])
    c0 = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    cs = [c0 + np.array([i, j]) * 0.05 * np.array([w, h]) for i in (-2, 0, 2) for j in (-1, 0, 1)]
    out = init._fit_at_centres_planar(pk, cs, N)
    monkeypatch.setattr(init, "_native_grid", None)
    ref = init._fit_at_centres_planar(pk, cs, N)
    assert sum(r is not None for r in ref) >= 5          # real fits, not all refused
    for a, b in zip(out, ref):
        assert (a is None) == (b is None)
        if a is not None:
            assert a[2] == b[2] and np.array_equal(a[0].a, b[0].a)
            for (Ra, ta), (Rb, tb) in zip(a[1], b[1]):
                assert np.array_equal(Ra, Rb) and np.array_equal(ta, tb)
