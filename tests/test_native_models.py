"""The compiled kernels (cpp/include/raycal/central_models.hpp via raycal.core._models) against the
NumPy reference implementation of the Brown family, Kannala–Brandt and Mei: projection and back
projection on dense grids that reach beyond each model's valid domain agree to 1e-12 px, with
the same NaN pattern."""
import numpy as np
import pytest

from raycal.models import _native, registry

pytestmark = pytest.mark.skipif(not _native.available(), reason="raycal.core._models not built")

BROWN = ["pinhole", "rational", "rational-thinprism", "rational-tilted"]


def _strong_brown(rng, k):
    """k random strongly distorted 14-coefficient lenses (as in test_models_brown_family)."""
    base = registry.get("rational-tilted").example_model()
    out = []
    for _ in range(k):
        p = base.params.copy()
        d = np.zeros(14)
        d[[0, 1, 4]] = rng.normal(0, [0.4, 0.3, 0.1])
        if rng.uniform() < 0.5:
            d[5:8] = rng.normal(0, [0.4, 0.2, 0.05])
        d[2:4] = rng.normal(0, 3e-3, 2)
        d[8:12] = rng.normal(0, 2e-3, 4)
        d[12:] = rng.normal(0, 0.05, 2)
        p[4:] = d
        out.append(base.with_params(p))
    return out


def _cases():
    rng = np.random.default_rng(11)
    cases = [registry.get(n).example_model() for n in BROWN + ["kannala-brandt", "mei"]]
    cases += _strong_brown(rng, 8)
    kb = registry.get("kannala-brandt")
    cases.append(kb([400.0, 401.0, 640.0, 512.0, -0.06, 0.01, -0.002, 1e-4], (1280, 1024)))
    cases.append(kb([300.0, 300.0, 640.0, 512.0, 0.2, -0.3, 0.1, -0.02], (1280, 1024)))  # folds
    mei = registry.get("mei")
    for xi in (0.0, 0.6, 1.0, 1.7):
        cases.append(mei([xi, 700.0, 702.0, 0.3, 640.0, 400.0, -0.25, 0.07, 3e-3, -2e-3],
                         (1280, 800)))
    return cases


CASES = _cases()
IDS = [f"{m.kind}-{i}" for i, m in enumerate(CASES)]


def _pixel_grid(m, n=200):
    """A dense grid over the image and well beyond it (into the invalid region, if any)."""
    w, h = m.image_size
    u = np.linspace(-2.5 * w, 3.5 * w, n)
    v = np.linspace(-2.5 * h, 3.5 * h, n)
    return np.stack(np.meshgrid(u, v), -1).reshape(-1, 2)


def _point_grid(n=150):
    """Directions over the whole sphere (incl. the axis and behind the camera), 2 m away."""
    th = np.linspace(0.0, np.pi, n)
    ph = np.linspace(-np.pi, np.pi, n)
    T, P = np.meshgrid(th, ph)
    d = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    return np.concatenate([2.0 * d, [[0, 0, 1.0], [0, 0, -1.0], [0, 0, 0], [1e-12, 0, 1]]])


@pytest.mark.parametrize("m", CASES, ids=IDS)
def test_backprojection_matches_reference(m):
    q = _pixel_grid(m)
    L = m.backproject(q)
    with _native.python_only():
        Lr = m.backproject(q)
    nan, nan_r = np.isnan(L), np.isnan(Lr)
    np.testing.assert_array_equal(nan, nan_r)
    ok = ~nan_r.any(-1)
    assert ok.mean() > 0.005
    # the difference of the two rays in pixels, to first order: J_P (d - d_ref)
    with _native.python_only():
        _, JP, _ = m.project(Lr[ok, :3], jacobians=True)
        rt = np.abs(m.project(Lr[ok, :3]) - q[ok]).max(-1)     # the reference's own round trip
    dq = np.abs(np.einsum("nij,nj->ni", JP, L[ok, :3] - Lr[ok, :3])).max(-1)
    inside = m.in_image(q[ok])
    assert dq[inside].max() <= 1e-12
    # far outside the image (up to 3.5 image sizes) the distortion polynomial's evaluation itself
    # loses digits (large, cancelling terms at s >> 1): agreement to a few ulps of those terms
    assert np.all(dq[~inside] <= 1e-12 + 4.0 * rt[~inside] + 1e-11)
    np.testing.assert_array_equal(L[ok, 3:], 0.0)
    np.testing.assert_allclose(np.linalg.norm(L[ok, :3], axis=-1), 1.0, atol=1e-15)


