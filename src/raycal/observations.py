"""Reading, validating and writing ``raycal-observations/1`` files (CONVENTIONS.md §2).

An :class:`Observations` holds the detections of one camera: named rigid targets (3-D points in
their own frame, in metres: a file's ``units`` — m, cm, mm, in — is applied on loading) and views
(one detection of one target in one image: point ids, pixels and optional per-point uncertainty).
:func:`load` validates the whole file before building anything — numbers must be JSON numbers,
ids JSON integers, no field may contradict another — and raises one
:class:`~raycal.errors.InputError` that names the file, the field and the view; :func:`save` writes
atomically (temporary file, fsync, rename).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .io.atomic import atomic_write_text

FORMAT = "raycal-observations/1"
TARGET_KINDS = ("chessboard", "charuco", "circles", "points")
#: the accepted ``units`` of target lengths, in metres per unit; :func:`parse` converts to metres
METRES_PER_UNIT = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
#: target keys that hold lengths (converted with the points)
LENGTH_KEYS = ("spacing", "square_length", "marker_length", "radius", "point_sigma")


@dataclass
class Target:
    name: str
    kind: str
    ids: np.ndarray            # (M,) int64
    points: np.ndarray         # (M, 3) float64, object frame
    extra: dict = field(default_factory=dict)   # rows, cols, spacing, dictionaries, groups ...

    def lookup(self, ids) -> np.ndarray:
        """Object points of the given ids ``(K,) -> (K, 3)``."""
        # the id → row index, kept while ``ids`` holds the same values (a calibration looks up
        # every view's points dozens of times)
        key = np.asarray(self.ids).tobytes()
        cached = self.__dict__.get("_index")
        if cached is None or cached[0] != key:
            cached = (key, {int(i): k for k, i in enumerate(self.ids)})
            self.__dict__["_index"] = cached
        index = cached[1]
        ids = ids.tolist() if isinstance(ids, np.ndarray) else ids
        return self.points[[index[int(i)] for i in ids]]

    @property
    def planar(self) -> bool:
        c = self.points - self.points.mean(axis=0)
        if len(c) < 4:
            return True
        s = np.linalg.svd(c, compute_uv=False)
        return bool(s[2] <= 1e-9 * max(s[0], 1e-300))


@dataclass
class View:
    image: str
    target: str
    ids: np.ndarray            # (K,) int64
    pixels: np.ndarray         # (K, 2) float64
    cov_px: np.ndarray | None = None   # (K, 2, 2) px², or None (unknown common sigma)
    extra: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.ids)


@dataclass
class Observations:
    image_size: tuple[int, int]
    targets: dict[str, Target]
    views: list[View]
    units: str = "m"
    source: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return int(sum(v.n for v in self.views))

    def object_points(self, view: View) -> np.ndarray:
        return self.targets[view.target].lookup(view.ids)

    def subset(self, view_indices) -> "Observations":
        return Observations(self.image_size, self.targets, [self.views[i] for i in view_indices],
                            self.units, self.source, dict(self.extra))

    @property
    def has_uncertainty(self) -> bool:
        return all(v.cov_px is not None for v in self.views) and len(self.views) > 0


def _fail(path, msg):
    raise InputError(f"{path}: {msg}")


def _is_number(x) -> bool:
    """A JSON number (or a numpy scalar in memory); not a bool, string or null."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _show(x) -> str:
    """A value as it reads in the file (shortened, for messages)."""
    try:
        return json.dumps(x)[:40]
    except (TypeError, ValueError):
        return repr(x)[:40]


