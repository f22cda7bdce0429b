"""``colmap``: a COLMAP ``cameras.txt`` (``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``, ``#``
comments), with COLMAP's parameter orders:

* ``OPENCV`` ``fx fy cx cy k1 k2 p1 p2``; ``FULL_OPENCV`` ``fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6``;
* ``OPENCV_FISHEYE`` ``fx fy cx cy k1 k2 k3 k4``;
  ``THIN_PRISM_FISHEYE`` ``fx fy cx cy k1 k2 p1 p2 k3 k4 sx1 sy1``;
  ``RAD_TAN_THIN_PRISM_FISHEYE`` ``fx fy cx cy k0 k1 k2 k3 k4 k5 p0 p1 s0 s1 s2 s3``
  (both on the equidistant angle, so with zero tangential/prism terms and ``k4 = k5 = 0`` they
  are the OpenCV fisheye);
* ``EUCM`` ``fx fy cx cy alpha beta``; and on import also ``SIMPLE_PINHOLE``, ``PINHOLE``,
  ``SIMPLE_RADIAL``, ``RADIAL`` (pinhole with radial ``k1 [k2]``).

COLMAP's pixel origin is the *corner* of the top-left pixel (its centre is ``(0.5, 0.5)``), raycal's
the centre (CONVENTIONS §1): ``cx_colmap = cx + 0.5``, ``cy_colmap = cy + 0.5``.
"""
from __future__ import annotations

from ...errors import InputError
from .common import build, floats, num, size, zero

NAME = "colmap"
HOLDS = ("pinhole (OPENCV when k3 = 0, else FULL_OPENCV), rational (FULL_OPENCV), "
         "kannala-brandt (OPENCV_FISHEYE), eucm (EUCM)")
FIT_CANDIDATES = ("rational", "kannala-brandt", "eucm")
_F = ("fx", "fy", "cx", "cy")
_PARAMS = {
    "OPENCV": _F + ("k1", "k2", "p1", "p2"),
    "FULL_OPENCV": _F + ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "OPENCV_FISHEYE": _F + ("k1", "k2", "k3", "k4"),
    "THIN_PRISM_FISHEYE": _F + ("k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1"),
    "RAD_TAN_THIN_PRISM_FISHEYE": _F + ("k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2", "s0",
                                        "s1", "s2", "s3"),
    "EUCM": _F + ("alpha", "beta"),
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": _F,
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
}
# extra COLMAP parameters that raycal's kannala-brandt does not have: they must be 0
_FISHEYE_EXTRA = {"THIN_PRISM_FISHEYE": ("p1", "p2", "sx1", "sy1"),
                  "RAD_TAN_THIN_PRISM_FISHEYE": ("k5", "k6", "p1", "p2", "s0", "s1", "s2", "s3")}


def _colmap_model(model):
    if model.kind == "pinhole":
        return "FULL_OPENCV" if zero(model, ["k3"]) else "OPENCV"
    return {"rational": "FULL_OPENCV", "kannala-brandt": "OPENCV_FISHEYE",
            "eucm": "EUCM"}.get(model.kind)


def why_not(model):
    if _colmap_model(model) is None:
        return f"COLMAP has no {model.kind} model"
    return None


def dumps(model, *, camera_id=1, **_):
    cm = _colmap_model(model)
    p = dict(model.param_dict())
    p["cx"] += 0.5                 # pixel centre → COLMAP's pixel-corner origin
    p["cy"] += 0.5
    w, h = model.image_size
    vals = " ".join(num(p.get(n, 0.0)) for n in _PARAMS[cm])
    return ("# Camera list with one line of data per camera:\n"
            "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
            f"# Number of cameras: 1\n{camera_id} {cm} {w} {h} {vals}\n")


def sniff(text, path):
    lines = [ln.split() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    return bool(lines) and all(len(t) >= 4 and t[1] in _PARAMS for t in lines[:1])


def loads(text, source, *, camera=None, **_):
    rows = [(i + 1, ln.split()) for i, ln in enumerate(text.splitlines())
            if ln.strip() and not ln.lstrip().startswith("#")]
    if not rows:
        raise InputError(f"{source}: no camera line (CAMERA_ID MODEL WIDTH HEIGHT PARAMS...)")
    if camera is not None:
        rows = [r for r in rows if r[1][0] == str(camera)]
        if not rows:
            raise InputError(f"{source}: no camera with CAMERA_ID {camera}")
    line, t = rows[0]
    where = f"{source} line {line}"
    if len(t) < 4 or t[1] not in _PARAMS:
        raise InputError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS with MODEL one of "
                         f"{', '.join(_PARAMS)}")
    cm = t[1]
    wh = size(t[2:4], where, "WIDTH HEIGHT")
    v = floats(t[4:], where, f"{cm} parameters", len(_PARAMS[cm]))
    p = dict(zip(_PARAMS[cm], v))
    if "f" in p:
        p["fx"] = p["fy"] = p.pop("f")
    p["cx"] -= 0.5                 # COLMAP's pixel-corner origin → pixel centre
    p["cy"] -= 0.5
    if cm in _FISHEYE_EXTRA:
        nz = [n for n in _FISHEYE_EXTRA[cm] if p[n] != 0.0]
        if nz:
            raise InputError(f"{where}: {cm} with non-zero {', '.join(nz)}: raycal's "
                             "kannala-brandt has no such terms")
        p = {n: p[n] for n in ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")}
        return build("kannala-brandt", p, wh, where)
    if cm == "FULL_OPENCV":
        kind = "pinhole" if p["k4"] == p["k5"] == p["k6"] == 0.0 else "rational"
        if kind == "pinhole":
            p = {k: p[k] for k in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")}
        return build(kind, p, wh, where)
    kind = {"OPENCV_FISHEYE": "kannala-brandt", "EUCM": "eucm"}.get(cm, "pinhole")
    return build(kind, p, wh, where)