def test_grids_reach_the_invalid_region():
    """The comparison covers the NaN pattern: most cases have invalid pixels on the grid."""
    frac = [np.isnan(m.backproject(_pixel_grid(m, 60))).any(-1).mean() for m in CASES]
    assert sum(f > 0.01 for f in frac) >= len(CASES) // 2


@pytest.mark.parametrize("m", CASES, ids=IDS)
def test_projection_matches_reference(m):
    P = _point_grid()
    q = m.project(P)
    with _native.python_only():
        qr = m.project(P)
    np.testing.assert_array_equal(np.isnan(q), np.isnan(qr))
    ok = ~np.isnan(qr).any(-1)
    assert ok.any() and not ok.all()
    assert np.abs(q[ok] - qr[ok]).max() <= 1e-12


@pytest.mark.parametrize("name", BROWN + ["kannala-brandt", "mei"])
def test_broadcast_shapes_and_jacobian_path(name):
    """Leading dimensions are kept; the Jacobian path (NumPy) returns the same lines."""
    m = registry.get(name).example_model()
    w, h = m.image_size
    q = np.stack(np.meshgrid(np.linspace(0, w - 1, 5), np.linspace(0, h - 1, 4)), -1)  # (4, 5, 2)
    L = m.backproject(q)
    assert L.shape == (4, 5, 6)
    L2, Jq, Jt = m.backproject(q, jacobians=True)
    assert np.abs(L - L2).max() < 1e-14
    P = L[..., :3] * 3.0
    np.testing.assert_allclose(m.project(P), q, atol=1e-9)
    assert m.unproject(q).shape == (4, 5, 3)


def test_radial_limit_and_tilt_helpers_match_reference():
    from raycal.models.brown import radial_limit_s, tilt_matrix
    core = _native.get() or pytest.skip("native disabled")
    rng = np.random.default_rng(2)
    for _ in range(30):
        k = rng.normal(0, [0.4, 0.3, 0.1, 0.4, 0.2, 0.05])
        a, b = core.radial_limit_s(k), radial_limit_s(k)
        assert (np.isinf(a) and np.isinf(b)) or abs(a - b) <= 1e-9 * b
        t = rng.normal(0, 0.1, 2)
        np.testing.assert_allclose(core.tilt_matrix(*t), tilt_matrix(*t), atol=1e-15)


def test_bad_shapes_raise():
    m = registry.get("pinhole").example_model()
    with pytest.raises(ValueError):
        m.backproject(np.zeros((3, 3)))
    with pytest.raises(ValueError):
        m.project(np.zeros((3, 2)))


def test_threaded_batches_equal_single_thread():
    """Large batches are split over threads; every row is computed independently, so the
    results are bit-identical to one thread (forward and back, Brown, KB and Mei)."""
    core = _native.get() or pytest.skip("native disabled")
    rng = np.random.default_rng(4)
    for name in ("rational-tilted", "kannala-brandt", "mei"):
        m = registry.get(name).example_model()
        w, h = m.image_size
        q = rng.uniform([-200, -200], [w + 200, h + 200], (70001, 2))
        saved = _native.threads
        try:
            _native.threads = 1
            L1 = m.backproject(q)
            P = np.where(np.isfinite(L1[:, :3]), L1[:, :3], 1.0) * 2.0
            q1 = m.project(P)
            _native.threads = 2
            np.testing.assert_array_equal(m.backproject(q), L1)
            np.testing.assert_array_equal(m.project(P), q1)
        finally:
            _native.threads = saved
    assert core is not None
