"""Import and export of other tools' camera files (``raycal export`` / ``raycal import``).

One module per format (``opencv``, ``ros``, ``kalibr``, ``basalt``, ``colmap``, ``mrcal``), each
with the same small interface:

* ``NAME`` and ``HOLDS`` — the raycal models the format can hold (a human-readable list);
* ``FIT_CANDIDATES`` — raycal models the format holds completely, tried by ``export --fit``;
* ``why_not(model) -> str | None`` — ``None`` when the format holds ``model`` exactly, else why not;
* ``dumps(model, **options) -> str`` — the file text (raises :class:`InputError` where
  ``why_not`` is not ``None``);
* ``loads(text, source, **options) -> model`` — the raycal model of a file's text;
* ``sniff(text, path) -> bool`` — whether a file looks like this format (for ``import`` without
  ``--format``).

Every mapping keeps each tool's own parameter order, names and pixel convention (COLMAP's
pixel-corner origin is the one that differs from raycal's pixel-centre origin, CONVENTIONS §1).
Numbers are written with 17 significant digits, so export → import is exact to round-off.
"""
from __future__ import annotations

import importlib
from pathlib import Path

from ...errors import InputError

FORMATS = ("opencv", "ros", "kalibr", "basalt", "colmap", "mrcal")


def get(name: str):
    """The module of format ``name``; :class:`InputError` for an unknown name."""
    if name not in FORMATS:
        raise InputError(f"unknown format {name!r}; formats: {', '.join(FORMATS)}")
    return importlib.import_module(f"{__name__}.{name}")


def check_exportable(model, fmt: str) -> None:
    """Raise :class:`InputError` naming the models ``fmt`` holds unless it holds ``model``."""
    mod = get(fmt)
    reason = mod.why_not(model)
    if reason is not None:
        raise InputError(f"format {fmt} cannot hold this {model.kind} model ({reason}); "
                         f"{fmt} holds {mod.HOLDS}. Export with --fit to convert it to the "
                         f"nearest of {', '.join(mod.FIT_CANDIDATES)} (the conversion error is "
                         "printed)")


def dumps(model, fmt: str, **options) -> str:
    check_exportable(model, fmt)
    return get(fmt).dumps(model, **options)


def read_text(path) -> str:
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read it as text ({e})") from None


def guess(path, text: str) -> str:
    """The format a file's name and contents point to; :class:`InputError` if none."""
    hits = [f for f in FORMATS if get(f).sniff(text, Path(path))]
    if len(hits) != 1:
        what = "no known format" if not hits else f"several formats ({', '.join(hits)})"
        raise InputError(f"{path}: looks like {what}; give --format "
                         f"({'|'.join(FORMATS)})")
    return hits[0]


def load(path, fmt: str | None = None, **options):
    """``(model, format)`` read from ``path`` (format guessed when ``fmt`` is ``None``)."""
    text = read_text(path)
    fmt = fmt or guess(path, text)
    model = get(fmt).loads(text, str(path), **options)
    model.metadata = dict(model.metadata, imported_from=f"{fmt}:{Path(path).name}")
    return model, fmt
