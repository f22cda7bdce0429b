"""The test-stand file ``raycal-stand/1``: a fixed 3-D field of circular markers (001 §2.5, §6.3).

Plain JSON, lengths in metres unless ``units`` says otherwise (m, cm, mm, in)::

    {"format": "raycal-stand/1", "name": "helix", "units": "m",
     "frame": "fixture: origin at the camera fixture, z along the nominal optical axis",
     "marker_radius": 0.004,
     "ids": [0, 1, ...], "points": [[x, y, z], ...],        # measured marker centres
     "normals": [[nx, ny, nz], ...],                         # optional, unit, facing the fixture
     "sigma": [5e-5, ...]  or  "cov": [[sxx, sxy, sxz, syy, syz, szz], ...],   # measurement Σ
     "groups": [{"code": 3, "ids": [v0, v1, v2, d]}, ...],  # coded groups (raycal.targets.coded)
     "source": "free text"}

The *frame* is the stand frame of 001 L858–860: its origin is the camera fixture, so a camera
mounted in the fixture has the pose ``T_cam_stand`` ≈ identity and the calibrated pose is the
camera's alignment in the fixture. ``sigma``/``cov`` are the markers' measured 3-D uncertainty
(about 50 µm for the thesis's stands, 001 L1839, L1874); they enter the adjustment.

:func:`load` returns a :class:`raycal.observations.Target` of kind ``points`` whose ``extra`` holds
``radius``, ``normals``, ``groups`` and ``point_cov`` (``(M, 3, 3)`` m², nested lists), so a stand is used
wherever an observation target is.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..observations import Target

FORMAT = "raycal-stand/1"
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}


def _fail(path, msg):
    raise InputError(f"{path}: {msg}")


def _numbers(path, field, value, tail):
    if not isinstance(value, list):
        _fail(path, f"field '{field}' must be a list")

    def ok(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool)
    flat = value if not tail else [y for x in value for y in (x if isinstance(x, list) else [None])]
    if tail and any(not isinstance(x, list) or len(x) != tail for x in value):
        _fail(path, f"field '{field}' must hold lists of {tail} numbers")
    if not all(ok(x) for x in flat):
        _fail(path, f"field '{field}' must hold JSON numbers only")
    a = np.asarray(value, dtype=np.float64).reshape((len(value), tail) if tail else (len(value),))
    if not np.all(np.isfinite(a)):
        _fail(path, f"field '{field}' holds NaN or infinite values")
    return a


def parse(data, path="<stand>") -> Target:
    """Validate a decoded stand file and build its target (all or nothing)."""
    if not isinstance(data, dict):
        _fail(path, "top level must be a JSON object")
    if data.get("format") != FORMAT:
        _fail(path, f"field 'format' must be '{FORMAT}', got {data.get('format')!r}")
    units = data.get("units", "m")
    if units not in UNITS:
        _fail(path, f"field 'units' must be one of {sorted(UNITS)}, got {units!r}")
    scale = UNITS[units]
    ids_raw = data.get("ids")
    if not isinstance(ids_raw, list) or not ids_raw:
        _fail(path, "field 'ids' must be a non-empty list of integers")
    if not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < 2 ** 53 for i in ids_raw):
        _fail(path, "field 'ids' must hold non-negative JSON integers")
    ids = np.asarray(ids_raw, dtype=np.int64)
    if len(np.unique(ids)) != len(ids):
        _fail(path, "field 'ids' contains duplicates")
    P = _numbers(path, "points", data.get("points"), 3) * scale
    if len(P) != len(ids):
        _fail(path, f"'ids' has {len(ids)} entries but 'points' has {len(P)}")
    radius = data.get("marker_radius")
    if not isinstance(radius, (int, float)) or isinstance(radius, bool) or not radius > 0:
        _fail(path, "field 'marker_radius' must be a positive number")
    extra = {"radius": float(radius) * scale}
    if "normals" in data:
        N = _numbers(path, "normals", data["normals"], 3)
        if len(N) != len(ids):
            _fail(path, f"'normals' has {len(N)} entries for {len(ids)} markers")
        nn = np.linalg.norm(N, axis=1)
        if np.any(np.abs(nn - 1) > 1e-6):
            _fail(path, "field 'normals' must hold unit vectors")
        extra["normals"] = N.tolist()
    if "sigma" in data and "cov" in data:
        _fail(path, "give either 'sigma' or 'cov' for the markers' uncertainty, not both")
    cov = None
    if "sigma" in data:
        s = _numbers(path, "sigma", data["sigma"], 0) * scale
        if len(s) != len(ids) or np.any(s < 0):
            _fail(path, f"'sigma' must hold {len(ids)} non-negative numbers")
        cov = (s ** 2)[:, None, None] * np.eye(3)
    elif "cov" in data:
        c = _numbers(path, "cov", data["cov"], 6) * scale ** 2
        if len(c) != len(ids):
            _fail(path, f"'cov' has {len(c)} entries for {len(ids)} markers")
        iu = np.triu_indices(3)
        cov = np.zeros((len(ids), 3, 3))
        cov[:, iu[0], iu[1]] = c
        cov[:, iu[1], iu[0]] = c
        if np.any(np.linalg.eigvalsh(cov)[:, 0] < -1e-18):
            _fail(path, "field 'cov' must hold positive semi-definite covariances")
    if cov is not None:
        extra["point_cov"] = cov.tolist()        # JSON-ready, like every target extra
    if "groups" in data:
        g = data["groups"]
        known = set(ids.tolist())
        if not isinstance(g, list) or not all(isinstance(x, dict) and isinstance(x.get("code"), int)
                                              and isinstance(x.get("ids"), list) and len(x["ids"]) == 4
                                              and all(i in known for i in x["ids"]) for x in g):
            _fail(path, "field 'groups' must list {\"code\": int, \"ids\": [4 marker ids]} objects")
        extra["groups"] = [{"code": int(x["code"]), "ids": [int(i) for i in x["ids"]]} for x in g]
    for k in ("frame", "source"):
        if k in data:
            extra[k] = str(data[k])
    return Target(str(data.get("name", "stand")), "points", ids, P, extra)


def load(path) -> Target:
    """Read a stand file; raises :class:`InputError` naming the file and the field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise InputError(f"{path}: cannot read stand file ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    return parse(data, path)


def to_dict(target: Target) -> dict:
    """The stand file's JSON object for ``target`` (metres)."""
    ex = target.extra
    d = {"format": FORMAT, "name": target.name, "units": "m",
         "frame": ex.get("frame", "fixture: origin at the camera fixture, z along the nominal "
                                  "optical axis, x right, y down"),
         "marker_radius": float(ex.get("radius", 0.004)),
         "ids": [int(i) for i in target.ids], "points": np.asarray(target.points).tolist()}
    if "normals" in ex:
        d["normals"] = np.asarray(ex["normals"]).tolist()
    C = ex.get("point_cov")
    if C is not None:
        C = np.asarray(C)
        iso = np.allclose(C - C[:, :1, :1] * np.eye(3), 0)
        if iso:
            d["sigma"] = np.sqrt(C[:, 0, 0]).tolist()
        else:
            iu = np.triu_indices(3)
            d["cov"] = C[:, iu[0], iu[1]].tolist()
    if "groups" in ex:
        d["groups"] = ex["groups"]
    if "source" in ex:
        d["source"] = ex["source"]
    return d


def save(target: Target, path) -> None:
    """Write a stand file atomically."""
    from ..io.atomic import atomic_write_text
    atomic_write_text(path, json.dumps(to_dict(target)))
