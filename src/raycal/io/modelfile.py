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
  "arrays": {"file": "model.<sha16>.npz", "sha256": "...", "names": [...]} | absent,
  "metadata": {...}                                  # free: rms, views, tool version, ...
}
```

Floats are written with Python's shortest round-trip representation, so save → load is
bit-exact. :func:`load` validates everything before building the model and raises one
:class:`~raycal.errors.InputError` naming the file and the field. :func:`save` writes the sidecar and
the JSON atomically, as one unit: the sidecar is content-addressed (named after its sha256, which
the JSON requires) and always lies beside the model file; files of earlier raycal versions
(sidecar ``STEM.npz`` with its sha256) still load.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..models.description import FORMAT, to_dict
from .atomic import atomic_write_bytes, atomic_write_text


def sidecar_name(model_path, sha256: str) -> str:
    """The content-addressed sidecar of ``model_path``: ``STEM.<first 16 hex of sha256>.npz``."""
    return f"{Path(model_path).stem}.{sha256[:16]}.npz"


def _previous_sidecar(path: Path) -> Path | None:
    """The sidecar the model file currently at ``path`` refers to (to remove once replaced)."""
    try:
        a = json.loads(path.read_text()).get("arrays") or {}
        name = a.get("file")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(name, str):
        return None
    tag = name[len(path.stem):]              # ".npz" (earlier versions) or ".<16 hex>.npz"
    if name.startswith(path.stem) and (tag == ".npz" or re.fullmatch(r"\.[0-9a-f]{16}\.npz", tag)):
        return path.parent / name
    return None


def save(model, path) -> None:
    """Write ``model`` to ``path`` (JSON) and, if it has large arrays, a sidecar beside it.

    The model file and its sidecar are one unit: the sidecar is named after its own sha256
    (:func:`sidecar_name`) and written first, so the JSON, replaced atomically last, always names
    a complete sidecar with the right checksum; a crash in between leaves the previous model
    intact. The previous model's sidecar is removed afterwards."""
    path = Path(path)
    d = to_dict(model)
    arrays = model.arrays()
    old_side = _previous_sidecar(path)
    side = None
    if arrays:
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        blob = buf.getvalue()
        sha = hashlib.sha256(blob).hexdigest()
        side = path.parent / sidecar_name(path, sha)
        d["arrays"] = {"file": side.name, "sha256": sha, "names": sorted(arrays)}
        atomic_write_bytes(side, blob)
    atomic_write_text(path, json.dumps(d, indent=1, allow_nan=False) + "\n")
    if old_side is not None and old_side != side:
        try:
            old_side.unlink()
        except OSError:
            pass


def _fail(path, msg):
    raise InputError(f"{path}: {msg}")


def _finite_number(x) -> bool:
    """A JSON number (not a bool or string) within the float range."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False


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
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 < s < 2 ** 31 for s in size)):
        _fail(path, "field 'image_size' must be [width, height], positive integers")
    params = d.get("parameters")
    if not isinstance(params, dict):
        _fail(path, "field 'parameters' must be an object of name: value")
    for k, v in params.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            _fail(path, f"parameter {k!r} must be a number, got {type(v).__name__}")
        if not _finite_number(v):
            _fail(path, f"parameter {k!r} is not finite (or beyond the float range)")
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
        name = a["file"]
        if Path(name).name != name or name in ("", ".", ".."):
            _fail(path, f"field 'arrays.file' {name!r} must be a file name beside the model file "
                        "(no folders)")
        sha = a.get("sha256")
        if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
            _fail(path, "field 'arrays.sha256' must be the sidecar's sha256 (64 hex digits)")
        side = (base_dir or Path(".")) / name
        try:
            blob = side.read_bytes()
        except OSError as e:
            _fail(path, f"sidecar array file {side} cannot be read ({e.strerror}); keep it beside the model file")
        if hashlib.sha256(blob).hexdigest() != sha:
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
    unknown = set(config) - set(cls.default_config())
    if unknown:
        _fail(path, f"field 'config' has unknown keys {sorted(unknown)} for model {kind!r}")
    try:
        names = list(cls.names_for(config))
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
        und = [names.index(n) for n in (metadata or {}).get("undetermined", []) if n in names]
        # null only in the rows/columns of metadata.undetermined (σ = inf there)
        if not (isinstance(cov, list) and all(isinstance(r, list) for r in cov)
                and all(_finite_number(x) or (x is None and (i in und or j in und))
                        for i, r in enumerate(cov) for j, x in enumerate(r))):
            _fail(path, "field 'covariance' must be a square array of finite JSON numbers "
                        "(null only for the parameters listed in metadata.undetermined)")
        try:
            cov = np.array([[np.nan if x is None else x for x in row] for row in cov], dtype=np.float64)
        except ValueError:
            _fail(path, "field 'covariance' must be a square array of numbers")
        if cov.shape != (len(names), len(names)) or not np.all(np.isfinite(np.delete(
                np.delete(cov, und, 0), und, 1))):
            _fail(path, f"field 'covariance' must be a finite {len(names)}x{len(names)} array")
        cov[und, und] = np.inf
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
