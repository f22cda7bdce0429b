"""Helpers shared by the format modules: number writing, field reading with clear errors, and
building raycal models from named parameters."""
from __future__ import annotations

import math

import numpy as np

from ...errors import InputError


def num(x) -> str:
    """``x`` with 17 significant digits as a YAML/JSON float that every reader parses as a float
    (PyYAML reads ``1e-05`` without a dot as a string, so a dot is always written)."""
    x = float(x)
    if not math.isfinite(x):
        raise InputError(f"cannot export the non-finite parameter value {x}")
    s = repr(x)
    if "e" in s and "." not in s.split("e")[0]:
        a, b = s.split("e")
        s = f"{a}.0e{b}"
    return s


def nums(v) -> str:
    return "[" + ", ".join(num(x) for x in v) + "]"


def field(d, key, source, where=""):
    """``d[key]`` or an :class:`InputError` naming the file and the missing field."""
    if not isinstance(d, dict) or key not in d:
        raise InputError(f"{source}: missing field {where + key!r}")
    return d[key]


def floats(v, source, name, n=None) -> np.ndarray:
    """A finite float vector (of length ``n`` when given) from a file field."""
    try:
        a = np.array(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{source}: field {name!r} must be a list of numbers") from None
    if not np.all(np.isfinite(a)):
        raise InputError(f"{source}: field {name!r} holds NaN or infinite values")
    if n is not None and a.size != n:
        raise InputError(f"{source}: field {name!r} must hold {n} numbers, got {a.size}")
    return a


def size(v, source, name) -> tuple[int, int]:
    a = floats(v, source, name, 2)
    if not (np.all(a == np.round(a)) and np.all(a > 0)):
        raise InputError(f"{source}: field {name!r} must be two positive integers [width, height]")
    return int(a[0]), int(a[1])


def build(kind, values: dict, image_size, source):
    """The raycal model ``kind`` with parameters given by name (missing names are 0)."""
    from ...models import registry
    cls = registry.get(kind)
    names = cls.param_names
    unknown = set(values) - set(names)
    assert not unknown, unknown
    p = np.array([float(values.get(n, 0.0)) for n in names])
    m = cls(p, image_size)
    lo, hi = m.bounds()
    bad = [n for n, v, a, b in zip(names, p, lo, hi) if not (a <= v <= b)]
    if bad:
        raise InputError(f"{source}: parameter(s) {', '.join(bad)} outside the valid range of "
                         f"raycal's {kind} model ({dict(zip(names, p.tolist()))})")
    return m


def pv(model) -> dict:
    """The model's parameters by name."""
    return model.param_dict()


def zero(model, names) -> list[str]:
    """The names among ``names`` whose parameter is not zero."""
    d = model.param_dict()
    return [n for n in names if d.get(n, 0.0) != 0.0]


def yaml_load(text, source):
    import yaml
    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as e:
        first = str(e).splitlines()[0] if str(e) else "syntax error"
        raise InputError(f"{source}: not valid YAML ({first})") from None
    if not isinstance(d, dict):
        raise InputError(f"{source}: expected a YAML mapping at the top level")
    return d
