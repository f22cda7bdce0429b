"""Ray data sets straight from a simulated camera (000 §4.2.1: surface models built from exact
rays, and "the conic with noisy data points", (4.2.7) L1947).

``ray_data(camera, pixels, sigma_px, seed)`` returns the lines of ``pixels`` back-projected at
positions perturbed by ``x_n ~ N(0, I σ_d²)`` (the thesis perturbs the pixel before generating the
ray, then labels the ray with the unperturbed pixel); ``sigma_px = 0`` gives the exact rays.
``grid(camera, spacing)`` is the thesis's data-point grid of spacing ``d_d`` over the image
(000 §4.1 F1), keeping pixels the camera can back-project.
"""
from __future__ import annotations

import numpy as np


def grid(camera, spacing: float, region=None) -> np.ndarray:
    """Pixel grid of spacing ``spacing`` px inside ``region = (x0, y0, x1, y1)`` (default: the
    whole image, pixel centres ``0 … w−1``), all valid pixels."""
    w, h = camera.image_size
    x0, y0, x1, y1 = region if region is not None else (0.0, 0.0, w - 1.0, h - 1.0)
    xs = np.arange(x0, x1 + 1e-9, spacing)
    ys = np.arange(y0, y1 + 1e-9, spacing)
    X, Y = np.meshgrid(xs, ys)
    q = np.stack([X.ravel(), Y.ravel()], -1)
    return q[camera.valid_pixels(q)]


def ray_data(camera, pixels, sigma_px: float = 0.0, seed: int = 0) -> np.ndarray:
    """Lines ``(N, 6)`` for ``pixels`` with the pixel noise of (4.2.7) (NaN where a perturbed
    pixel leaves the valid region)."""
    q = np.asarray(pixels, dtype=np.float64)
    if sigma_px > 0:
        q = q + np.random.default_rng(seed).normal(0.0, float(sigma_px), q.shape)
    return camera.backproject(q)
