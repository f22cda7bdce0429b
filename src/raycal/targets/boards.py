"""Planar boards: chessboard, ChArUco and circle grids (conventions in :mod:`raycal.targets`)."""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..observations import Target, chessboard_target


def _positive(name, v):
    v = float(v)
    if not np.isfinite(v) or v <= 0:
        raise InputError(f"target: {name} must be a positive length in metres, got {v!r}")
    return v


def chessboard(cols: int, rows: int, spacing: float, name: str = "board") -> Target:
    """``cols × rows`` inner corners, id ``r·cols + c`` at ``(c·s, r·s, 0)``."""
    if int(cols) < 2 or int(rows) < 2:
        raise InputError(f"chessboard target: needs at least 2×2 inner corners, got {cols}×{rows}")
    return chessboard_target(int(cols), int(rows), _positive("spacing", spacing), name)


def charuco(squares_x: int, squares_y: int, square_length: float, marker_length: float,
            dictionary: str = "DICT_4X4_50", name: str = "charuco") -> Target:
    """ChArUco board of ``squares_x × squares_y`` squares; ids and points of its inner corners as
    OpenCV numbers them (``id = r·(squares_x − 1) + c`` at ``((c+1)·L, (r+1)·L, 0)``)."""
    sx, sy = int(squares_x), int(squares_y)
    if sx < 3 or sy < 3:
        raise InputError(f"charuco target: needs at least 3×3 squares, got {sx}×{sy}")
    L = _positive("square_length", square_length)
    m = _positive("marker_length", marker_length)
    if m >= L:
        raise InputError("charuco target: marker_length must be smaller than square_length")
    import cv2
    if not hasattr(cv2.aruco, str(dictionary)):
        raise InputError(f"charuco target: unknown dictionary {dictionary!r} (e.g. DICT_4X4_50)")
    r, c = np.mgrid[0:sy - 1, 0:sx - 1]
    pts = np.stack([(c.ravel() + 1) * L, (r.ravel() + 1) * L, np.zeros(r.size)], -1)
    return Target(name, "charuco", np.arange(r.size, dtype=np.int64), pts,
                  {"squares_x": sx, "squares_y": sy, "square_length": L, "marker_length": m,
                   "dictionary": str(dictionary)})


def circle_grid(cols: int, rows: int, spacing: float, radius: float, name: str = "circles") -> Target:
    """Symmetric grid of dark circles: id ``r·cols + c`` centred at ``(c·s, r·s, 0)``."""
    s = _positive("spacing", spacing)
    rad = _positive("radius", radius)
    if 2 * rad >= s:
        raise InputError("circles target: circles overlap (radius must be below spacing/2)")
    if int(cols) < 2 or int(rows) < 2:
        raise InputError(f"circles target: needs at least 2×2 circles, got {cols}×{rows}")
    t = chessboard_target(int(cols), int(rows), s, name)
    return Target(name, "circles", t.ids, t.points,
                  {"rows": int(rows), "cols": int(cols), "spacing": s, "radius": rad})
