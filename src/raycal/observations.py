"""Reading, validating and writing ``raycal-observations/1`` files (CONVENTIONS.md §2).

An :class:`Observations` holds the detections of one camera: named rigid targets (3-D points in
their own frame, metres unless ``units`` says otherwise) and views (one detection of one target in
one image: point ids, pixels and optional per-point uncertainty). :func:`load` validates the whole
file before building anything and raises one :class:`~raycal.errors.InputError` that names the file
and the field; :func:`save` writes atomically (temporary file, then rename).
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
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}


@dataclass
class Target:
    name: str
    kind: str
    ids: np.ndarray            # (M,) int64
    points: np.ndarray         # (M, 3) float64, object frame
    extra: dict = field(default_factory=dict)   # rows, cols, spacing, dictionaries, groups ...

    def lookup(self, ids) -> np.ndarray:
        """Object points of the given ids ``(K,) -> (K, 3)``."""
        index = {int(i): k for k, i in enumerate(self.ids)}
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


def _num_array(path, where, value, shape_tail, dtype=np.float64):
    try:
        a = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        _fail(path, f"{where} must be an array of numbers")
    if a.ndim != 1 + len(shape_tail) or tuple(a.shape[1:]) != tuple(shape_tail):
        want = "(N" + "".join(f", {s}" for s in shape_tail) + ")"
        _fail(path, f"{where} must have shape {want}, got {list(a.shape)}")
    if dtype == np.float64 and not np.all(np.isfinite(a)):
        _fail(path, f"{where} contains NaN or infinite values")
    return a


def parse(data, path="<observations>") -> Observations:
    """Validate a decoded JSON object and build :class:`Observations` (all or nothing)."""
    if not isinstance(data, dict):
        _fail(path, "top level must be a JSON object")
    if data.get("format") != FORMAT:
        _fail(path, f"field 'format' must be '{FORMAT}', got {data.get('format')!r}")
    size = data.get("image_size")
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(s, (int, float)) and s > 0 and float(s).is_integer() for s in size)):
        _fail(path, "field 'image_size' must be [width, height] in pixels (positive integers)")
    units = data.get("units", "m")
    if not isinstance(units, str):
        _fail(path, "field 'units' must be a string such as 'm' or 'mm'")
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
        ids = _num_array(path, f"{where}.ids", t["ids"], (), np.int64)
        pts = _num_array(path, f"{where}.points", t["points"], (3,))
        if len(ids) != len(pts):
            _fail(path, f"{where}: 'ids' has {len(ids)} entries but 'points' has {len(pts)}")
        if len(np.unique(ids)) != len(ids):
            _fail(path, f"{where}.ids contains duplicates")
        extra = {k: v for k, v in t.items() if k not in ("kind", "ids", "points")}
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
        tname = v.get("target")
        if tname not in targets:
            _fail(path, f"{where}.target {tname!r} is not one of the targets {sorted(targets)}")
        ids = _num_array(path, f"{where}.ids", v.get("ids"), (), np.int64)
        px = _num_array(path, f"{where}.pixels", v.get("pixels"), (2,))
        if len(ids) != len(px):
            _fail(path, f"{where}: 'ids' has {len(ids)} entries but 'pixels' has {len(px)}")
        if len(np.unique(ids)) != len(ids):
            _fail(path, f"{where}.ids contains duplicates")
        known = set(int(i) for i in targets[tname].ids)
        bad = [int(i) for i in ids if int(i) not in known]
        if bad:
            _fail(path, f"{where}.ids {bad[:5]} are not points of target {tname!r}")
        cov = None
        if "cov_px" in v:
            c = _num_array(path, f"{where}.cov_px", v["cov_px"], (3,))
            if len(c) != len(ids):
                _fail(path, f"{where}.cov_px has {len(c)} entries for {len(ids)} points")
            if np.any(c[:, 0] <= 0) or np.any(c[:, 2] <= 0) or np.any(c[:, 0] * c[:, 2] - c[:, 1] ** 2 <= 0):
                _fail(path, f"{where}.cov_px must hold positive-definite [sxx, sxy, syy] entries")
            cov = np.stack([np.stack([c[:, 0], c[:, 1]], -1), np.stack([c[:, 1], c[:, 2]], -1)], -2)
        elif "sigma_px" in v:
            s = _num_array(path, f"{where}.sigma_px", v["sigma_px"], ())
            if len(s) != len(ids):
                _fail(path, f"{where}.sigma_px has {len(s)} entries for {len(ids)} points")
            if np.any(s <= 0):
                _fail(path, f"{where}.sigma_px must be positive")
            cov = (s ** 2)[:, None, None] * np.eye(2)
        extra = {kk: vv for kk, vv in v.items()
                 if kk not in ("image", "target", "ids", "pixels", "cov_px", "sigma_px")}
        views.append(View(str(img), tname, ids, px, cov, extra))
    extra = {k: v for k, v in data.items()
             if k not in ("format", "image_size", "units", "source", "targets", "views")}
    return Observations((int(size[0]), int(size[1])), targets, views, units,
                        str(data.get("source", "")), extra)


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


def parse_target_spec(spec: str) -> tuple[str, int, int, float]:
    """``chessboard:COLSxROWS:SPACING`` → ``("chessboard", cols, rows, spacing)``."""
    try:
        kind, dims, spacing = spec.split(":")
        cols, rows = (int(x) for x in dims.lower().split("x"))
        spacing = float(spacing)
        if kind not in ("chessboard", "charuco", "circles") or cols < 2 or rows < 2 or not spacing > 0 \
                or not math.isfinite(spacing):
            raise ValueError
    except ValueError:
        raise InputError(f"--target {spec!r}: expected KIND:COLSxROWS:SPACING, e.g. "
                         f"chessboard:9x6:0.025 (inner corners, spacing in metres)") from None
    return kind, cols, rows, spacing
