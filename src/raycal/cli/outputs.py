"""Checks every command runs on its output paths before doing any work.

An output must be writable (its folder exists or can be created; it is not itself a folder) and
must not be one of the command's inputs (the same file by ``os.path.samefile`` or by resolved
path): ``calibrate OBS.json -o OBS.json`` or ``undistort -o`` into the images' own folder would
otherwise replace the data. Each failure is one :class:`~raycal.errors.InputError` naming the
option and the path.
"""
from __future__ import annotations

import os
from pathlib import Path

from ..errors import InputError


def _same(a: Path, b: Path) -> bool:
    try:
        if os.path.samefile(a, b):
            return True
    except OSError:
        pass
    return a.resolve() == b.resolve()


def _writable_folder(flag: str, path: Path, folder: Path) -> None:
    """``folder`` exists and is writable, or can be created below a writable existing folder."""
    p = folder.absolute()
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    if not p.is_dir():
        raise InputError(f"{flag} {path}: cannot be written, {p} is a file, not a folder")
    if not os.access(p, os.W_OK | os.X_OK):
        raise InputError(f"{flag} {path}: cannot be written, folder {p} is not writable "
                         "(permission denied); choose another output")


def check_output_file(flag: str, path, inputs=()) -> None:
    """Refuse an output file that is a folder, cannot be written, or is one of ``inputs``."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{flag} {path}: is a folder; give the file name to write")
    _writable_folder(flag, path, path.parent)
    for i in inputs:
        if _same(path, Path(i)):
            raise InputError(f"{flag} {path} is the input file {i}; writing it would replace the "
                             "input — choose another output file")


def check_output_folder(flag: str, folder, files=(), inputs=()) -> None:
    """Refuse an output folder that is a file or cannot be written, and any of the ``files`` to be
    written into it that would be one of ``inputs``."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{flag} {folder}: exists and is not a folder")
    _writable_folder(flag, folder, folder)
    for f in files:
        for i in inputs:
            if _same(Path(f), Path(i)):
                raise InputError(f"{flag} {folder}: the output {f} would overwrite the input {i}; "
                                 "write into another folder")


def check_distinct(*pairs) -> None:
    """Refuse two outputs (``(flag, path)`` pairs, ``None`` paths skipped) that are one file."""
    given = [(f, Path(p)) for f, p in pairs if p is not None]
    for k, (f1, p1) in enumerate(given):
        for f2, p2 in given[k + 1:]:
            if _same(p1, p2):
                raise InputError(f"{f1} and {f2} name the same file {p1}; give two different files")


def require_module(module: str, flag: str) -> None:
    """Refuse an option whose optional dependency is missing (before any work is done)."""
    import importlib
    try:
        importlib.import_module(module)
    except ImportError:
        raise InputError(f"{flag} needs the Python package {module!r}, which is not installed "
                         f"(pip install {module}); nothing written") from None
