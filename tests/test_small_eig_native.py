"""The generic initialisation's small dense linear algebra (``raycal.core._smalleig``, used by
``init._min_eigvec`` / ``init._polar32``) against LAPACK (``numpy.linalg.eigh`` / ``svd``): the
smallest eigenvector of 6 × 6 Gram matrices and the polar factor of 3 × 2 matrices to
round-off, LAPACK's answer on the rows the kernel declines, and ``generic_init`` on real
corners equal to the LAPACK path's to round-off."""
import numpy as np
import pytest

from raycal.calibrate import init

nat = init._native_eig
pytestmark = pytest.mark.skipif(nat is None, reason="C++ core not built (tools/dev-build)")


def _aligned(h, ref):
    return h * np.sign(np.sum(h * ref, axis=1))[:, None]


def test_min_eigvec_is_lapacks_smallest_eigenvector(rng):
    # Gram matrices as the centre grid builds them: unit-norm columns of a tall M with a null
    # vector up to noise (σ from 0 — exactly singular — to 1e-2), over many scales
    S = 400
    G = np.empty((S, 6, 6))
    for k in range(S):
        M = rng.normal(size=(int(rng.integers(8, 60)), 6))
        n = rng.normal(size=6)
        M -= np.outer(M @ n / (n @ n), n)                 # n in the null space
        M += rng.normal(size=M.shape) * [0.0, 1e-9, 1e-5, 1e-2][k % 4]
        M = M / np.linalg.norm(M, axis=0) * 10.0 ** rng.uniform(-3, 3)
        G[k] = M.T @ M
    w, EV = np.linalg.eigh(G)
    h = init._min_eigvec(G)
    ref = EV[:, :, 0]
    # eigenvector error bound: ε‖G‖ / gap (Davis–Kahan), a few ε of slack
    gap = (w[:, 1] - w[:, 0]) / w[:, -1]
    err = np.linalg.norm(_aligned(h, ref) - ref, axis=1)
    assert np.all(err <= 50 * np.finfo(float).eps / gap + 1e-15)
    assert np.allclose(np.linalg.norm(h, axis=1), 1.0, rtol=0, atol=1e-15)
    big = np.argmax(np.abs(h), axis=1)
    assert np.all(h[np.arange(S), big] > 0)                 # the documented sign


def test_min_eigvec_declines_non_finite_rows_to_lapack(rng):
    G = np.stack([np.eye(6)] * 3)
    G[0] = np.diag([3.0, 2.0, 5.0, 0.5, 4.0, 6.0])
    G[1, 2, 3] = G[1, 3, 2] = np.nan
    v, ok = nat.min_eigvec6(G)
    assert ok.tolist() == [1, 0, 1]
    assert np.array_equal(np.abs(v[0]), np.eye(6)[3])       # diag: e_3, exact


def test_polar32_is_u_vt_of_the_thin_svd(rng):
    A = rng.normal(size=(500, 3, 2)) * 10.0 ** rng.uniform(-4, 4, (500, 1, 1))
    A[:100] = np.linalg.qr(rng.normal(size=(100, 3, 2)))[0] + rng.normal(size=(100, 3, 2)) * 1e-6
    A[100] = [[1.0, 2.0], [2.0, 4.0], [3.0, 6.0]]           # dependent columns: LAPACK's answer
    Uu, s, Vt = np.linalg.svd(A, full_matrices=False)
    ref = Uu @ Vt
    P = init._polar32(A)
    cond = s[:, 0] / s[:, 1]
    ok = np.isfinite(cond) & (cond < 1e3)
    assert np.all(np.abs(P - ref).max(axis=(1, 2))[ok] <= 20 * np.finfo(float).eps * cond[ok] ** 2)
    assert np.array_equal(P[100], ref[100])
    _, okk = nat.polar32(A)
    assert okk[100] == 0


@pytest.mark.parametrize("cam", ["Fisheye2", "Ladybug", "KaidanOmni", "MiniOmni"])
def test_generic_init_with_the_kernels_equals_the_lapack_path(real_data, cam, monkeypatch):
    # the same centre, polynomial and poses to round-off (the picked grid centre is the same
    # bits: the kernels move the cost of each centre by round-off only, far below the grid's
    # cost differences on these sets)
    from raycal import observations
    obs = observations.load(real_data / "ocamcalib" / cam / "urban_subpixel.obs.json")
    views = [(obs.object_points(v), np.asarray(v.pixels, float)) for v in obs.views]
    poly, P = init.generic_init(views, obs.image_size)
    monkeypatch.setattr(init, "_native_eig", None)
    poly0, P0 = init.generic_init(views, obs.image_size)
    assert np.array_equal(poly.c, poly0.c)
    assert np.allclose(poly.a, poly0.a, rtol=1e-9, atol=1e-12)
    assert np.allclose(P, P0, rtol=0, atol=1e-9)
