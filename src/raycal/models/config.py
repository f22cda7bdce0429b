"""Validation of a model's settings (``config``) given by a user, before any work is done.

A setting must be one of the model's :meth:`~raycal.models.base.CameraModel.default_config` keys,
of the type of its default (an integer where the default is one; any JSON number for a float;
free where the default is ``None``), and accepted by the model's own check (its ``_configure``
hook, which raises ``ValueError`` for values out of range). Anything else is one
:class:`~raycal.errors.InputError` naming the setting.
"""
from __future__ import annotations

import json
import math

from ..errors import InputError


def _type_ok(default, value) -> str | None:
    """``None`` if ``value`` fits the type of ``default``, else the expected kind (for the message)."""
    if default is None:
        return None
    if isinstance(default, bool):
        return None if isinstance(value, bool) else "true or false"
    if isinstance(default, int):
        return None if type(value) is int else "an integer"
    if isinstance(default, float):
        return None if type(value) in (int, float) else "a number"
    if isinstance(default, str):
        return None if isinstance(value, str) else "a string"
    if isinstance(default, list):
        return None if isinstance(value, list) else "a JSON array"
    if isinstance(default, dict):
        return None if isinstance(value, dict) else "a JSON object"
    return None


def validate_config(cls, config: dict, where: str = "--config") -> None:
    """Raise :class:`InputError` unless ``config`` is a valid setting of model class ``cls``."""
    defaults = dict(cls.default_config())
    unknown = sorted(set(config) - set(defaults))
    if unknown:
        raise InputError(f"{where}: model {cls.kind!r} has no setting {unknown}; its settings: "
                         f"{sorted(defaults) or 'none'}")
    for k, v in config.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise InputError(f"{where} {k}={v}: settings must be finite numbers")
        want = _type_ok(defaults[k], v)
        if want is not None:
            raise InputError(f"{where} {k}={json.dumps(v)}: model {cls.kind!r} needs {want} "
                             f"(default {json.dumps(defaults[k])})")
    probe = cls.__new__(cls)
    probe.config = {**defaults, **config}
    try:
        probe._configure()
        probe.names()
    except ValueError as e:
        raise InputError(f"{where}: not valid for model {cls.kind!r} ({e})") from None
