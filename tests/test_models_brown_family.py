"""Model-specific checks of the OpenCV Brown–Conrady family (pinhole, rational,
rational-thinprism, rational-tilted): the monotonic-radius limit, domain boundaries, caching,
clamping, and back projection against ground-truth rays (not only self-consistency)."""
from __future__ import annotations

import numpy as np
import pytest

from raycal.models import registry
from raycal.models.brown import MIN_FOCAL, radial_limit_s

from conftest import numeric_jacobian


def _scan_limit(k, r_hi=6.0, n=600_001):
    """First radius where r N(r²)/M(r²) stops increasing (or M ≤ 0), by brute-force scan."""
    k1, k2, k3, k4, k5, k6 = k
    r = np.linspace(0, r_hi, n)
    s = r * r
    M = 1 + k4 * s + k5 * s * s + k6 * s ** 3
    f = r * (1 + k1 * s + k2 * s * s + k3 * s ** 3) / M
    bad = (np.diff(f) <= 0) | (M[1:] <= 0)
    return r[np.argmax(bad)] if bad.any() else np.inf, r[1] - r[0]


@pytest.mark.parametrize("k", [(-0.35, 0, 0, 0, 0, 0), (-0.291, 0.0864, -0.0107, 0, 0, 0),
                               (0.6, -0.02, 0.001, 0.95, 0.11, -0.002), (0.1, 0.01, 0, 0, 0, 0),
                               (0.05, 0.0, 0.0, -0.2, 0.0, 0.0)])
def test_radial_limit_matches_brute_force_scan(k):
    r_scan, h = _scan_limit(k)
    r = np.sqrt(radial_limit_s(k))
    if np.isinf(r_scan):
        assert r > 6.0
    else:
        assert abs(r - r_scan) <= 2 * h


def test_projection_domain_boundaries():
    m = registry.get("rational").example_model()
    p = m.params.copy()
    p[6:8] = 0.0                 # radial only: the boundary is exactly r_max (no fold)
    m = m.with_params(p)
    r = m.r_max
    phi = 0.3
    inside = np.array([r * (1 - 1e-6) * np.cos(phi), r * (1 - 1e-6) * np.sin(phi), 1.0])
    outside = np.array([r * (1 + 1e-6) * np.cos(phi), r * (1 + 1e-6) * np.sin(phi), 1.0])
    uv = m.project(np.stack([inside, outside, [0.1, 0.1, 0.0], [0.1, 0.1, -1.0], [0, 0, 0]]))
    assert np.all(np.isfinite(uv[0]))
    assert np.all(np.isnan(uv[1:]))
    uv, JP, Jt = m.project(outside[None], jacobians=True)
    assert np.all(np.isnan(JP)) and np.all(np.isnan(Jt))


def test_r_max_cache_follows_parameters():
    m = registry.get("pinhole").example_model()
    r0 = m.r_max
    p = m.params.copy()
    p[4] = -0.5                                       # stronger barrel: limit moves inwards
    m2 = m.with_params(p)
    assert m2.r_max < r0 and m.r_max == r0
    m.params = p                                     # even a direct assignment is seen
    assert m.r_max == m2.r_max
    assert m2.r_max == pytest.approx(np.sqrt(radial_limit_s([-0.5, p[5], p[8], 0, 0, 0])))


def test_parameters_are_clamped_to_bounds():
    m = registry.get("rational-tilted").example_model()
    p = m.params.copy()
    p[0], p[1], p[16], p[17] = -5.0, 0.0, 3.0, -2.0
    m2 = m.with_params(p)
    assert m2.params[0] == MIN_FOCAL and m2.params[1] == MIN_FOCAL
    assert m2.params[16] == 1.5 and m2.params[17] == -1.5
    lo, hi = m.bounds()
    assert lo.shape == hi.shape == (18,)


