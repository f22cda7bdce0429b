"""Model-independent results shared by a calibration and the calibrations it runs inside itself.

A model that nests a simpler one (``rational`` ⊃ ``pinhole``, :mod:`.nested`) runs the simpler
model's whole calibration on the same views; the generic initialisation and the detections'
scatter do not depend on the model, so the outermost :func:`~raycal.calibrate.calibrate` call
computes each once for both (:func:`once`, keyed by the input arrays' bytes). The scope ends
with that call: separate calibrations share nothing, and every result is the one computed
afresh (the same function on the same bits).
"""
from __future__ import annotations

import contextvars
import copy
import functools
import hashlib

import numpy as np

_memo = contextvars.ContextVar("raycal_calibrate_shared", default=None)


def scoped(fn):
    """Decorator: ``fn`` opens the sharing scope unless a caller already did."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if _memo.get() is not None:
            return fn(*args, **kwargs)
        token = _memo.set({})
        try:
            return fn(*args, **kwargs)
        finally:
            _memo.reset(token)
    return wrapper


def once(kind, arrays, extra, compute):
    """``compute()``, or a copy of its result for the same ``kind``, array contents and
    ``extra`` (hashable) within the open scope (outside one: ``compute()``)."""
    memo = _memo.get()
    if memo is None:
        return compute()
    h = hashlib.blake2b(digest_size=20)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    key = (kind, h.hexdigest(), extra)
    if key not in memo:
        memo[key] = compute()
    return copy.deepcopy(memo[key])


def within(kind, key, compute, clone):
    """``compute()``, or ``clone`` of its result for the same ``kind`` and ``key`` (bytes or
    any hashable) within the open scope (outside one: ``compute()``): for small, frequent
    results (a view's plane frame) where :func:`once`'s hashing and deep copy would cost
    more than the computation."""
    memo = _memo.get()
    if memo is None:
        return compute()
    k = (kind, key)
    if k not in memo:
        memo[k] = compute()
    return clone(memo[k])
