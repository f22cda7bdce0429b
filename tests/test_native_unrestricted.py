"""The compiled kernels' unrestricted mode (``brown_project_jac(..., unrestricted=True)``,
``brown_project_unrestricted``): the projection and Jacobians of
:meth:`~raycal.models.brown.BrownModel.unrestricted` copies (the estimation objective, OpenCV's
formula at every point) against central finite differences and against the NumPy reference to
round-off with the same NaN pattern, also beyond the valid domain (behind the camera, past the
monotonic limit) where the restricted kernels give NaN."""
import numpy as np
import pytest

from raycal.models import _native, registry

pytestmark = pytest.mark.skipif(not _native.available(), reason="raycal.core._models not built")


def _cases():
    rng = np.random.default_rng(5)
    out = []
    for name in ("pinhole", "rational", "rational-thinprism"):
        base = registry.get(name).example_model()
        out.append(base.unrestricted())
        p = base.params.copy()
        p[4:] += rng.normal(0, 0.02, len(p) - 4)
        if name == "rational":
            p[9:12] = [0.3, -0.1, 0.02]
        out.append(base.with_params(p).unrestricted())
    return out


CASES = _cases()
IDS = [f"{m.kind}-{i}" for i, m in enumerate(CASES)]


def _points(m, rng, n=400):
    """Points over the image, behind the camera and far off axis (beyond the monotonic limit)."""
    w, h = m.image_size
    q = np.c_[rng.uniform(0, w, n), rng.uniform(0, h, n)]
    with _native.python_only():
        d = m.unproject(q)
    P = d * rng.uniform(0.5, 3.0, (n, 1))
    bad = np.c_[rng.normal(0, 1, (50, 2)), -rng.uniform(0.1, 1, 50)]
    far = np.c_[rng.normal(0, 5, (50, 2)), np.full(50, 1.0)]
    return np.concatenate([P[np.all(np.isfinite(P), axis=1)], bad, far, [[1.0, 2.0, 0.0]]])


@pytest.mark.parametrize("m", CASES, ids=IDS)
def test_unrestricted_kernel_matches_numpy_reference(m):
    rng = np.random.default_rng(2)
    P = _points(m, rng)
    assert not m.domain_enforced and m._native_unrestricted()      # the compiled path runs
    uv, JP, Jt = m.project(P, jacobians=True)
    uvn = m.project(P)
    with _native.python_only():
        uv0, JP0, Jt0 = m.project(P, jacobians=True)
        uvn0 = m.project(P)
    # beyond the domain: the restricted model gives NaN there, the unrestricted formula values
    restricted = m.copy()
    restricted.domain_enforced = True
    outside = ~np.all(np.isfinite(restricted.project(P)), axis=1)
    assert np.sum(outside & np.all(np.isfinite(uv), axis=1)) >= 50
    assert np.all(np.isnan(uv[-1]))                                   # Z = 0: undefined
    for a, b in ((uv, uv0), (JP, JP0), (Jt, Jt0), (uvn, uvn0)):
        assert np.array_equal(np.isnan(a), np.isnan(b))
        f = np.isfinite(b)
        assert np.all(np.abs(a[f] - b[f]) <= 1e-9 * (1 + np.abs(b[f])))


@pytest.mark.parametrize("m", CASES, ids=IDS)
def test_unrestricted_kernel_jacobians_match_finite_differences(m):
    rng = np.random.default_rng(1)
    P = _points(m, rng)[:-1]
    uv, JP, Jt = m.project(P, jacobians=True)
    ok = np.all(np.isfinite(uv), axis=1)
    assert ok.sum() > 300
    P, uv, JP, Jt = P[ok], uv[ok], JP[ok], Jt[ok]
    # central differences, steps 1e-6 of the point's distance / the parameter's size (or 0.1):
    # truncation ~ h² (largest far off axis, s ≈ 60, where k6 s³ is steep: ≈ 7e-6 relative),
    # round-off ~ ε |uv| / h (pixels of 1e8 far off axis): the limit of
    # tests/test_native_jacobians.py plus that round-off
    eps = np.finfo(float).eps
    for j in range(3):
        h = 1e-6 * np.linalg.norm(P, axis=1)
        dP = np.zeros_like(P)
        dP[:, j] = h
        fd = (m.project(P + dP) - m.project(P - dP)) / (2 * h[:, None])
        err = np.abs(fd - JP[:, :, j])
        lim = 1e-5 * (1 + np.abs(JP[:, :, j])) + 8 * eps * np.abs(uv) / h[:, None]
        assert np.all(err <= lim), (j, err.max())
    for j in range(m.n_params):
        h = 1e-6 * max(abs(m.params[j]), 0.1)
        pp, pm = m.params.copy(), m.params.copy()
        pp[j] += h
        pm[j] -= h
        mp, mm = m.with_params(pp), m.with_params(pm)
        fd = (mp.project(P) - mm.project(P)) / (2 * h)
        err = np.abs(fd - Jt[:, :, j])
        lim = 1e-5 * (1 + np.abs(Jt[:, :, j])) + 8 * eps * np.abs(uv) / h
        assert np.all(err <= lim), (m.names()[j], err.max())
