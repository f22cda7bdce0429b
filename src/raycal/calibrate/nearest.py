"""The nearest model of a given list to a camera (``raycal export --fit``).

Each candidate is fitted to the camera's rays over its valid image region by
:func:`raycal.calibrate.convert.convert`; the candidate with the smallest maximum reprojection
error on the independent check grid wins. Candidates that cannot cover the camera's field of view
(or that ``accept`` rejects, e.g. a fitted pinhole with a ``k3`` a format cannot hold) are
skipped; if none is left, :class:`DegenerateError` says so.
"""
from __future__ import annotations

import numpy as np

from ..errors import DegenerateError, InputError


def fit_nearest(source, candidates, accept=None):
    """``(model, {"model", "max_px", "mean_px", "rms_px", "tried": {name: max_px | reason}})``."""
    from ..models.surface import valid_bounding_box
    from .convert import convert, samples
    region = valid_bounding_box(source)
    q, _, P = samples(source, region, n_target=6000, offset=0.37)
    best = None
    tried = {}
    for name in candidates:
        try:
            m, _ = convert(source, name, region=region)
        except (DegenerateError, InputError) as e:
            tried[name] = str(e)
            continue
        if accept is not None and (why := accept(m)) is not None:
            tried[name] = why
            continue
        e = np.linalg.norm(m.project(P) - q, axis=-1)
        if not np.all(np.isfinite(e)):
            tried[name] = f"cannot project {int(np.sum(~np.isfinite(e)))} check points"
            continue
        stats = {"model": m.kind, "max_px": float(e.max()), "mean_px": float(e.mean()),
                 "rms_px": float(np.sqrt(np.mean(e ** 2)))}
        tried[name] = stats["max_px"]
        if best is None or stats["max_px"] < best[1]["max_px"]:
            best = (m, stats)
    if best is None:
        raise DegenerateError(f"no model of {', '.join(candidates)} fits this {source.kind} "
                              f"camera over its valid image: " +
                              "; ".join(f"{k}: {v}" for k, v in tried.items()))
    best[1]["tried"] = tried
    return best
