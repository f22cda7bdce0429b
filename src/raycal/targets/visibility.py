"""Which markers of a 3-D stand a camera sees: facing it, and projecting into its image (with
``whole``, the entire marker disc inside the image — a marker cut by the border cannot be
measured). Used by the simulator and the stand pre-analysis."""
from __future__ import annotations

import numpy as np

from ..geometry import plucker, so3


def marker_normals(target, pose) -> np.ndarray:
    """The markers' unit normals in the camera frame: ``extra["normals"]`` rotated, or, for a
    point field without normals, each marker facing the camera origin."""
    R = so3.exp(np.asarray(pose[:3])); t = np.asarray(pose[3:])
    if "normals" in target.extra:
        return np.asarray(target.extra["normals"], dtype=np.float64) @ R.T
    X = np.asarray(target.points) @ R.T + t
    return -X / np.linalg.norm(X, axis=-1, keepdims=True)


def visible_markers(camera, target, pose, whole: bool = False) -> np.ndarray:
    """Boolean mask: the marker projects into the camera's valid image and faces the camera
    (its normal points towards the line of sight's origin); with ``whole``, its entire disc is
    inside the image (a marker cut by the image border cannot be measured)."""
    R = so3.exp(np.asarray(pose[:3])); t = np.asarray(pose[3:])
    X = np.asarray(target.points) @ R.T + t
    Nn = marker_normals(target, pose)
    uv = camera.project(X)
    ok = np.all(np.isfinite(uv), -1) & camera.in_image(uv)
    if whole and ok.any():
        rad = float(target.extra.get("radius", 0.004))
        ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        for i in np.nonzero(ok)[0]:
            n = Nn[i]
            a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0]); a /= np.linalg.norm(a)
            b = np.cross(n, a)
            rim = camera.project(X[i] + 1.5 * rad * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b))
            ok[i] = bool(np.all(np.isfinite(rim)) and np.all(camera.in_image(rim)))
    if ok.any():
        L = camera.backproject(uv[ok])
        F = plucker.foot_point(L)
        ok[ok] &= np.sum(Nn[ok] * (F - X[ok]), -1) > 0
    return ok
