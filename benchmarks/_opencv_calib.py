"""OpenCV's calibrators on raycal observations (the references of the calibration benchmarks).

Each function returns ``(raycal model, train RMS per point, seconds)`` or raises with OpenCV's
message. Models are converted with :func:`raycal.from_opencv`, so held-out evaluation uses the
same protocol for OpenCV and raycal (intrinsics fixed, robust per-view pose, same RMS).
"""
from __future__ import annotations

import time

import cv2
import numpy as np

import raycal


def _lists(obs):
    X = [obs.object_points(v).astype(np.float64) for v in obs.views]
    q = [v.pixels.astype(np.float64) for v in obs.views]
    return X, q


def _guess_K(obs, f=None):
    w, h = obs.image_size
    f = f or 0.5 * w
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def _rms_from_per_view(rms, Xs):
    return float(rms)


def calibrate_camera(obs, flags=0, n_coef=5, K0=None):
    X, q = _lists(obs)
    planar = all(np.ptp(x[:, 2]) == 0 for x in X)
    K = _guess_K(obs) if K0 is None else K0.copy()
    fl = flags
    if not planar:
        fl |= cv2.CALIB_USE_INTRINSIC_GUESS
    t = time.perf_counter()
    rms, K, dist, rv, tv = cv2.calibrateCamera([x.astype(np.float32) for x in X],
                                               [p.astype(np.float32) for p in q], obs.image_size, K,
                                               None, flags=fl,
                                               criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12))
    dt = time.perf_counter() - t
    d = dist.ravel()[:n_coef]
    # OpenCV's rms is per coordinate·√... : sqrt(Σ|e|² / N) per point
    return raycal.from_opencv(K, d, obs.image_size, kind="pinhole"), float(rms), dt


def fisheye_calibrate(obs):
    X, q = _lists(obs)
    K = _guess_K(obs)
    D = np.zeros(4)
    t = time.perf_counter()
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    rms, K, D, rv, tv = cv2.fisheye.calibrate([x.reshape(-1, 1, 3) for x in X], [p.reshape(-1, 1, 2) for p in q],
                                              obs.image_size, K, D, flags=flags,
                                              criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12))
    dt = time.perf_counter() - t
    return raycal.from_opencv(K, D.ravel(), obs.image_size, kind="fisheye"), float(rms), dt


def omnidir_calibrate(obs):
    X, q = _lists(obs)
    K = np.zeros((3, 3))
    D = np.zeros((1, 4))
    xi = np.zeros((1, 1))
    t = time.perf_counter()
    rms, K, xi, D, rv, tv, idx = cv2.omnidir.calibrate(
        [x.reshape(1, -1, 3) for x in X], [p.reshape(1, -1, 2) for p in q], obs.image_size, K, xi, D,
        cv2.omnidir.CALIB_FIX_SKEW, (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-8))
    dt = time.perf_counter() - t
    return (raycal.from_opencv(K, D.ravel(), obs.image_size, kind="omnidir", xi=float(np.ravel(xi)[0])),
            float(rms), dt)


OPENCV = {
    "cv2.calibrateCamera (5)": lambda o: calibrate_camera(o, 0, 5),
    "cv2.calibrateCamera (rational 8)": lambda o: calibrate_camera(o, cv2.CALIB_RATIONAL_MODEL, 8),
    "cv2.fisheye.calibrate": fisheye_calibrate,
    "cv2.omnidir.calibrate": omnidir_calibrate,
}
