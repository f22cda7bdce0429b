"""Synthetic calibration data: board corners projected through a known model with noise.

Used by the tests, the Monte Carlo benchmark and ``raycal demo`` (when images are not rendered).
Board poses: the board centre lies along the back-projected ray of a random pixel (uniform over
the image, so wide-angle cameras get boards beyond 90° off axis), at a random distance, facing
the camera with a random tilt of up to ``max_tilt_deg`` about a random in-plane axis.
"""
from __future__ import annotations

import numpy as np

from ..geometry import so3
from ..observations import Observations, View, chessboard_target


def _frame_facing(d, tilt, az):
    """Rotation whose third column (board normal) is −d tilted by ``tilt`` about an axis ⟂ d."""
    z = d / np.linalg.norm(d)
    a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    axis = np.cos(az) * x + np.sin(az) * y
    n = so3.exp(axis * tilt) @ z          # board normal pointing away from the camera
    b1 = np.cross(n, y)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(n, b1)
    return np.stack([b1, b2, n], 1)


def simulate_views(model, *, n_views=12, cols=9, rows=6, spacing=0.03, distance=(0.4, 1.0),
                   max_tilt_deg=45.0, sigma_px=0.1, seed=0, min_points=12, give_sigma=False,
                   margin_px=2.0, max_tries=2000):
    """``(Observations, true poses (V, 6))`` with Gaussian pixel noise of ``sigma_px`` per
    coordinate; points outside the image (or not projectable) are dropped."""
    rng = np.random.default_rng(seed)
    tgt = chessboard_target(cols, rows, spacing)
    centre = tgt.points.mean(axis=0)
    w, h = model.image_size
    views, poses = [], []
    tries = 0
    while len(views) < n_views and tries < max_tries:
        tries += 1
        q = rng.uniform([0, 0], [w - 1, h - 1])
        L = model.backproject(q[None])[0]
        if not np.all(np.isfinite(L)):
            continue
        dist = rng.uniform(*distance)
        C = L[3:6] * 0 + dist * L[:3] + np.cross(L[:3], L[3:6])   # a point on the ray
        R = _frame_facing(L[:3], np.radians(rng.uniform(0, max_tilt_deg)), rng.uniform(0, 2 * np.pi))
        R = R @ so3.exp(np.array([0, 0, rng.uniform(0, 2 * np.pi)]))
        t = C - R @ centre
        Y = tgt.points @ R.T + t
        uv = model.project(Y)
        ok = np.all(np.isfinite(uv), axis=1) & model.in_image(uv, margin=-margin_px)
        if ok.sum() < min_points:
            continue
        noisy = uv[ok] + rng.normal(0, sigma_px, (int(ok.sum()), 2))
        cov = (np.full((int(ok.sum()), 2, 2), 0.0) + np.eye(2) * sigma_px ** 2) if give_sigma else None
        views.append(View(f"sim{len(views):03d}", "board", tgt.ids[ok], noisy, cov))
        poses.append(np.concatenate([so3.log(R), t]))
    obs = Observations(model.image_size, {"board": tgt}, views, "m", f"raycal synthetic ({model.kind})")
    return obs, np.array(poses)
