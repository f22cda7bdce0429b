"""The theses' simulated cameras as named presets (CONVENTIONS.md §3), each with its source.

``camera(name)`` returns the true camera (a :class:`~raycal.models.base.CameraModel`, ray-traced
ones included); ``simulate(name, ...)`` adds board poses, observations and optionally images;
``names()`` lists the presets. Lengths in metres, pixels in the CONVENTIONS frame (the theses'
principal points are used as given, e.g. ``p = (512, 384)``).

=============================  =============================================================
preset                         reproduces
=============================  =============================================================
thesis-pinhole                 000 Table 4.2.1: 1024×768, f = 6 mm, s = 5 µm (α = 1200 px),
                               p = (512, 384), no distortion
thesis-hypercatadioptric       000 §4.2.1.2: that pinhole + hyperboloid a = 12.5 mm,
                               √(a²+b²) = 20 mm, camera 10 mm beyond the outer focus
                               (non-central); frame = the pinhole's, caustic centre
                               (0, 0, 51.27) mm (thesis: 51.28)
thesis-conic                   000 §4.2.1.3: that pinhole + cone, tip 150 mm along the axis,
                               opening angle α = 120°; the tip maps to x = 512
thesis-conic-realistic         000 §4.2.1.4: as thesis-conic, occluded within 40 px of the
                               centre and invalid beyond 380 px (NaN there)
thesis-fisheye190              000 §5.1.3.1: central equidistant fisheye, 190° across the
                               1024 px width, 1024×768; boards (40 mm squares) on three
                               hemispheres, mean distance ≈ 0.71 m
thesis-conic-catadioptric      000 §5.1.3.2: pinhole 1024×768, f = 2 mm (5 µm pixels assumed:
                               400 px), aligned cone α = 120°, optical centre 200 mm from the
                               tip; boards on rings, mean distance ≈ 0.97 m
thesis-mpc                     001 Table 6.1: perspective MPC, 1280×720, 3.75 µm, 5.2 mm
                               (1387 px), HFOV ≈ 45°
thesis-nrc                     001 Table 6.2: fisheye NRC, 1280×960, HFOV ≈ 192°, VFOV ≈ 144°
thesis-mpc-blobs               001 §7.3: thesis-mpc plus a pair of cone-like y-blobs
                               (≈350 px, ≈8 px, cubic in the radial distance)
panomorph                      000 §3.2.1.1 / §6.2: a panomorph-like lens, 182° FOV, elliptical
                               image, not rotationally symmetric, 2592×1944
=============================  =============================================================
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, NotBuiltError
from .mirrors import hyperbolic, mirror_camera

PINHOLE_000 = {"kind": "pinhole", "fx": 1200.0, "fy": 1200.0, "cx": 512.0, "cy": 384.0}


def _model(name, params, size, config=None):
    from ..models import registry
    cls = registry.get(name)
    return cls(params, size, config=config)


def _thesis_pinhole():
    return _model("pinhole", [1200.0, 1200.0, 512.0, 384.0, 0, 0, 0, 0, 0], (1024, 768))


def _thesis_hyper():
    a = 0.0125
    b = float(np.sqrt(0.020 ** 2 - a ** 2))
    return hyperbolic(a, b, PINHOLE_000, (1024, 768), camera_offset=0.010)


def _thesis_conic():
    return mirror_camera({"type": "cone", "half_angle": 60.0}, PINHOLE_000, (1024, 768), 0.150)


def _thesis_conic_realistic():
    return mirror_camera({"type": "cone", "half_angle": 60.0}, PINHOLE_000, (1024, 768), 0.150,
                         mask={"centre": [512.0, 384.0], "inner_radius": 40.0, "outer_radius": 380.0})


def _thesis_conic_cata():
    cam = {"kind": "pinhole", "fx": 400.0, "fy": 400.0, "cx": 512.0, "cy": 384.0}
    return mirror_camera({"type": "cone", "half_angle": 60.0}, cam, (1024, 768), 0.200)


CAMERAS = {
    "thesis-pinhole": _thesis_pinhole,
    "thesis-hypercatadioptric": _thesis_hyper,
    "thesis-conic": _thesis_conic,
    "thesis-conic-realistic": _thesis_conic_realistic,
    "thesis-conic-catadioptric": _thesis_conic_cata,
}

ALL = ("thesis-pinhole", "thesis-hypercatadioptric", "thesis-conic", "thesis-conic-realistic",
       "thesis-fisheye190", "thesis-conic-catadioptric", "thesis-mpc", "thesis-nrc",
       "thesis-mpc-blobs", "panomorph")


def names() -> list[str]:
    """All preset names of CONVENTIONS.md §3."""
    return list(ALL)


def camera(name: str):
    """The true camera of preset ``name``."""
    if name not in ALL:
        raise InputError(f"unknown preset {name!r}; presets: {', '.join(ALL)}")
    if name not in CAMERAS:
        raise NotBuiltError(f"preset {name!r} is not built yet")
    return CAMERAS[name]()
