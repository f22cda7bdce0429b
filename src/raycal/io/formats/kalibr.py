"""``kalibr``: a Kalibr camchain YAML (``cam0: {camera_model, intrinsics, distortion_model,
distortion_coeffs, resolution}``), with Kalibr's parameter orders:

* ``pinhole`` ``[fu fv pu pv]``; ``omni`` ``[xi fu fv pu pv]`` (Mei's unified model);
  ``ds`` ``[xi alpha fu fv pu pv]`` (double sphere); ``eucm`` ``[alpha beta fu fv pu pv]``;
* ``radtan`` ``[k1 k2 r1 r2]`` (OpenCV ``k1 k2 p1 p2``, no ``k3``); ``equidistant``
  ``[k1 k2 k3 k4]`` (OpenCV fisheye); ``fov`` ``[w]``; ``none`` ``[]``.

raycal models held: ``pinhole`` with ``k3 = 0`` (pinhole-radtan), ``kannala-brandt``
(pinhole-equidistant), ``mei`` without skew (omni-radtan), ``double-sphere`` (ds-none),
``eucm`` (eucm-none). ``fov`` has no raycal model, so a camchain using it is refused on import.
Kalibr's pixel origin is the centre of the top-left pixel, as raycal's.
"""
from __future__ import annotations

from ...errors import InputError
from .common import build, field, floats, nums, size, yaml_load, zero

NAME = "kalibr"
HOLDS = ("pinhole with k3 = 0 (pinhole-radtan), kannala-brandt (pinhole-equidistant), "
         "mei with s = 0 (omni-radtan), double-sphere (ds-none), eucm (eucm-none)")
FIT_CANDIDATES = ("kannala-brandt", "double-sphere", "eucm")

_INTR = {"pinhole": ("fx", "fy", "cx", "cy"), "omni": ("xi", "fx", "fy", "cx", "cy"),
         "ds": ("xi", "alpha", "fx", "fy", "cx", "cy"),
         "eucm": ("alpha", "beta", "fx", "fy", "cx", "cy")}
_DIST = {"radtan": ("k1", "k2", "p1", "p2"), "equidistant": ("k1", "k2", "k3", "k4"),
         "none": ()}


def _pair(model):
    """``(camera_model, distortion_model)`` of a held model."""
    return {"pinhole": ("pinhole", "radtan"), "kannala-brandt": ("pinhole", "equidistant"),
            "mei": ("omni", "radtan"), "double-sphere": ("ds", "none"),
            "eucm": ("eucm", "none")}.get(model.kind)


def why_not(model):
    if _pair(model) is None:
        return f"Kalibr has no {model.kind} model"
    if model.kind == "pinhole" and zero(model, ["k3"]):
        return "Kalibr's radtan has no k3, and this model's k3 is not 0"
    if model.kind == "mei" and zero(model, ["s"]):
        return "Kalibr's omni model has no skew, and this model's s is not 0"
    return None


def dumps(model, *, camera="cam0", rostopic="/cam0/image_raw", **_):
    cm, dm = _pair(model)
    p = model.param_dict()
    w, h = model.image_size
    return (f"{camera}:\n  camera_model: {cm}\n"
            f"  intrinsics: {nums([p[n] for n in _INTR[cm]])}\n"
            f"  distortion_model: {dm}\n"
            f"  distortion_coeffs: {nums([p[n] for n in _DIST[dm]])}\n"
            f"  resolution: [{w}, {h}]\n  rostopic: {rostopic}\n")


def sniff(text, path):
    return "camera_model:" in text and "intrinsics:" in text and "distortion_coeffs:" in text


def loads(text, source, *, camera=None, **_):
    d = yaml_load(text, source)
    cams = [k for k, v in d.items() if isinstance(v, dict) and "camera_model" in v]
    if not cams:
        raise InputError(f"{source}: no camera (cam0, cam1, ... with camera_model) in the camchain")
    if camera is None:
        camera = "cam0" if "cam0" in cams else cams[0]
    if camera not in cams:
        raise InputError(f"{source}: no camera {camera!r}; the camchain holds {', '.join(cams)}")
    c = d[camera]
    cm = field(c, "camera_model", source, camera + ".")
    dm = field(c, "distortion_model", source, camera + ".")
    if cm not in _INTR:
        raise InputError(f"{source}: {camera}.camera_model {cm!r} unknown; Kalibr's are "
                         f"{', '.join(_INTR)}")
    if dm == "fov":
        raise InputError(f"{source}: {camera} uses Kalibr's fov distortion, which raycal has no "
                         "model for; recalibrate with raycal or export from Kalibr with "
                         "radtan/equidistant")
    if dm not in _DIST:
        raise InputError(f"{source}: {camera}.distortion_model {dm!r} unknown; Kalibr's are "
                         "radtan, equidistant, fov, none")
    vi = floats(field(c, "intrinsics", source, camera + "."), source, camera + ".intrinsics",
                len(_INTR[cm]))
    vd = floats(field(c, "distortion_coeffs", source, camera + "."), source,
                camera + ".distortion_coeffs", len(_DIST[dm]))
    wh = size(field(c, "resolution", source, camera + "."), source, camera + ".resolution")
    values = dict(zip(_INTR[cm], vi)) | dict(zip(_DIST[dm], vd))
    kind = {("pinhole", "radtan"): "pinhole", ("pinhole", "none"): "pinhole",
            ("pinhole", "equidistant"): "kannala-brandt", ("omni", "radtan"): "mei",
            ("omni", "none"): "mei", ("ds", "none"): "double-sphere",
            ("eucm", "none"): "eucm"}.get((cm, dm))
    if kind is None:
        raise InputError(f"{source}: {camera} is {cm}-{dm}, a combination raycal has no model "
                         "for (it reads pinhole-radtan/equidistant/none, omni-radtan/none, "
                         "ds-none, eucm-none)")
    return build(kind, values, wh, source)