@pytest.mark.parametrize("name", ["pinhole", "rational", "rational-thinprism", "rational-tilted"])
def test_backprojection_recovers_true_rays(name, rng):
    """Known rays → pixels → back projection: the recovered ray equals the true one, up to the
    monotonic limit (strong tangential, thin-prism and tilt terms included)."""
    m = registry.get(name).example_model()
    p = m.params.copy()
    if m.n_params >= 8:
        p[6:8] = [3e-3, -2.5e-3]                      # strong decentering
    if m.n_params >= 16:
        p[12:16] = [6e-3, -1e-3, -4e-3, 1e-3]
    if m.n_params == 18:
        p[16:18] = [0.09, -0.07]                      # 5° and 4° sensor tilt
    m = m.with_params(p)
    r = np.minimum(0.999 * m.r_max, 2.0) * np.sqrt(rng.uniform(0, 1, 5000))
    phi = rng.uniform(-np.pi, np.pi, 5000)
    d = np.stack([r * np.cos(phi), r * np.sin(phi), np.ones_like(r)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    q = m.project(d * 4.0)
    ok = np.all(np.isfinite(q), -1)
    # the only points refused inside r_max are where the tangential terms fold the map: there the
    # projection's Jacobian (by finite differences, independent of the model's own) has det <= 0
    assert ok.mean() > 0.97
    for P in d[~ok][:20] * 4.0:
        Jn = numeric_jacobian(lambda xy: _proj_nocheck(m, xy), P[:2] / P[2])
        assert np.linalg.det(Jn) <= 0
    L = m.backproject(q[ok])
    assert np.all(np.isfinite(L))
    chord = np.linalg.norm(L[:, :3] - d[ok], axis=-1)           # = angle to first order
    assert chord.max() < 1e-10
    np.testing.assert_array_equal(L[:, 3:], 0.0)


def _proj_nocheck(m, xy):
    """Pixel of normalised point ``xy`` through OpenCV itself (no domain check)."""
    import cv2
    o = m.to_opencv()
    q, _ = cv2.projectPoints(np.array([[xy[0], xy[1], 1.0]]), np.zeros(3), np.zeros(3), o["K"],
                             o["dist"])
    return q[0, 0]


def test_pixels_beyond_the_monotonic_image_are_nan():
    m = registry.get("pinhole")([500.0, 500.0, 639.5, 399.5, -0.35, 0, 0, 0, 0], (1280, 800))
    rd_max = m.r_max * (1 - 0.35 * m.r_max ** 2)
    ang = np.linspace(0, 2 * np.pi, 50)
    ring = lambda rad: np.stack([639.5 + 500 * rad * np.cos(ang), 399.5 + 500 * rad * np.sin(ang)], -1)
    assert np.all(np.isfinite(m.backproject(ring(rd_max * (1 - 1e-7)))))
    assert np.all(np.isnan(m.backproject(ring(rd_max * (1 + 1e-9)))[:, :3]))
    assert np.all(np.isnan(m.backproject([[np.nan, 3.0], [np.inf, 0.0]])))


def test_broadcasting_shapes():
    m = registry.get("rational-thinprism").example_model()
    P = np.random.default_rng(0).normal(size=(4, 5, 3)) * [0.3, 0.3, 0.05] + [0, 0, 1]
    uv = m.project(P)
    assert uv.shape == (4, 5, 2)
    L = m.backproject(uv)
    assert L.shape == (4, 5, 6)
    uv2, JP, Jt = m.project(P, jacobians=True)
    assert JP.shape == (4, 5, 2, 3) and Jt.shape == (4, 5, 2, 16)
    np.testing.assert_array_equal(uv, uv2)


def test_random_strong_lenses_every_valid_point_is_recovered():
    """20 random strongly distorted 14-coefficient lenses (radial up to ±0.8, decentering and
    prism terms of a few 1e-3, tilts of a few degrees): every point the model projects is found
    again by back projection (no NaN, no wrong sheet) up to 3 normalised units off axis."""
    rng = np.random.default_rng(5)
    cls = registry.get("rational-tilted")
    for trial in range(20):
        d = np.zeros(14)
        d[[0, 1, 4]] = rng.normal(0, [0.4, 0.3, 0.1])
        if trial % 2:
            d[5:8] = rng.normal(0, [0.4, 0.2, 0.05])
        d[2:4] = rng.normal(0, 3e-3, 2)
        d[8:12] = rng.normal(0, 2e-3, 4)
        d[12:] = rng.normal(0, 0.05, 2)
        m = cls(np.r_[600, 610, 640, 400, d], (1280, 800))
        # the inverse itself, up to r_max: without the field disc (base.py), which would cut
        # most of this disc off (tests/test_model_domains.py tests the field)
        m.field = lambda: (0.0, 0.0, np.inf)
        r = min(0.999 * m.r_max, 3.0) * np.sqrt(rng.uniform(0, 1, 2000))
        ph = rng.uniform(-np.pi, np.pi, 2000)
        P = np.stack([r * np.cos(ph), r * np.sin(ph), np.ones_like(r)], -1)
        q = m.project(P)
        ok = np.all(np.isfinite(q), -1)
        assert ok.mean() > 0.5
        L = m.backproject(q[ok])
        assert np.all(np.isfinite(L)), f"trial {trial}: valid points not recovered"
        Pn = P[ok] / np.linalg.norm(P[ok], axis=-1, keepdims=True)
        assert np.linalg.norm(L[:, :3] - Pn, axis=-1).max() < 1e-9


def test_jacobians_with_strong_tilt_prism_and_rational_terms(rng):
    """Point and parameter Jacobians vs central differences for a strongly tilted (5°/4°)
    14-coefficient lens, over the whole monotonic disc."""
    d = [-0.05, 0.31, -1.2e-3, 2.2e-3, -0.12, 0.21, 0.42, 0.05, 4.1e-3, -1.1e-3, -3.3e-3, 6e-4,
         0.085, -0.061]
    m = registry.get("rational-tilted")(np.r_[812.4, 790.3, 641.7, 398.2, d], (1280, 800))
    r = min(0.95 * m.r_max, 1.5) * np.sqrt(rng.uniform(0, 1, 40))
    ph = rng.uniform(-np.pi, np.pi, 40)
    z = rng.uniform(0.5, 5, 40)
    P = np.stack([r * np.cos(ph) * z, r * np.sin(ph) * z, z], -1)
    uv, JP, Jt = m.project(P, jacobians=True)
    assert np.all(np.isfinite(uv))
    for k in range(len(P)):
        Jn = numeric_jacobian(lambda X: m.project(X[None])[0], P[k])
        np.testing.assert_allclose(JP[k], Jn, rtol=1e-6, atol=1e-6 * max(1, np.abs(Jn).max()))
        Jtn = numeric_jacobian(lambda th: m.with_params(th).project(P[k][None])[0], m.params)
        np.testing.assert_allclose(Jt[k], Jtn, rtol=1e-6, atol=1e-6 * max(1, np.abs(Jtn).max()))
