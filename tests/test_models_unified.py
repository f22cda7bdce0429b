"""Model-specific checks of the sphere models ``mei`` (OpenCV omnidir), ``double-sphere`` and
``eucm``: valid-domain boundaries, true-ray round trips, and cross-checks between the models where
they coincide (all three contain the unified camera model)."""
from __future__ import annotations

import numpy as np
import pytest

from raycal.models import registry

MEI, DS, EUCM = (registry.get(n) for n in ("mei", "double-sphere", "eucm"))


def _unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _cone(c, eps):
    """Two directions with z = c − eps and z = c + eps (|d| = 1)."""
    z = np.array([c - eps, c + eps])
    return np.stack([np.sqrt(1 - z * z), np.zeros(2), z], -1)


@pytest.mark.parametrize("xi", [0.6, 0.95, 1.7])
def test_mei_domain_boundary(xi):
    m = MEI([xi, 700, 700, 0.0, 640, 400, 0.0, 0.0, 0.0, 0.0], (1280, 800))
    m.field = lambda: (0.0, 0.0, np.inf)    # the model's own limit, not the field (base.py)
    w = min(xi, 1 / xi)
    q = m.project(_cone(-w, 1e-6))
    assert np.all(np.isnan(q[0])) and np.all(np.isfinite(q[1]))


@pytest.mark.parametrize("name,params", [
    ("mei", [1.12, 735.4, 734.9, 0.21, 639.6, 401.3, -0.262, 0.0715, 4.1e-4, -2.7e-4]),
    ("mei", [0.71, 520.0, 519.0, 0.0, 640.0, 400.0, -0.05, 0.01, 0.0, 0.0]),
    ("double-sphere", [156.82, 156.71, 254.93, 256.90, -0.175, 0.591]),
    ("double-sphere", [300.0, 300.0, 640.0, 400.0, 0.4, 0.35]),
    ("eucm", [157.23, 157.16, 254.88, 256.95, 0.601, 1.082]),
    ("eucm", [400.0, 401.0, 640.0, 400.0, 0.35, 0.8]),
])
def test_true_rays_round_trip(name, params, rng):
    m = registry.get(name)(params, (1280, 800))
    d = _unit(rng, 20000)
    q = m.project(d * 3.0)
    ok = np.all(np.isfinite(q), -1)
    assert ok.mean() > 0.5
    q, d = q[ok], d[ok]
    near = np.all(np.abs(q) < 1e4, -1)               # compare where pixels are not astronomical
    L = m.backproject(q[near])
    assert np.all(np.isfinite(L))
    assert np.linalg.norm(L[:, :3] - d[near], axis=-1).max() < 1e-9


def test_double_sphere_domain_boundary_and_invalid_pixels():
    m = DS([156.82, 156.71, 254.93, 256.90, -0.175, 0.591], (512, 512))
    w2 = m.w2()
    # w1 = (1 - a)/a for a > 0.5; w2 = (w1 + xi)/sqrt(2 w1 xi + xi² + 1)  (Usenko 2018, Eq. 43)
    w1 = (1 - 0.591) / 0.591
    assert w2 == pytest.approx((w1 - 0.175) / np.sqrt(2 * w1 * -0.175 + 0.175**2 + 1))
    q = m.project(_cone(-w2, 1e-6))
    assert np.all(np.isnan(q[0])) and np.all(np.isfinite(q[1]))
    # alpha > 0.5: pixels beyond r² = 1/(2 alpha - 1) have no ray
    r = 1 / np.sqrt(2 * 0.591 - 1)
    L = m.backproject([[254.93 + 156.82 * r * 1.001, 256.90]])
    assert np.all(np.isnan(L))


