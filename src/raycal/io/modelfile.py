"""The raycal model file: versioned, human-readable JSON with an optional ``.npz`` sidecar.

```json
{
  "format": "raycal-model/1",
  "model": "kannala-brandt",
  "image_size": [1280, 800],
  "parameters": {"fx": 400.1, "fy": 400.0, ...},     # names and values, model order
  "units": {"pixels": "px", "lengths": "m", "parameters": {"fx": "px", "k1": "1", ...}},
  "config": {...},                                   # fixed, non-estimated settings
  "covariance": [[...], ...] | null,                 # parameter covariance, model order
  "arrays": {"file": "model.npz", "sha256": "...", "names": ["control_points", ...]} | absent,
  "metadata": {...}                                  # free: rms, views, tool version, ...
}
```

Floats are written with Python's shortest round-trip representation, so save → load is
bit-exact. :func:`load` validates everything before building the model and raises one
:class:`~raycal.errors.InputError` naming the file and the field. :func:`save` writes the sidecar and
the JSON atomically.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_write_bytes, atomic_write_text

FORMAT = "raycal-model/1"


def _finite_json(x):
    if isinstance(x, float) and not math.isfinite(x):
        raise ValueError("non-finite")
    return x


def to_dict(model) -> dict:
    d = {
        "format": FORMAT,
        "model": model.kind,
        "image_size": list(model.image_size),
        "parameters": model.param_dict(),
        "units": {"pixels": "px (CONVENTIONS §1: (0, 0) is the centre of the top-left pixel)",
                  "lengths": "m", "parameters": model.param_units()},
        "config": model.config,
        # a model may keep a large covariance in its binary sidecar (json_covariance() → None)
        "covariance": (lambda c: None if c is None else c.tolist())(
            model.json_covariance() if hasattr(model, "json_covariance") else model.covariance),
        "metadata": model.metadata,
    }
    return d


def save(model, path) -> None:
    """Write ``model`` to ``path`` (JSON) and, if it has large arrays, ``path`` with ``.npz``."""
    path = Path(path)
    d = to_dict(model)
    arrays = model.arrays()
    if arrays:
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        blob = buf.getvalue()
        side = path.with_suffix(".npz")
        d["arrays"] = {"file": side.name, "sha256": hashlib.sha256(blob).hexdigest(),
                       "names": sorted(arrays)}
        atomic_write_bytes(side, blob)
    atomic_write_text(path, json.dumps(d, indent=1, allow_nan=False) + "\n")


def _fail(path, msg):
    raise InputError(f"{path}: {msg}")


def from_dict(d, path="<model>", base_dir: Path | None = None):
    from ..models import registry

    if not isinstance(d, dict):
        _fail(path, "top level must be a JSON object")
    if d.get("format") != FORMAT:
        _fail(path, f"field 'format' must be '{FORMAT}', got {d.get('format')!r}")
    kind = d.get("model")
    if not isinstance(kind, str):
        _fail(path, "field 'model' must be a model name string")
    try:
        cls = registry.get(kind)
    except InputError as e:          # keeps NotBuiltError distinguishable (exit status 2 either way)
        raise type(e)(f"{path}: field 'model': {e}") from None
    size = d.get("image_size")
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size)):
        _fail(path, "field 'image_size' must be [width, height], positive integers")
    params = d.get("parameters")
    if not isinstance(params, dict):
        _fail(path, "field 'parameters' must be an object of name: value")
    for k, v in params.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            _fail(path, f"parameter {k!r} must be a number, got {type(v).__name__}")
        if not math.isfinite(v):
            _fail(path, f"parameter {k!r} is not finite")
    if not isinstance(d.get("units", {}), dict):
        _fail(path, "field 'units' must be an object")
    config = d.get("config", {})
    if not isinstance(config, dict):
        _fail(path, "field 'config' must be an object")
    metadata = d.get("metadata", {}) or {}
    if not isinstance(metadata, dict):
        _fail(path, "field 'metadata' must be an object")
    arrays = {}
    if d.get("arrays"):
        a = d["arrays"]
        if not isinstance(a, dict) or not isinstance(a.get("file"), str):
            _fail(path, "field 'arrays' must name its sidecar file: {'file': ..., 'sha256': ...}")
        side = (base_dir or Path(".")) / a["file"]
        try:
            blob = side.read_bytes()
        except OSError as e:
            _fail(path, f"sidecar array file {side} cannot be read ({e.strerror}); keep it beside the model file")
        if a.get("sha256") and hashlib.sha256(blob).hexdigest() != a["sha256"]:
            _fail(path, f"sidecar {side} does not match the checksum in field 'arrays.sha256' "
                        "(file changed or replaced); regenerate the model")
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception:
            _fail(path, f"sidecar {side} is not a valid .npz file")
        missing = set(a.get("names", [])) - set(arrays)
        if missing:
            _fail(path, f"sidecar {side} lacks arrays {sorted(missing)}")
    try:
        probe = cls.__new__(cls)
        probe.config = dict(cls.default_config())
        unknown = set(config) - set(probe.config)
        if unknown:
            _fail(path, f"field 'config' has unknown keys {sorted(unknown)} for model {kind!r}")
        probe.config.update(config)
        probe._configure()
        names = list(probe.names())
    except InputError:
        raise
    except Exception as e:
        _fail(path, f"field 'config' is invalid for model {kind!r} ({e})")
    if list(params) != names:
        missing = [n for n in names if n not in params]
        extra = [n for n in params if n not in names]
        if missing or extra:
            _fail(path, f"field 'parameters' does not match model {kind!r}: "
                        f"missing {missing}, unexpected {extra}")
    p = np.array([float(params[n]) for n in names])
    cov = d.get("covariance")
    if cov is not None:
        try:
            cov = np.array(cov, dtype=np.float64)
        except (TypeError, ValueError):
            _fail(path, "field 'covariance' must be a square array of numbers")
        if cov.shape != (len(names), len(names)) or not np.all(np.isfinite(cov)):
            _fail(path, f"field 'covariance' must be a finite {len(names)}x{len(names)} array")
    try:
        return cls.from_parts(p, tuple(size), config, cov, arrays, metadata)
    except InputError:
        raise
    except Exception as e:
        _fail(path, f"cannot build model {kind!r} from the file ({e})")


def load(path):
    """Read a model file (and its sidecar), validating every field."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(f"{path}: cannot read model file ({e.strerror})") from None
    try:
        d = json.loads(text, parse_constant=lambda c: _fail(path, f"non-finite number {c} in file"))
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg}); "
                         "the file may be truncated") from None
    return from_dict(d, path, path.parent)