def _is_integer(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _num_array(path, where, value, shape_tail):
    """A JSON array of numbers (``(N,)`` or ``(N, *shape_tail)``) as finite float64."""
    want = "(N" + "".join(f", {s}" for s in shape_tail) + ")"
    if not isinstance(value, list):
        _fail(path, f"{where} must be an array of numbers with shape {want}")
    if shape_tail:
        (m,) = shape_tail
        for k, row in enumerate(value):
            if not isinstance(row, list) or len(row) != m:
                _fail(path, f"{where}[{k}] must be an array of {m} numbers, got {_show(row)}")
            for x in row:
                if not _is_number(x):
                    _fail(path, f"{where}[{k}] holds {_show(x)}, not a number "
                                "(write numbers without quotes)")
    else:
        for k, x in enumerate(value):
            if not _is_number(x):
                _fail(path, f"{where}[{k}] is {_show(x)}, not a number "
                            "(write numbers without quotes)")
    try:
        a = np.array(value, dtype=np.float64).reshape((len(value),) + tuple(shape_tail))
    except OverflowError:
        a = np.array([np.inf])
    if not np.all(np.isfinite(a)):
        _fail(path, f"{where} contains NaN, infinite or out-of-range values")
    return a


#: point ids are JSON integers in [0, MAX_ID] (int32 range: any real target numbering fits)
MAX_ID = 2 ** 31 - 1


def _id_array(path, where, value):
    if not isinstance(value, list):
        _fail(path, f"{where} must be an array of integer point ids")
    for k, x in enumerate(value):
        if not _is_integer(x):
            _fail(path, f"{where}[{k}] is {_show(x)}, not an integer id "
                        f"(ids are whole numbers 0..{MAX_ID} without quotes)")
        if not 0 <= x <= MAX_ID:
            _fail(path, f"{where}[{k}] = {str(x)[:40]} is out of range (ids are 0..{MAX_ID})")
    a = np.array(value, dtype=np.int64)
    uniq, count = np.unique(a, return_counts=True)
    if np.any(count > 1):
        _fail(path, f"{where} contains duplicates (id {int(uniq[count > 1][0])}); "
                    "each point may appear once")
    return a


def _length_scale(path, units) -> float | None:
    """Metres per unit of the file's ``units``; ``None`` for 'unspecified' (kept as is)."""
    if not isinstance(units, str) or (units not in METRES_PER_UNIT and units != "unspecified"):
        _fail(path, f"field 'units' is {_show(units)}; use one of "
                    f"{', '.join(METRES_PER_UNIT)} (or 'unspecified' for an unknown scale)")
    return METRES_PER_UNIT.get(units)


def parse(data, path="<observations>") -> Observations:
    """Validate a decoded JSON object and build :class:`Observations` (all or nothing).

    Target lengths (points and the length keys of :data:`LENGTH_KEYS`) are converted to metres,
    so the result's ``units`` is ``"m"`` (or ``"unspecified"``, kept unscaled)."""
    if not isinstance(data, dict):
        _fail(path, "top level must be a JSON object")
    if data.get("format") != FORMAT:
        _fail(path, f"field 'format' must be '{FORMAT}', got {data.get('format')!r}")
    size = data.get("image_size")
    if (not isinstance(size, list) or len(size) != 2
            or not all(_is_number(s) and 0 < s < 2 ** 31 and float(s).is_integer() for s in size)):
        _fail(path, "field 'image_size' must be [width, height] in pixels (positive integers)")
    scale = _length_scale(path, data.get("units", "m"))
    if "source" in data and not isinstance(data["source"], str):
        _fail(path, "field 'source' must be a string")
    raw_targets = data.get("targets")
    if not isinstance(raw_targets, dict) or not raw_targets:
        _fail(path, "field 'targets' must be a non-empty object of named targets")
    targets = {}
    for name, t in raw_targets.items():
        where = f"targets.{name}"
        if not isinstance(t, dict):
            _fail(path, f"{where} must be an object")
        kind = t.get("kind")
        if kind not in TARGET_KINDS:
            _fail(path, f"{where}.kind must be one of {list(TARGET_KINDS)}, got {kind!r}")
        if "ids" not in t or "points" not in t:
            _fail(path, f"{where} needs 'ids' and 'points'")
        ids = _id_array(path, f"{where}.ids", t["ids"])
        pts = _num_array(path, f"{where}.points", t["points"], (3,))
        if len(ids) != len(pts):
            _fail(path, f"{where}: 'ids' has {len(ids)} entries but 'points' has {len(pts)}")
        extra = {k: v for k, v in t.items() if k not in ("kind", "ids", "points")}
        for k in LENGTH_KEYS:
            if k in extra and not (_is_number(extra[k]) and 0 < extra[k] < 1e300):
                _fail(path, f"{where}.{k} must be a positive number (a length in the file's units)")
        if scale is not None and scale != 1.0:
            pts = pts * scale
            extra.update({k: extra[k] * scale for k in LENGTH_KEYS if k in extra})
        targets[name] = Target(name, kind, ids, pts, extra)
    raw_views = data.get("views")
    if not isinstance(raw_views, list):
        _fail(path, "field 'views' must be a list")
    views = []
    for k, v in enumerate(raw_views):
        where = f"views[{k}]"
        if not isinstance(v, dict):
            _fail(path, f"{where} must be an object")
        img = v.get("image", f"view{k}")
        if not isinstance(img, str):
            _fail(path, f"{where}.image must be a file name string")

        def fail(msg, img=img):              # a view's errors also name its image
            _fail(path, f"{msg} (view of image {img!r})")

        tname = v.get("target")
        if not isinstance(tname, str) or tname not in targets:
            fail(f"{where}.target {tname!r} is not one of the targets {sorted(targets)}")
        ids = _id_array(path, f"{where}.ids", v.get("ids"))
        px = _num_array(path, f"{where}.pixels", v.get("pixels"), (2,))
        if len(ids) != len(px):
            fail(f"{where}: 'ids' has {len(ids)} entries but 'pixels' has {len(px)}")
        known = set(int(i) for i in targets[tname].ids)
        bad = [int(i) for i in ids if int(i) not in known]
        if bad:
            fail(f"{where}.ids {bad[:5]} are not points of target {tname!r}")
        if "cov_px" in v and "sigma_px" in v:
            fail(f"{where} gives both 'sigma_px' and 'cov_px'; keep one of them "
                 "(cov_px for anisotropic uncertainty)")
        cov = None
        if "cov_px" in v:
            c = _num_array(path, f"{where}.cov_px", v["cov_px"], (3,))
            if len(c) != len(ids):
                fail(f"{where}.cov_px has {len(c)} entries for {len(ids)} points")
            if np.any(c[:, 0] <= 0) or np.any(c[:, 2] <= 0) or np.any(c[:, 0] * c[:, 2] - c[:, 1] ** 2 <= 0):
                fail(f"{where}.cov_px must hold positive-definite [sxx, sxy, syy] entries")
            cov = np.stack([np.stack([c[:, 0], c[:, 1]], -1), np.stack([c[:, 1], c[:, 2]], -1)], -2)
        elif "sigma_px" in v:
            s = _num_array(path, f"{where}.sigma_px", v["sigma_px"], ())
            if len(s) != len(ids):
                fail(f"{where}.sigma_px has {len(s)} entries for {len(ids)} points")
            if np.any(s <= 0):
                fail(f"{where}.sigma_px must be positive")
            cov = (s ** 2)[:, None, None] * np.eye(2)
        extra = {kk: vv for kk, vv in v.items()
                 if kk not in ("image", "target", "ids", "pixels", "cov_px", "sigma_px")}
        views.append(View(img, tname, ids, px, cov, extra))
    extra = {k: v for k, v in data.items()
             if k not in ("format", "image_size", "units", "source", "targets", "views")}
    return Observations((int(size[0]), int(size[1])), targets, views,
                        "unspecified" if scale is None else "m", str(data.get("source", "")), extra)


def load(path) -> Observations:
    """Read and validate an observation file; raises :class:`InputError` naming file and field."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(f"{path}: cannot read observation file ({e.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    return parse(data, path)


def to_dict(obs: Observations) -> dict:
    out = {"format": FORMAT, "image_size": list(obs.image_size), "units": obs.units,
           "source": obs.source, "targets": {}, "views": []}
    for name, t in obs.targets.items():
        d = {"kind": t.kind}
        d.update(t.extra)
        d["ids"] = [int(i) for i in t.ids]
        d["points"] = t.points.tolist()
        out["targets"][name] = d
    for v in obs.views:
        d = {"image": v.image, "target": v.target, "ids": [int(i) for i in v.ids],
             "pixels": v.pixels.tolist()}
        if v.cov_px is not None:
            c = v.cov_px
            if np.allclose(c[:, 0, 1], 0) and np.allclose(c[:, 0, 0], c[:, 1, 1]):
                d["sigma_px"] = np.sqrt(c[:, 0, 0]).tolist()
            else:
                d["cov_px"] = np.stack([c[:, 0, 0], c[:, 0, 1], c[:, 1, 1]], -1).tolist()
        d.update(v.extra)
        out["views"].append(d)
    out.update(obs.extra)
    return out


def save(obs: Observations, path) -> None:
    """Write atomically."""
    atomic_write_text(path, json.dumps(to_dict(obs)))


def chessboard_target(cols: int, rows: int, spacing: float, name: str = "board") -> Target:
    """Inner-corner chessboard: id ``r * cols + c`` at ``(c * spacing, r * spacing, 0)``."""
    r, c = np.mgrid[0:rows, 0:cols]
    pts = np.stack([c.ravel() * spacing, r.ravel() * spacing, np.zeros(rows * cols)], -1)
    return Target(name, "chessboard", np.arange(rows * cols, dtype=np.int64), pts.astype(np.float64),
                  {"rows": int(rows), "cols": int(cols), "spacing": float(spacing)})


#: target kinds of ``--target KIND:COLSxROWS:SPACING`` and what COLSxROWS counts
SPEC_KINDS = {"chessboard": "inner corners", "charuco": "squares", "circles": "circles"}


def parse_target_spec(spec: str) -> tuple[str, int, int, float]:
    """``chessboard:COLSxROWS:SPACING`` → ``("chessboard", cols, rows, spacing)``; an
    :class:`InputError` that names the wrong part (kind, size or spacing) and lists the kinds."""
    kinds = ", ".join(f"{k} (COLSxROWS {v})" for k, v in SPEC_KINDS.items())
    head = f"--target {spec!r}: "
    tail = f"; kinds: {kinds}; SPACING in metres, e.g. chessboard:9x6:0.025"
    parts = spec.split(":")
    if len(parts) != 3:
        raise InputError(head + f"expected 3 parts KIND:COLSxROWS:SPACING separated by ':', got "
                         f"{len(parts)}" + tail)
    kind, dims, spacing = (x.strip() for x in parts)
    if kind not in SPEC_KINDS:
        raise InputError(head + f"unknown kind {kind!r}" + tail)
    try:
        cols, rows = (int(x) for x in dims.lower().split("x"))
    except ValueError:
        raise InputError(head + f"size {dims!r} is not COLSxROWS with whole numbers, e.g. 9x6"
                         + tail) from None
    if cols < 2 or rows < 2:
        raise InputError(head + f"size {dims!r}: a target needs at least 2 columns and 2 rows"
                         + tail)
    try:
        spacing = float(spacing)
    except ValueError:
        spacing = float("nan")
    if not (math.isfinite(spacing) and spacing > 0):
        raise InputError(head + f"spacing {parts[2]!r} is not a positive number of metres "
                         "(0.025 for 25 mm)" + tail)
    return kind, cols, rows, spacing
