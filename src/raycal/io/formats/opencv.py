"""``opencv``: cv::FileStorage YAML (or XML, by the file extension) as OpenCV's calibration
samples write it — ``image_width``, ``image_height``, ``camera_matrix``,
``distortion_coefficients`` — plus ``fisheye_model: 1`` for ``cv2.fisheye`` (as the
camera_calibration tutorial writes it) and ``xi`` for ``cv2.omnidir`` (as the omnidir sample).

The coefficient vectors are exactly :func:`raycal.from_opencv` / ``model.to_opencv()``:
pinhole 5 (``pinhole``), 8 (``rational``), 12 (``rational-thinprism``), 14 (``rational-tilted``),
fisheye 4 (``kannala-brandt``), omnidir ``k1 k2 p1 p2`` with ``xi`` and skew ``K[0,1]`` (``mei``).
Reading cv::FileStorage is done by OpenCV itself (``cv2.FileStorage``).
"""
from __future__ import annotations

import numpy as np

from ...errors import InputError

NAME = "opencv"
KINDS = ("pinhole", "rational", "rational-thinprism", "rational-tilted", "kannala-brandt", "mei")
HOLDS = ", ".join(KINDS)
FIT_CANDIDATES = ("rational", "kannala-brandt", "mei")


def why_not(model):
    if model.kind not in KINDS:
        return f"OpenCV has no {model.kind} model"
    return None


def dumps(model, *, xml=False, **_):
    import cv2
    cv = model.to_opencv()
    fs = cv2.FileStorage(".xml" if xml else ".yml",
                         cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    w, h = model.image_size
    fs.write("image_width", int(w))
    fs.write("image_height", int(h))
    if cv["kind"] == "fisheye":
        fs.write("fisheye_model", 1)
    fs.write("camera_matrix", np.asarray(cv["K"], np.float64))
    fs.write("distortion_coefficients", np.asarray(cv["dist"], np.float64).reshape(1, -1))
    if cv["kind"] == "omnidir":
        fs.write("xi", np.array([[cv["xi"]]], np.float64))
    fs.write("raycal_model", model.kind)
    return fs.releaseAndGetString()


def sniff(text, path):
    return text.lstrip().startswith(("%YAML:1.0", "<?xml")) and "camera_matrix" in text


def _open(text, source):
    import cv2
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except cv2.error:
        fs = None
    if fs is None or not fs.isOpened():
        raise InputError(f"{source}: not an OpenCV FileStorage YAML/XML file")
    return fs


def loads(text, source, **_):
    from ..opencv import from_opencv
    fs = _open(text, source)

    def node(name, required=True):
        n = fs.getNode(name)
        if n.empty() or n.isNone():
            if required:
                raise InputError(f"{source}: missing field {name!r}")
            return None
        return n

    w, h = node("image_width").real(), node("image_height").real()
    K = node("camera_matrix").mat()
    D = node("distortion_coefficients").mat()
    if K is None or D is None:
        raise InputError(f"{source}: camera_matrix and distortion_coefficients must be "
                         "!!opencv-matrix entries")
    xi = node("xi", False)
    fish = node("fisheye_model", False)
    if xi is not None:
        x = xi.mat() if xi.isMap() else None
        kind, xi = "omnidir", (float(x.reshape(-1)[0]) if x is not None else xi.real())
    elif fish is not None and fish.real() != 0:
        kind, xi = "fisheye", None
    else:
        kind, xi = "pinhole", None
    try:
        return from_opencv(K, D.reshape(-1), (w, h), kind=kind, xi=xi)
    except InputError as e:
        raise InputError(f"{source}: {e}") from None
