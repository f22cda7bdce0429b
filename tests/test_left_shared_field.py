"""Issue 11, the field shared by the 13 OpenCV left views (BENCHMARKS.md section left13_shared):
is it a detector bias tied to each corner's perspective? Rendered boards through the OpenCV left
pinhole fit at three of its calibrated poses (strong tilt, rotated in-plane), detected, against
the exact corners (the simulation's truth)."""
from __future__ import annotations

import numpy as np
import pytest

from raycal.detect import detect_image
from raycal.models import registry
from raycal.observations import chessboard_target
from raycal.sim import render

#: the 13-view pinhole fit of the OpenCV left images and three of its poses (left01, left03,
#: left12: rotation vector, translation m), rounded
PARAMS = [534.314, 534.536, 342.292, 238.965, -0.30209, 0.14968, 0.00172, 0.00033, -0.05857]
POSES = [((0.1736, 0.2738, 0.0141), (-0.0752, -0.1115, 0.3973)),
         ((-0.2721, 0.1865, 0.3552), (-0.0399, -0.1024, 0.3163)),
         ((-0.2351, 0.3398, 1.5323), (0.0508, -0.1046, 0.3203))]
#: the smallest smooth field the REML reads on the real 13 views: the shared one, 0.025 px
#: (BENCHMARKS.md section flex11_gls); a detector bias that explained it would have to be of
#: that size, a fifth of it is the bound
BOUND_PX = 0.025 / 5


@pytest.mark.parametrize("blur", [1.0, 2.0])
def test_rendered_perspective_bias_is_far_below_the_shared_field(blur):
    cam = registry.get("pinhole")(PARAMS, (640, 480))
    tg = chessboard_target(9, 6, 0.025)
    for k, (rv, tv) in enumerate(POSES):
        r = render.render_target(cam, tg, rv, tv, supersample=4, blur_sigma=blur, noise_sigma=1.0,
                                 seed=k)
        det = detect_image(r.image, tg)
        assert det is not None and det.n == 54
        truth = dict(zip(np.asarray(r.ids).tolist(), np.asarray(r.pixels)))
        e = np.asarray(det.pixels) - np.array([truth[int(i)] for i in det.ids])
        X = tg.lookup(det.ids)[:, :2] / 0.025
        A = np.c_[np.ones(len(X)), X, X ** 2, X[:, :1] * X[:, 1:]]
        smooth = A @ np.linalg.lstsq(A, e, rcond=None)[0]
        # the view's smooth error beyond its mean offset (the pose takes the offset)
        rms = float(np.sqrt(np.mean((smooth - smooth.mean(0)) ** 2)))
        assert rms < BOUND_PX, f"view {k} blur {blur}: smooth detector error {rms:.4f} px"
        # and the detector is unbiased on the whole at this blur (the simulation's truth):
        # no view's mean offset reaches the bound either
        assert np.linalg.norm(e.mean(0)) < BOUND_PX
