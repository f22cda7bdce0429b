"""The surface's control grid chosen from the data (000 §5.3: "at least one data point per
control point", L3124).

Region: the bounding box of every observed corner, widened by half a control spacing and clipped
to the image. Spacing: the corners are binned on a 16 px grid; ``A`` is the area of the occupied
bins and ``N`` the number of corners, and the spacing is ``√(k A / N)`` with ``k =
CORNERS_PER_CONTROL`` corners per control-point cell on average — each corner gives two equations
and a control point has two (central) to four (non-central) effective unknowns, so ``k = 10``
keeps every supported control point five-fold over-determined. The spacing is not widened for
coverage: where few views see a cell the adjustment stays near its parametric start
(:mod:`.shrinkage`; a grid widened until every cell is seen by three views could not represent
even the start on three views of KaidanOmni, BENCHMARKS). The count is capped at ``MAX_CONTROL``
along the longer side (the thesis's ≈ 30 control points for 1024 px, L3124) and floored at 4
(cubic). ``control=(n_v, n_u)`` or ``spacing`` override the rule.
"""
from __future__ import annotations

import math

import numpy as np

CORNERS_PER_CONTROL = 10
MAX_CONTROL = 30
BIN_PX = 16.0


def _median_views(q, view, region, n):
    """Median number of distinct views with a corner in a control-point cell (reported)."""
    x0, y0, x1, y1 = region
    nu, nv = int(n[0]), int(n[1])
    iu = np.clip(((q[:, 0] - x0) / max(x1 - x0, 1e-9) * (nu - 3)).astype(int), 0, nu - 4)
    iv = np.clip(((q[:, 1] - y0) / max(y1 - y0, 1e-9) * (nv - 3)).astype(int), 0, nv - 4)
    cell = iv * nu + iu
    pairs = np.unique(np.stack([cell, view], 1), axis=0)
    _, counts = np.unique(pairs[:, 0], return_counts=True)
    return float(np.median(counts))


def choose_grid(q, image_size, control=None, spacing=None, view=None):
    """``(region (x0, y0, x1, y1), (n_v, n_u), stats)`` for corner pixels ``q (N, 2)`` (of views
    ``view (N,)``: the median number of views per cell is reported)."""
    if view is not None:
        region, n, st = choose_grid(q, image_size, control=control, spacing=spacing)
        nuv = np.array([n[1], n[0]])
        st["median_views_per_cell"] = _median_views(np.asarray(q, float), np.asarray(view),
                                                    region, nuv)
        return region, n, st
    w, h = image_size
    q = np.asarray(q, float)
    q = q[np.all(np.isfinite(q), 1)]
    lo = q.min(0)
    hi = q.max(0)
    b = np.floor(q / BIN_PX).astype(int)
    occupied = len({(int(a), int(c)) for a, c in b})
    A = occupied * BIN_PX ** 2
    rule = "given"
    if control is None and spacing is None:
        spacing = math.sqrt(CORNERS_PER_CONTROL * A / max(len(q), 1))
        rule = f"sqrt({CORNERS_PER_CONTROL} A/N), A = {A:.0f} px², N = {len(q)}"
    ext = hi - lo
    if control is None:
        spacing = max(float(spacing), 1.0)
        n = np.maximum(np.ceil((ext + spacing) / spacing).astype(int) + 3, 4)
        if n.max() > MAX_CONTROL:
            scale = (MAX_CONTROL - 3) / (n.max() - 3)
            n = np.maximum(np.round((n - 3) * scale).astype(int) + 3, 4)
            rule += f"; capped at {MAX_CONTROL} along the longer side"
        nu, nv = int(n[0]), int(n[1])
    else:
        nv, nu = (int(c) for c in control)
    # spacing actually used: the span width of the widened region
    su = (ext[0]) / max(nu - 3 - 1, 1)
    sv = (ext[1]) / max(nv - 3 - 1, 1)
    s = max(su, sv) if spacing is None else float(spacing)
    pad = 0.5 * s
    x0 = max(0.0, lo[0] - pad)
    y0 = max(0.0, lo[1] - pad)
    x1 = min(w - 1.0, hi[0] + pad)
    y1 = min(h - 1.0, hi[1] + pad)
    return (x0, y0, x1, y1), (nv, nu), {"spacing": float(s), "rule": rule, "area_px2": A,
                                        "corners": int(len(q)), "control": [nu, nv]}
