"""Atomic, durable file writing: a temporary file in the same folder, fsync, rename, fsync folder.

A reader sees either the old file or the complete new one, never a partial one, and after a crash
the rename survives (the folder is synced too). ``mkstemp`` creates files with mode 0600; the
result gets the mode an ordinary ``open(path, "w")`` would give (``0666 & ~umask``, so 0644 under
umask 022), or keeps the mode of the file it replaces. A failure to write is an
:class:`~raycal.errors.InputError` naming the path (the temporary file is removed).
:class:`AtomicBatch` extends this to several files that appear together or not at all.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from ..errors import InputError


def current_umask() -> int:
    """The process umask, read without changing it where the system allows (Linux)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)       # no read-only query elsewhere: set and restore at once
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:              # e.g. platforms without directory handles: nothing to sync
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _missing_folders(folder: Path) -> list[Path]:
    """``folder`` and its ancestors that do not exist yet, deepest first."""
    out = []
    p = folder.absolute()
    while not p.exists() and p.parent != p:
        out.append(p)
        p = p.parent
    return out


def _stage(path: Path, data: bytes) -> str:
    """Write ``data`` to a synced temporary file beside ``path`` with the final mode; its name."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_dir():
            raise IsADirectoryError(21, "is a folder")
        try:
            mode = path.stat().st_mode & 0o7777
        except FileNotFoundError:
            mode = 0o666 & ~current_umask()
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise InputError(f"{path}: cannot write ({e.strerror or e}); nothing written") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            if hasattr(os, "fchmod"):
                os.fchmod(f.fileno(), mode)
            else:                                   # Windows: only the read-only bit applies
                os.chmod(tmp, mode)
            os.fsync(f.fileno())
    except BaseException as e:
        _unlink(tmp)
        if isinstance(e, OSError):
            raise InputError(f"{path}: cannot write ({e.strerror or e}); nothing written") from None
        raise
    return tmp


def _unlink(tmp) -> None:
    try:
        os.unlink(tmp)
    except OSError:
        pass


def _install(tmp: str, path: Path) -> None:
    try:
        os.replace(tmp, path)
    except OSError as e:
        _unlink(tmp)
        raise InputError(f"{path}: cannot write ({e.strerror or e}); the previous file, if any, "
                         "is unchanged") from None


def atomic_write_bytes(path, data: bytes) -> None:
    """Replace ``path`` by ``data``: the old file or the new one, never a partial one."""
    path = Path(path)
    _install(_stage(path, data), path)
    _fsync_dir(path.parent)


class AtomicBatch:
    """Files that appear together or not at all (e.g. every image of ``raycal undistort``).

    ``write_bytes`` stages each file as a synced temporary beside its target; leaving the
    ``with`` block normally renames them all into place, an exception discards them (and the
    folders the batch created), so a run stopped by bad input writes nothing."""

    def __init__(self):
        self._staged: list[tuple[str, Path]] = []
        self._made: list[Path] = []

    def write_bytes(self, path, data: bytes) -> None:
        path = Path(path)
        self._made += [p for p in _missing_folders(path.parent) if p not in self._made]
        self._staged.append((_stage(path, data), path))

    def commit(self) -> None:
        staged, self._staged = self._staged, []
        for k, (tmp, path) in enumerate(staged):
            try:
                _install(tmp, path)
            except BaseException:
                for t, _ in staged[k + 1:]:
                    _unlink(t)
                raise
        for folder in {p.parent for _, p in staged}:
            _fsync_dir(folder)

    def discard(self) -> None:
        for tmp, _ in self._staged:
            _unlink(tmp)
        self._staged = []
        for folder in sorted(self._made, key=lambda p: len(p.parts), reverse=True):
            try:
                folder.rmdir()
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.commit()
        else:
            self.discard()
        return False


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))
