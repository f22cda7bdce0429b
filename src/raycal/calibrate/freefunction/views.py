"""The observations of a calibration as per-view arrays, and the board points' predicted pixels."""
from __future__ import annotations

import numpy as np


def view_arrays(obs, result=None):
    """Per view ``(X (N, 3) board points, q (N, 2) pixels, cov_px (N, 2, 2) or None)``. The
    board points are those the calibration ``result`` estimated: a planar target whose warp it
    estimated (``model.metadata["warp"]``, :mod:`raycal.calibrate.warp`) is that warped board,
    so the refinement fits the lens's residual field, not the board's shape."""
    from ...targets.warp import warp_points
    model = getattr(result, "model", None)
    warp = ((getattr(model, "metadata", None) or {}).get("warp") or {}) if model is not None else {}
    out = []
    for i, v in enumerate(obs.views):
        X = np.asarray(obs.object_points(v), float)
        w = warp.get(v.target)
        if w and w.get("estimated"):
            X = warp_points(X, 1e-3 * np.asarray(w["sag_mm"], float),
                            reference=obs.targets[v.target].points)
        q = np.asarray(v.pixels, float)
        cov = None if getattr(v, "cov_px", None) is None else np.asarray(v.cov_px, float)
        out.append((X, q, cov))
    return out


def predict(model, pose, X):
    """Pixels of the board points ``X`` seen by ``model`` from ``pose`` (rotation vector, translation)."""
    from ...geometry import so3
    return model.project(so3.transform(pose[:3], pose[3:], X))
