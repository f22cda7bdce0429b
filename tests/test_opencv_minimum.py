"""Same model, same corners: raycal's plain least squares reaches at least the minimum OpenCV's
``cv2.calibrateCamera`` reaches (issue 11), on the OCamCalib ``urban_subpixel`` corners.

The reference is measured in this run: ``cv2.calibrateCamera`` with the model's flags (OpenCV's
own start for planar targets: principal point at the image centre, focal from the homographies,
no distortion; as ``benchmarks/_opencv_calib.py``), then OpenCV's intrinsics and poses are
re-evaluated with raycal's projection of the same model (which is ``cv2.projectPoints`` inside
the model's valid domain) on the float64 corners.

*OpenCV converges* here means: its RMS is finite and its solution is a camera of that model at
every corner — each corner lies inside the model's valid domain (in front of the camera, inside
the monotonic part of the radial distortion, no fold of the tangential/prism terms), so raycal's
RMS at OpenCV's solution is OpenCV's own. On the wide-angle sets (Fisheye2 a fisheye,
KaidanOmni and MiniOmni omnidirectional) OpenCV's perspective fits instead put 3–43 corners
beyond the turning point of the radial distortion or onto a fold of the tangential terms (a
pixel with two rays; Fisheye2 rational is the exception); that is not a minimum of
the model raycal fits, so there only the weaker claim is checked: raycal fits every corner
(none unprojectable, no failure).
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from raycal import observations
from raycal.calibrate import calibrate
from raycal.geometry import so3
from raycal.models import registry

SETS = ("Fisheye2", "KaidanOmni", "MiniOmni", "Ladybug")
FLAGS = {"pinhole": (0, 5),
         "rational": (cv2.CALIB_RATIONAL_MODEL, 8),
         "rational-thinprism": (cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL, 12)}
#: the issue's criterion: raycal's RMS ≤ OpenCV's + 1e-4 px
TOL_PX = 1e-4


def _opencv(obs, model):
    """OpenCV's fit: ``(reported RMS, raycal RMS at its solution or NaN if a corner is outside
    the model's domain there)``."""
    X = [obs.object_points(v) for v in obs.views]
    q = [np.asarray(v.pixels, float) for v in obs.views]
    w, h = obs.image_size
    K = np.array([[0.5 * w, 0, (w - 1) / 2], [0, 0.5 * w, (h - 1) / 2], [0, 0, 1.0]])
    flags, n = FLAGS[model]
    rms, K, d, rv, tv = cv2.calibrateCamera(
        [x.astype(np.float32) for x in X], [p.astype(np.float32) for p in q], (w, h), K, None,
        flags=flags, criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12))
    m = registry.get(model)(np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], d.ravel()[:n]], (w, h))
    e = np.concatenate([m.project(x @ so3.exp(r.ravel()).T + t.ravel()) - p
                        for x, p, r, t in zip(X, q, rv, tv)])
    inside = np.all(np.isfinite(e))
    return float(rms), float(np.sqrt(np.mean(np.sum(e ** 2, 1)))) if inside else float("nan")


@pytest.mark.parametrize("model", list(FLAGS))
def test_least_squares_reaches_opencv_minimum(real_data, model):
    compared = []
    for cam in SETS:
        obs = observations.load(real_data / "ocamcalib" / cam / "urban_subpixel.obs.json")
        rms_cv, rms_cv_here = _opencv(obs, model)
        res = calibrate(obs, model, loss="linear", reject=False, force=True)   # compare minima, broken or not
        # every corner is fitted (before the fix: KaidanOmni rational failed, MiniOmni rational
        # left 354 corners unprojectable, KaidanOmni rational-thinprism ended at 546 px)
        assert res.n_outliers == 0 and np.isfinite(res.rms_px), (cam, res.n_outliers, res.rms_px)
        if np.isfinite(rms_cv) and np.isfinite(rms_cv_here):     # OpenCV converges (docstring)
            # the same model: raycal's projection at OpenCV's solution gives OpenCV's RMS
            # (float32 corners in OpenCV: agreement to 1e-5 px)
            assert abs(rms_cv_here - rms_cv) < 1e-5, (cam, rms_cv, rms_cv_here)
            assert res.rms_px <= rms_cv_here + TOL_PX, (cam, res.rms_px, rms_cv_here)
            compared.append(cam)
    # Ladybug is a perspective camera: OpenCV's fit is valid there for every model, so each
    # model is compared on at least one set
    assert "Ladybug" in compared, compared
