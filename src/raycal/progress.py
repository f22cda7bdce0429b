"""A minimal progress bar on stderr (silent when stderr is not a terminal or when disabled).

Library code reports progress through :func:`track`; the CLI enables it. Nothing here prints to
stdout, which is reserved for ``--json`` output.
"""
from __future__ import annotations

import sys
import time

_ENABLED = False


def enable(flag: bool = True) -> None:
    global _ENABLED
    _ENABLED = flag


def track(iterable, total: int | None = None, desc: str = ""):
    """Yield from ``iterable`` while drawing ``desc [#####.....] k/n`` on stderr."""
    if total is None:
        try:
            total = len(iterable)
        except TypeError:
            total = None
    show = _ENABLED and sys.stderr.isatty()
    t0 = time.monotonic()
    k = 0
    for k, item in enumerate(iterable, 1):
        yield item
        if show:
            if total:
                n = int(30 * k / total)
                bar = "#" * n + "." * (30 - n)
                sys.stderr.write(f"\r{desc} [{bar}] {k}/{total} {time.monotonic() - t0:5.1f}s")
            else:
                sys.stderr.write(f"\r{desc} {k} {time.monotonic() - t0:5.1f}s")
            sys.stderr.flush()
    if show and k:
        sys.stderr.write("\n")
