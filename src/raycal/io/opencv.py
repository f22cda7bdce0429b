"""OpenCV interop: build raycal models from OpenCV calibration results and back.

``from_opencv(K, dist, image_size, kind, xi)``:

* ``kind="pinhole"`` (``cv2.calibrateCamera``): the model follows the number of coefficients —
  0 or 4 (``k3 = 0``) or 5 → ``pinhole``; 8 → ``rational``; 12 → ``rational-thinprism``;
  14 → ``rational-tilted``. ``K`` must have zero skew.
* ``kind="fisheye"`` (``cv2.fisheye``): 4 coefficients → ``kannala-brandt``. OpenCV's skew
  ``alpha = K[0,1]/fx`` is not a raycal parameter; a non-zero one is refused.
* ``kind="omnidir"`` (``cv2.omnidir``): 4 coefficients ``k1 k2 p1 p2`` and ``xi`` → ``mei``;
  the skew ``s = K[0,1]`` is kept.

Every model built here has ``to_opencv()`` returning ``{"kind", "K", "dist", "image_size"}`` (and
``"xi"`` for omnidir), so ``raycal.from_opencv(**model.to_opencv())`` reproduces the model.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

_PINHOLE_BY_COUNT = {0: "pinhole", 4: "pinhole", 5: "pinhole", 8: "rational",
                     12: "rational-thinprism", 14: "rational-tilted"}


def _matrix(K):
    try:
        K = np.array(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("from_opencv: K must be a 3x3 numeric camera matrix") from None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InputError(f"from_opencv: K must be a finite 3x3 camera matrix, got shape {K.shape}")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise InputError("from_opencv: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]; "
                         f"got bottom rows {K[1].tolist()}, {K[2].tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"from_opencv: focal lengths must be positive, got fx={K[0, 0]}, "
                         f"fy={K[1, 1]}")
    return K


def _coeffs(dist):
    if dist is None:
        return np.zeros(0)
    try:
        d = np.array(dist, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError("from_opencv: dist must be a numeric vector of coefficients") from None
    if not np.all(np.isfinite(d)):
        raise InputError("from_opencv: dist contains NaN or infinite coefficients")
    return d


def _size(image_size):
    try:
        w, h = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise InputError(f"from_opencv: image_size must be (width, height), got {image_size!r}") \
            from None
    if w <= 0 or h <= 0:
        raise InputError(f"from_opencv: image_size must be positive, got {(w, h)}")
    return w, h


def from_opencv(K, dist, image_size, kind="pinhole", xi=None):
    """Build the raycal model equivalent to an OpenCV calibration; see the module docstring."""
    from ..models import registry

    K = _matrix(K)
    d = _coeffs(dist)
    size = _size(image_size)
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    if kind == "pinhole":
        if d.size not in _PINHOLE_BY_COUNT:
            raise InputError(f"from_opencv: kind='pinhole' takes 4, 5, 8, 12 or 14 distortion "
                             f"coefficients, got {d.size}")
        if s != 0:
            raise InputError(f"from_opencv: OpenCV's pinhole model has no skew, K[0,1]={s}")
        if xi is not None:
            raise InputError("from_opencv: xi is only used with kind='omnidir'")
        if d.size < 5:
            d = np.concatenate([d, np.zeros(5 - d.size)])
        cls = registry.get(_PINHOLE_BY_COUNT[d.size])
        return cls(np.concatenate([[fx, fy, cx, cy], d]), size)
    if kind == "fisheye":
        if d.size != 4:
            raise InputError(f"from_opencv: kind='fisheye' takes 4 coefficients k1..k4, "
                             f"got {d.size}")
        if s != 0:
            raise InputError(f"from_opencv: fisheye skew alpha = K[0,1]/fx = {s / fx:g} is not "
                             "supported by raycal's kannala-brandt; recalibrate with "
                             "cv2.fisheye.CALIB_FIX_SKEW")
        if xi is not None:
            raise InputError("from_opencv: xi is only used with kind='omnidir'")
        return registry.get("kannala-brandt")(np.concatenate([[fx, fy, cx, cy], d]), size)
    if kind == "omnidir":
        if d.size != 4:
            raise InputError(f"from_opencv: kind='omnidir' takes 4 coefficients k1 k2 p1 p2, "
                             f"got {d.size}")
        if xi is None:
            raise InputError("from_opencv: kind='omnidir' needs xi")
        try:
            xi = float(np.asarray(xi, dtype=np.float64).reshape(-1)[0])
        except (TypeError, ValueError, IndexError):
            raise InputError(f"from_opencv: xi must be a number, got {xi!r}") from None
        if not (np.isfinite(xi) and xi >= 0):
            raise InputError(f"from_opencv: xi must be finite and >= 0, got {xi}")
        return registry.get("mei")(np.concatenate([[xi, fx, fy, s, cx, cy], d]), size)
    raise InputError(f"from_opencv: kind must be 'pinhole', 'fisheye' or 'omnidir', got {kind!r}")
