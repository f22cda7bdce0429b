"""``ros``: a sensor_msgs/CameraInfo calibration YAML as camera_calibration_parsers writes it
(``image_width``, ``image_height``, ``camera_name``, ``camera_matrix``, ``distortion_model``,
``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix``).

Distortion models: ``plumb_bob`` = OpenCV ``k1 k2 p1 p2 k3`` (raycal ``pinhole``),
``rational_polynomial`` = OpenCV 8 (``rational``), ``equidistant`` = ``cv2.fisheye`` ``k1..k4``
(``kannala-brandt``), which is how image_geometry interprets them.

The rectified view: ``R`` is the identity (a monocular camera) and ``P = [K' | 0]`` the pinhole
camera of the rectified image, the same size as the raw image. By default ``K'`` is the model's
own ``fx fy cx cy``; ``rect_fov`` (degrees) chooses instead a pinhole view of that horizontal
field of view centred on the image (``f = (w/2) / tan(fov/2)``, ``c = ((w−1)/2, (h−1)/2)``).
Import reads the raw camera (``K``, ``D``); ``R`` and ``P`` describe a rectified view, not the
lens, and are not part of the raycal model.
"""
from __future__ import annotations

import math

import numpy as np

from ...errors import InputError
from .common import field, floats, num, nums, size, yaml_load

NAME = "ros"
_BY_KIND = {"pinhole": "plumb_bob", "rational": "rational_polynomial",
            "kannala-brandt": "equidistant"}
_BY_DIST = {"plumb_bob": ("pinhole", 5), "rational_polynomial": ("pinhole", 8),
            "equidistant": ("fisheye", 4)}
HOLDS = "pinhole (plumb_bob), rational (rational_polynomial), kannala-brandt (equidistant)"
FIT_CANDIDATES = ("rational", "kannala-brandt")


def why_not(model):
    if model.kind not in _BY_KIND:
        return f"CameraInfo has no distortion model for {model.kind}"
    return None


def rectified_matrix(model, rect_fov=None) -> np.ndarray:
    """``K'`` of the rectified pinhole view (see the module docstring)."""
    w, h = model.image_size
    if rect_fov is None:
        K = np.asarray(model.to_opencv()["K"], np.float64)
        return K
    fov = float(rect_fov)
    if not (0 < fov < 180):
        raise InputError(f"--rect-fov {fov}: a pinhole view needs 0 < FOV < 180 degrees")
    f = (w / 2) / math.tan(math.radians(fov) / 2)
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def _mat(name, rows, cols, data):
    return (f"{name}:\n  rows: {rows}\n  cols: {cols}\n  data: {nums(np.ravel(data))}\n")


def dumps(model, *, camera_name="camera", rect_fov=None, **_):
    cv = model.to_opencv()
    K = np.asarray(cv["K"], np.float64)
    D = np.asarray(cv["dist"], np.float64).reshape(-1)
    Kp = rectified_matrix(model, rect_fov)
    P = np.hstack([Kp, np.zeros((3, 1))])
    w, h = model.image_size
    return (f"image_width: {w}\nimage_height: {h}\ncamera_name: {camera_name}\n"
            + _mat("camera_matrix", 3, 3, K)
            + f"distortion_model: {_BY_KIND[model.kind]}\n"
            + _mat("distortion_coefficients", 1, D.size, D)
            + _mat("rectification_matrix", 3, 3, np.eye(3))
            + _mat("projection_matrix", 3, 4, P))


def sniff(text, path):
    return "distortion_model:" in text and "camera_matrix:" in text \
        and not text.lstrip().startswith("%YAML:1.0")


def loads(text, source, **_):
    from ..opencv import from_opencv
    d = yaml_load(text, source)
    w = field(d, "image_width", source)
    h = field(d, "image_height", source)
    wh = size([w, h], source, "image_width/image_height")
    K = floats(field(field(d, "camera_matrix", source), "data", source, "camera_matrix."),
               source, "camera_matrix.data", 9).reshape(3, 3)
    dm = field(d, "distortion_model", source)
    if dm not in _BY_DIST:
        raise InputError(f"{source}: distortion_model {dm!r} is not one raycal reads; "
                         f"known: {', '.join(_BY_DIST)}")
    kind, n = _BY_DIST[dm]
    D = floats(field(field(d, "distortion_coefficients", source), "data", source,
                     "distortion_coefficients."), source, "distortion_coefficients.data")
    if dm == "plumb_bob" and D.size in (4, 5):
        D = np.concatenate([D, np.zeros(5 - D.size)])
    if D.size != n:
        raise InputError(f"{source}: distortion_model {dm} needs {n} coefficients, got {D.size}")
    try:
        return from_opencv(K, D, wh, kind=kind)
    except InputError as e:
        raise InputError(f"{source}: {e}") from None
