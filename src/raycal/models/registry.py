"""Model names → classes.

Each model file registers its class with ``@register("name")``. Lookup imports the model
packages on first use, so adding a model is one new file in ``raycal/models`` (or a simulated
camera in ``raycal/sim``) and nothing else. ``"X+ff"`` names the free-function layer over model X.
"""
from __future__ import annotations

import importlib
import pkgutil

from ..errors import InputError, NotBuiltError

_REGISTRY: dict[str, type] = {}
_SCANNED = False
_PACKAGES = ("raycal.models", "raycal.sim")

#: every model name of CONVENTIONS.md §3 and the issues; a listed name whose class is missing is
#: refused as "not built yet", never approximated by another model.
PLANNED = (
    "pinhole", "rational", "rational-thinprism", "rational-tilted", "kannala-brandt", "mei",
    "double-sphere", "eucm", "scaramuzza", "extended-omni", "tschebycheff", "legendre", "fourier",
    "brown-fraser", "brown-fryer", "equidistant", "stereographic", "equisolid", "orthographic",
    "modified-orthogonal", "surface",
)


def register(name: str):
    def deco(cls):
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise RuntimeError(f"model name {name!r} registered twice")
        cls.kind = name
        _REGISTRY[name] = cls
        return cls
    return deco


def _scan() -> None:
    global _SCANNED
    if _SCANNED:
        return
    for pkg_name in _PACKAGES:
        try:
            pkg = importlib.import_module(pkg_name)
        except ImportError:
            continue
        for info in pkgutil.walk_packages(pkg.__path__, pkg_name + "."):
            if info.name.rsplit(".", 1)[-1].startswith("_"):
                continue
            importlib.import_module(info.name)
    _SCANNED = True


def get(name: str) -> type:
    """The class registered under ``name``; :class:`NotBuiltError` for planned but missing
    names, :class:`InputError` for unknown ones."""
    if name.endswith("+ff"):
        get(name[:-3])                      # the base model must exist
        if "free-function" not in _REGISTRY:
            _scan()
        if "free-function" in _REGISTRY:
            return _REGISTRY["free-function"]
        raise NotBuiltError(f"model {name!r}: the free-function layer is not implemented yet")
    if name not in _REGISTRY:
        _scan()
    if name in _REGISTRY:
        return _REGISTRY[name]
    if name in PLANNED or (name.endswith("+ff") and name[:-3] in PLANNED):
        raise NotBuiltError(f"model {name!r} is not implemented yet in this raycal version")
    raise InputError(f"unknown model {name!r}; known models: {', '.join(names())}")


def names() -> list[str]:
    _scan()
    return sorted(_REGISTRY)
