"""Small bounded caches shared by the detector's threads (per-board constants reused from image
to image)."""
from __future__ import annotations


def store(cache: dict, key, value, size: int = 16):
    """``cache[key] = value``, the oldest entry dropped first once ``size`` are held; another
    thread may change the dict meanwhile (a lost eviction is harmless). Returns ``value``."""
    if len(cache) >= size:
        try:
            cache.pop(next(iter(cache)), None)
        except (RuntimeError, StopIteration):
            pass
    cache[key] = value
    return value
