"""The perspective (Zhang) start: exact on noise-free views of a distortion-free pinhole whose
principal point is the image centre (the assumption of OpenCV's initIntrinsicParams2D), and
close when the principal point is off centre (the joint refinement then moves it)."""
from __future__ import annotations

import numpy as np

from raycal.calibrate import _view_data
from raycal.calibrate.synthetic import simulate_views
from raycal.calibrate.zhang import perspective_start, zhang_init
from raycal.geometry import so3
from raycal.models import registry


def _pinhole(fx, fy, cx, cy, size=(1280, 960)):
    return registry.get("pinhole")(np.array([fx, fy, cx, cy, 0, 0, 0, 0, 0.0]), size)


def test_exact_at_image_centre():
    m = _pinhole(900.0, 880.0, 639.5, 479.5)
    obs, poses = simulate_views(m, n_views=6, sigma_px=0.0, seed=3)
    views = [(X, q) for X, q, _ in _view_data(obs)]
    K, P = zhang_init(views, obs.image_size)
    # noise-free data, exact model: the closed form is exact up to round-off (truth of the simulation)
    np.testing.assert_allclose([K[0, 0], K[1, 1]], [900.0, 880.0], rtol=1e-7)
    for p, t in zip(P, poses):
        np.testing.assert_allclose(so3.exp(p[:3]), so3.exp(t[:3]), atol=1e-7)
        np.testing.assert_allclose(p[3:], t[3:], atol=1e-7 * np.linalg.norm(t[3:]))


def test_brown_model_contains_the_start_fisheye_model_does_not():
    m = _pinhole(900.0, 880.0, 650.0, 470.0)
    obs, _ = simulate_views(m, n_views=6, sigma_px=0.1, seed=4)
    views = [(X, q) for X, q, _ in _view_data(obs)]
    ps = perspective_start(registry.get("rational"), views, obs.image_size)
    assert ps is not None and ps[2] <= 1e-6          # the pinhole is a rational model exactly
    f = np.sqrt(ps[0].params[0] * ps[0].params[1])
    assert abs(f / np.sqrt(900.0 * 880.0) - 1) < 0.05  # off-centre principal point: a start only
    # kannala-brandt (θ polynomial) only approximates a pinhole: its generic start is the one used
    assert perspective_start(registry.get("kannala-brandt"), views, obs.image_size) is None
