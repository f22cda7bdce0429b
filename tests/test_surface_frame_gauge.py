"""The linearised Kabsch alignment behind the central surface's covariance in its start's frame
(:mod:`raycal.calibrate.surface.frame_gauge`): its operator against finite differences of the
rotation the pipeline actually applies (a Kabsch fit of the unit ray directions)."""
from __future__ import annotations

import numpy as np

from raycal.analysis.compare import frame_alignment
from raycal.calibrate.surface.frame_gauge import kabsch_operator, rotation_generators
from raycal.geometry import so3
from raycal.models.surface import SurfaceModel
from raycal.sim import presets


def _surface():
    cam = presets.camera("thesis-fisheye190")
    s = SurfaceModel.from_model(cam, control=(8, 10), spacing=20.0)
    rng = np.random.default_rng(1)
    w, h = cam.image_size
    q = rng.uniform([0.2 * w, 0.2 * h], [0.8 * w, 0.8 * h], (600, 2))
    return s, q, rng


def test_kabsch_operator_matches_finite_differences():
    """``ω = P δθ`` against the Kabsch rotation (``raycal.analysis.compare.frame_alignment``)
    that moves the perturbed surface's rays onto the unperturbed ones (``−P δθ``), for a random
    control perturbation of 1e-6 (central differences: the linearisation error is ≈ 1e-12,
    the bound 1e-4 relative); and ``P G = I`` (a rotation of every control point is seen as
    that rotation)."""
    s, q, rng = _surface()
    P = kabsch_operator(s, q)
    G = rotation_generators(s.ctrl)
    assert np.allclose(P @ G, np.eye(3), atol=1e-9)
    c0 = np.asarray(s.ctrl, float).reshape(-1)
    dth = rng.normal(size=c0.shape) * 1e-6
    L0 = s.backproject(q)
    w = []
    for sg in (1, -1):
        R, _ = frame_alignment(L0, s.with_params(c0 + sg * dth).backproject(q))
        w.append(so3.log(R))
    fd = (w[0] - w[1]) / 2
    assert np.allclose(fd, -P @ dth, rtol=1e-4, atol=1e-4 * np.abs(fd).max()), (fd, -P @ dth)