def test_eucm_domain_boundary():
    for a in (0.3, 0.72):
        m = EUCM([400.0, 400.0, 640.0, 400.0, a, 1.3], (1280, 800))
        m.field = lambda: (0.0, 0.0, np.inf)    # the model's own limit, not the field (base.py)
        w = m.w()
        assert w == pytest.approx(a / (1 - a) if a <= 0.5 else (1 - a) / a)
        # boundary direction: z = -w rho with rho² = beta (1 - z²) + z²
        b = 1.3
        z0 = -w * np.sqrt(b / (1 + w * w * (b - 1)))
        assert z0 == pytest.approx(-w * np.sqrt(b * (1 - z0 * z0) + z0 * z0))
        q = m.project(_cone(z0, 1e-6))
        assert np.all(np.isnan(q[0])) and np.all(np.isfinite(q[1]))


def test_the_three_models_agree_where_they_coincide(rng):
    """With xi = 0 the double sphere is EUCM with beta = 1; without distortion, mei with xi is
    EUCM with beta = 1, alpha = xi/(1 + xi), f = f_mei/(1 + xi). Three independent codes."""
    d = _unit(rng, 5000)
    d = d[d[:, 2] > -0.3]
    ds = DS([300.0, 310.0, 640.0, 400.0, 0.0, 0.42], (1280, 800))
    eu = EUCM([300.0, 310.0, 640.0, 400.0, 0.42, 1.0], (1280, 800))
    np.testing.assert_allclose(ds.project(d), eu.project(d), rtol=0, atol=1e-9)
    xi = 0.8
    mei = MEI([xi, 540.0, 558.0, 0.0, 640.0, 400.0, 0, 0, 0, 0], (1280, 800))
    eu = EUCM([540.0 / (1 + xi), 558.0 / (1 + xi), 640.0, 400.0, xi / (1 + xi), 1.0], (1280, 800))
    np.testing.assert_allclose(mei.project(d), eu.project(d), rtol=0, atol=1e-9)


def test_bounds_clamp():
    m = DS.example_model().with_params([-1, 150, 250, 250, 1.5, -0.2])
    assert m.params[0] > 0 and m.params[4] == 1.0 and m.params[5] == 0.0
    m = EUCM.example_model().with_params([150, 150, 250, 250, 1.2, -1.0])
    assert m.params[4] == 1.0 and m.params[5] > 0
    m = MEI.example_model()
    p = m.params.copy()
    p[0] = -0.3
    assert m.with_params(p).params[0] == 0.0


@pytest.mark.parametrize("name,params", [
    ("mei", [1.63, 640.0, 655.0, 1.3, 630.0, 410.0, 0.12, -0.03, 2e-3, -1.5e-3]),
    ("mei", [0.55, 640.0, 655.0, 0.0, 630.0, 410.0, -0.2, 0.05, -1e-3, 1e-3]),
    ("double-sphere", [300.0, 300.0, 640.0, 400.0, 0.4, 0.35]),
    ("double-sphere", [250.0, 251.0, 640.0, 400.0, -0.3, 0.7]),
    ("eucm", [400.0, 401.0, 640.0, 400.0, 0.35, 0.8]),
    ("eucm", [300.0, 301.0, 640.0, 400.0, 0.75, 1.6]),
])
def test_jacobians_beyond_the_examples(name, params, rng):
    """Analytic point/parameter Jacobians vs central differences on other parameter regimes
    (xi > 1 and < 1 with skew, alpha below and above 0.5), over rays up to the domain edge."""
    from conftest import numeric_jacobian
    m = registry.get(name)(params, (1280, 800))
    d = _unit(rng, 400)
    P = d * rng.uniform(0.5, 5, (len(d), 1))
    uv, JP, Jt = m.project(P, jacobians=True)
    ok = np.all(np.isfinite(uv), -1) & np.all(np.abs(uv) < 5e3, -1)
    assert ok.sum() > 100
    for k in np.flatnonzero(ok)[:40]:
        Jn = numeric_jacobian(lambda X: m.project(X[None])[0], P[k])
        np.testing.assert_allclose(JP[k], Jn, rtol=1e-6, atol=1e-6 * max(1, np.abs(Jn).max()))
        Jtn = numeric_jacobian(lambda th: m.with_params(th).project(P[k][None])[0], m.params)
        np.testing.assert_allclose(Jt[k], Jtn, rtol=1e-6, atol=1e-6 * max(1, np.abs(Jtn).max()))
