"""Model-specific checks of ``kannala-brandt``: rays beyond 90° (a 190° lens), the θ_max limit,
the optical axis and the negative axis."""
from __future__ import annotations

import numpy as np
import pytest

from raycal.models import registry

from conftest import numeric_jacobian

KB = registry.get("kannala-brandt")


def _dirs(theta, phi):
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


def test_190_degree_lens_round_trip_against_true_rays(rng):
    """A circular 190° fisheye (image circle ≈ 95° off axis inside 1280x1024): rays up to 95°,
    including those behind the image plane, project into the image and back exactly."""
    m = KB([295.2, 295.0, 640.1, 511.7, 0.0181, -0.0052, 0.00087, -6.1e-5], (1280, 1024))
    assert m.theta_max > np.radians(95)
    th = np.radians(95.0) * np.sqrt(rng.uniform(0, 1, 20000))
    phi = rng.uniform(-np.pi, np.pi, 20000)
    d = _dirs(th, phi)
    assert (d[:, 2] < 0).sum() > 500                 # a real share of rays behind 90°
    q = m.project(d * rng.uniform(0.1, 30, (len(d), 1)))
    assert np.all(np.isfinite(q)) and np.all(m.in_image(q))
    L = m.backproject(q)
    assert np.linalg.norm(L[:, :3] - d, axis=-1).max() < 1e-12
    # the 95° circle: radius fx·θ_d(95°) in every direction
    edge = m.project(_dirs(np.full(8, np.radians(95)), np.linspace(0, 2 * np.pi, 8)))
    rad = np.hypot((edge[:, 0] - 640.1) / 295.2, (edge[:, 1] - 511.7) / 295.0)
    t = np.radians(95)
    np.testing.assert_allclose(rad, t * (1 + 0.0181 * t**2 - 0.0052 * t**4 + 0.00087 * t**6
                                         - 6.1e-5 * t**8), rtol=1e-14)


def test_theta_max_is_where_theta_d_stops_increasing():
    m = KB([300, 300, 640, 512, -0.05, 0.0, 0.0, 0.0], (1280, 1024))
    # θ(1 − 0.05 θ²) peaks at θ² = 1/0.15
    assert m.theta_max == pytest.approx(np.sqrt(1 / 0.15), rel=1e-12)
    tm = m.theta_max
    q = m.project(_dirs(np.array([tm * (1 - 1e-6), tm * (1 + 1e-6)]), np.zeros(2)))
    assert np.all(np.isfinite(q[0])) and np.all(np.isnan(q[1]))
    # pixels beyond θ_d(θ_max) have no ray
    tdm = tm * (1 - 0.05 * tm * tm)
    px = np.array([[640 + 300 * tdm * (1 - 1e-7), 512], [640 + 300 * tdm * (1 + 1e-7), 512]])
    L = m.backproject(px)
    assert np.all(np.isfinite(L[0])) and np.all(np.isnan(L[1]))
    # a monotonic polynomial is valid all the way to π; the negative axis itself is not
    m0 = KB([300, 300, 640, 512, 0.0, 0.0, 0.0, 0.0], (1280, 1024))
    assert m0.theta_max == np.pi
    q = m0.project([[0.0, 0.0, -1.0], [1e-3, 0.0, -1.0], [0.0, 0.0, 0.0]])
    assert np.all(np.isnan(q[0])) and np.all(np.isfinite(q[1])) and np.all(np.isnan(q[2]))
    # just off the negative axis: θ_d ≈ π, far from the centre, in the ray's own azimuth
    q = m0.project([[3e-12, 4e-12, -1.0]])[0]
    np.testing.assert_allclose((q - [640, 512]) / 300, np.pi * np.array([0.6, 0.8]), rtol=1e-9)


def test_cache_follows_parameters():
    m = KB([300, 300, 640, 512, -0.05, 0.0, 0.0, 0.0], (1280, 1024))
    t0 = m.theta_max
    m2 = m.with_params([300, 300, 640, 512, -0.1, 0.0, 0.0, 0.0])
    assert m2.theta_max == pytest.approx(np.sqrt(1 / 0.3)) and m.theta_max == t0


def test_optical_axis_projection_and_jacobians():
    m = KB.example_model()
    fx, fy, cx, cy = m.params[:4]
    P = np.array([[0.0, 0.0, 2.0], [1e-13, -2e-13, 1.0]])
    uv, JP, Jt = m.project(P, jacobians=True)
    np.testing.assert_allclose(uv[0], [cx, cy], atol=1e-12)
    for k in range(2):
        Jn = numeric_jacobian(lambda X: m.project(X[None])[0], P[k], eps=1e-5)
        np.testing.assert_allclose(JP[k], Jn, rtol=1e-6, atol=1e-6)
        Jtn = numeric_jacobian(lambda th: m.with_params(th).project(P[k][None])[0], m.params)
        np.testing.assert_allclose(Jt[k], Jtn, rtol=1e-6, atol=1e-6)
    L = m.backproject([[cx, cy]])
    np.testing.assert_array_equal(L[0], [0, 0, 1, 0, 0, 0])


def test_focal_lengths_clamped_positive():
    m = KB.example_model()
    p = m.params.copy()
    p[0] = -1.0
    assert m.with_params(p).params[0] > 0


def test_jacobians_beyond_90_degrees(rng):
    m = KB([295.2, 295.0, 640.1, 511.7, 0.0181, -0.0052, 0.00087, -6.1e-5], (1280, 1024))
    th = rng.uniform(np.radians(85), np.radians(120), 30)
    ph = rng.uniform(-np.pi, np.pi, 30)
    P = _dirs(th, ph) * rng.uniform(0.5, 5, (30, 1))
    uv, JP, Jt = m.project(P, jacobians=True)
    assert np.all(np.isfinite(uv))
    for k in range(len(P)):
        Jn = numeric_jacobian(lambda X: m.project(X[None])[0], P[k])
        np.testing.assert_allclose(JP[k], Jn, rtol=1e-6, atol=1e-6 * max(1, np.abs(Jn).max()))
        Jtn = numeric_jacobian(lambda p: m.with_params(p).project(P[k][None])[0], m.params)
        np.testing.assert_allclose(Jt[k], Jtn, rtol=1e-6, atol=1e-6 * max(1, np.abs(Jtn).max()))
