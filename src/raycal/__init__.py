"""raycal: camera calibration for any camera.

The public face (CONVENTIONS.md §4)::

    model = raycal.load("camera.json")
    pixels = model.project(points)          # (N, 3) camera frame -> (N, 2), NaN where invalid
    lines = model.backproject(pixels)       # (N, 2) -> (N, 6) Plücker [d, m], |d| = 1
    raycal.save(model, "copy.json")
    model = raycal.from_opencv(K, dist, (w, h), kind="pinhole")

Package layout follows the data flow: ``detect`` (images → observations), ``calibrate``
(observations → models, with ``solver``), ``models`` (the camera-model interface), ``runtime``
(models → rectified images), ``analysis``, ``sim`` (ground truth), ``io`` and ``cli``.
"""
from .errors import InputError
from .io.modelfile import load, save
from .models import CameraModel, CentralModel

__version__ = "0.1.0"


def from_opencv(K, dist, image_size, kind="pinhole", xi=None):
    """Build a raycal model from OpenCV calibration output (``kind``: ``"pinhole"`` — 4/5/8/12/14
    coefficients, ``"fisheye"`` or ``"omnidir"`` with ``xi``)."""
    from .io.opencv import from_opencv as _f
    return _f(K, dist, image_size, kind=kind, xi=xi)


def __getattr__(name):
    if name == "Rectifier":
        from .runtime.rectify import Rectifier
        return Rectifier
    raise AttributeError(name)


__all__ = ["load", "save", "from_opencv", "CameraModel", "CentralModel", "InputError"]
