"""``basalt``: a Basalt calibration JSON (cereal layout: ``value0.intrinsics[i] = {camera_type,
intrinsics: {fx, fy, cx, cy, ...}}``, ``value0.resolution[i] = [w, h]``, ``T_imu_cam``).

Camera types and their parameters (basalt-headers): ``pinhole`` ``fx fy cx cy``; ``kb4``
``fx fy cx cy k1 k2 k3 k4`` (the OpenCV fisheye polynomial, raycal ``kannala-brandt``); ``ds``
``fx fy cx cy xi alpha`` (``double-sphere``); ``eucm`` ``fx fy cx cy alpha beta`` (``eucm``);
``ucm`` ``fx fy cx cy alpha``: ``u = fx x / (alpha |X| + (1 − alpha) z) + cx``, which is Mei's
unified model without distortion: ``xi = alpha/(1 − alpha)``, ``f_mei = fx/(1 − alpha)``
(raycal ``mei`` with ``s = 0`` and no distortion). The exported ``T_imu_cam`` is the identity
(raycal's model file holds intrinsics only). Basalt's pixel origin is the centre of the
top-left pixel, as raycal's.
"""
from __future__ import annotations

import json

import numpy as np

from ...errors import InputError
from .common import build, field, floats, size, zero

NAME = "basalt"
HOLDS = ("kannala-brandt (kb4), double-sphere (ds), eucm (eucm), mei with s = 0 and no "
         "distortion (ucm), pinhole without distortion (pinhole)")
FIT_CANDIDATES = ("kannala-brandt", "double-sphere", "eucm")
_NAMES = {"pinhole": ("fx", "fy", "cx", "cy"),
          "kb4": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
          "ds": ("fx", "fy", "cx", "cy", "xi", "alpha"),
          "eucm": ("fx", "fy", "cx", "cy", "alpha", "beta"),
          "ucm": ("fx", "fy", "cx", "cy", "alpha")}
_TYPE = {"kannala-brandt": "kb4", "double-sphere": "ds", "eucm": "eucm", "mei": "ucm",
         "pinhole": "pinhole"}


def why_not(model):
    if model.kind not in _TYPE:
        return f"Basalt has no {model.kind} model"
    if model.kind == "mei" and zero(model, ["s", "k1", "k2", "p1", "p2"]):
        return "Basalt's ucm has no skew and no distortion, and this model has some"
    if model.kind == "pinhole" and zero(model, ["k1", "k2", "p1", "p2", "k3"]):
        return "Basalt's pinhole has no distortion, and this model has some"
    return None


def _intrinsics(model) -> tuple[str, dict]:
    t = _TYPE[model.kind]
    p = model.param_dict()
    if t == "ucm":
        xi = p["xi"]
        return t, {"fx": p["fx"] / (1 + xi), "fy": p["fy"] / (1 + xi), "cx": p["cx"],
                   "cy": p["cy"], "alpha": xi / (1 + xi)}
    return t, {n: p[n] for n in _NAMES[t]}


def dumps(model, **_):
    t, intr = _intrinsics(model)
    for k, v in intr.items():
        if not np.isfinite(v):
            raise InputError(f"cannot export the non-finite parameter {k} = {v}")
    doc = {"value0": {
        "T_imu_cam": [{"px": 0.0, "py": 0.0, "pz": 0.0, "qx": 0.0, "qy": 0.0, "qz": 0.0,
                       "qw": 1.0}],
        "intrinsics": [{"camera_type": t, "intrinsics": intr}],
        "resolution": [list(model.image_size)],
        "vignette": [],
        "calib_accel_bias": [0.0] * 9, "calib_gyro_bias": [0.0] * 12,
        "imu_update_rate": 200.0,
        "accel_noise_std": [0.0] * 3, "gyro_noise_std": [0.0] * 3,
        "accel_bias_std": [0.0] * 3, "gyro_bias_std": [0.0] * 3,
        "cam_time_offset_ns": 0}}
    return json.dumps(doc, indent=4) + "\n"


def sniff(text, path):
    return text.lstrip().startswith("{") and '"camera_type"' in text


def loads(text, source, *, camera=None, **_):
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{source}: not valid JSON ({e})") from None
    v = field(d, "value0", source) if isinstance(d, dict) and "value0" in d else d
    intr = field(v, "intrinsics", source)
    res = field(v, "resolution", source)
    try:
        i = 0 if camera is None else int(camera)
    except ValueError:
        raise InputError(f"{source}: basalt cameras are numbered 0, 1, ...; got {camera!r}") \
            from None
    if not isinstance(intr, list) or not isinstance(res, list) or not (0 <= i < min(len(intr), len(res))):
        raise InputError(f"{source}: no camera {i} in intrinsics/resolution")
    c = intr[i]
    t = field(c, "camera_type", source, f"intrinsics[{i}].")
    if t not in _NAMES:
        raise InputError(f"{source}: camera_type {t!r} is not one raycal reads; known: "
                         f"{', '.join(_NAMES)}")
    q = field(c, "intrinsics", source, f"intrinsics[{i}].")
    vals = {n: floats([field(q, n, source, f"intrinsics[{i}].intrinsics.")], source, n, 1)[0]
            for n in _NAMES[t]}
    wh = size(res[i], source, f"resolution[{i}]")
    if t == "ucm":
        a = vals["alpha"]
        if not (0 <= a < 1):
            raise InputError(f"{source}: ucm alpha = {a} must be in [0, 1) for raycal's mei")
        vals = {"xi": a / (1 - a), "fx": vals["fx"] / (1 - a), "fy": vals["fy"] / (1 - a),
                "cx": vals["cx"], "cy": vals["cy"]}
        return build("mei", vals, wh, source)
    kind = {"pinhole": "pinhole", "kb4": "kannala-brandt", "ds": "double-sphere",
            "eucm": "eucm"}[t]
    return build(kind, vals, wh, source)
