"""Comparing two camera models ray by ray (``raycal compare``, CONVENTIONS.md §3).

Over a dense grid of pixels valid in both ``A`` and ``B`` (same image size; the grid has
``grid`` points along the longer image side, pixel centres from ``-0.5`` to ``size - 0.5``):

* ``angle``: the angle between the two back-projected directions, ``atan2(|d_A × d_B|, d_A · d_B)``
  (degrees; well conditioned for tiny angles);
* ``distance``: the point ``P = F_A + D d_A`` at ``D`` metres (``distance``, default 10) along A's
  ray from its foot point ``F_A = d_A × m_A`` (the point closest to A's origin), and its distance
  to B's ray ``|P × d_B − m_B|`` (millimetres);
* ``reprojection``: ``|B.project(P) − q|`` in pixels (NaN where B cannot project ``P``; such
  pixels are counted in ``unprojectable``).

Both models are compared in their own frames by default (``align="none"``, the contract's
figures). A generic model's frame is a gauge of its calibration (the surface keeps its start
model's frame; planar boards fix rays and poses only up to a common rigid motion), so
``align="rotation"`` first moves B's rays by the least-squares best rotation onto A's over the
compared pixels (Kabsch on the unit directions; proper rotations only), and ``align="rigid"``
(for non-central models) also by the translation that then brings B's rays closest to A's in
the least-squares sense (``Σ |(I − d_A d_Aᵀ)(F_B' − F_A)|²``, ``F`` the foot points); the motion
is reported (``align``: rotation angle, matrix, translation).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError


def grid_pixels(image_size, grid: int = 128) -> np.ndarray:
    w, h = image_size
    n = max(2, int(grid))
    if w >= h:
        nx, ny = n, max(2, int(round(n * h / w)))
    else:
        nx, ny = max(2, int(round(n * w / h))), n
    x, y = np.meshgrid(np.linspace(-0.5, w - 0.5, nx), np.linspace(-0.5, h - 0.5, ny))
    return np.stack([x.ravel(), y.ravel()], -1)


ALIGN = ("none", "rotation", "rigid")


def _unit_lines(L):
    n = np.linalg.norm(L[:, :3], axis=-1, keepdims=True)
    d, m = L[:, :3] / n, L[:, 3:] / n
    return d, np.cross(d, m)                          # directions, foot points


def frame_alignment(LA, LB, kind="rotation"):
    """``(R, t)`` moving B's lines (``X' = R X + t``) onto A's (``(N, 6)`` Plücker lines of the
    same pixels): the best proper rotation of the directions, and with ``kind="rigid"`` the
    least-squares translation of the rotated foot points onto A's lines."""
    dA, FA = _unit_lines(LA)
    dB, FB = _unit_lines(LB)
    U, _, Vt = np.linalg.svd(dB.T @ dA)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = (U @ D @ Vt).T
    t = np.zeros(3)
    if kind == "rigid":
        Pp = np.eye(3)[None] - dA[:, :, None] * dA[:, None, :]      # projectors ⟂ d_A
        M = Pp.sum(0)
        b = -np.einsum("nij,nj->i", Pp, FB @ R.T - FA)
        t = np.linalg.lstsq(M, b, rcond=None)[0]
    return R, t


def _move_lines(L, R, t):
    d, F = _unit_lines(L)
    d2, F2 = d @ R.T, F @ R.T + t
    return np.concatenate([d2, np.cross(F2, d2)], -1)


def compare_fields(A, B, distance: float = 10.0, grid: int = 128, pixels=None,
                   align: str = "none") -> dict:
    """Per-pixel comparison arrays: ``pixels (N, 2)``, ``angle_deg``, ``dist_mm``, ``reproj_px``
    over the pixels valid in both models (B's rays moved by ``align``, see the module
    docstring; ``R``, ``t`` the motion)."""
    if align not in ALIGN:
        raise InputError(f"compare: --align {align!r}: expected one of {', '.join(ALIGN)}")
    if tuple(A.image_size) != tuple(B.image_size):
        raise InputError(f"compare: image sizes differ ({A.image_size[0]}x{A.image_size[1]} vs "
                         f"{B.image_size[0]}x{B.image_size[1]}); compare models of the same camera")
    if not (np.isfinite(distance) and distance > 0):
        raise InputError("compare: --distance must be a positive number of metres")
    q = grid_pixels(A.image_size, grid) if pixels is None else np.asarray(pixels, dtype=np.float64)
    LA = A.backproject(q)
    LB = B.backproject(q)
    ok = np.all(np.isfinite(LA), -1) & np.all(np.isfinite(LB), -1)
    q, LA, LB = q[ok], LA[ok], LB[ok]
    R, t = np.eye(3), np.zeros(3)
    if align != "none" and len(q) >= 3:
        R, t = frame_alignment(LA, LB, align)
        LB = _move_lines(LB, R, t)
    dA = LA[:, :3] / np.linalg.norm(LA[:, :3], axis=-1, keepdims=True)
    dB = LB[:, :3] / np.linalg.norm(LB[:, :3], axis=-1, keepdims=True)
    mB = LB[:, 3:] / np.linalg.norm(LB[:, :3], axis=-1, keepdims=True)
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(dA, dB), axis=-1), np.sum(dA * dB, -1)))
    F = np.cross(dA, LA[:, 3:] / np.linalg.norm(LA[:, :3], axis=-1, keepdims=True))
    P = F + distance * dA
    dist = np.linalg.norm(np.cross(P, dB) - mB, axis=-1) * 1000.0
    # B's projection of P: P in B's own frame (the inverse motion)
    qB = B.project((P - t) @ R) if len(P) else np.zeros((0, 2))
    rep = np.linalg.norm(qB - q, axis=-1)
    return {"pixels": q, "angle_deg": ang, "dist_mm": dist, "reproj_px": rep, "R": R, "t": t}


def compare(A, B, distance: float = 10.0, grid: int = 128, align: str = "none") -> dict:
    """Summary statistics of :func:`compare_fields` (the ``raycal compare --json`` object);
    with ``align`` also ``"align": {"kind", "rotation_deg", "R", "t_m"}``."""
    f = compare_fields(A, B, distance, grid, align=align)
    n = len(f["angle_deg"])
    if n == 0:
        raise InputError("compare: no pixel of the grid is valid in both models")
    a, d, r = f["angle_deg"], f["dist_mm"], f["reproj_px"]
    rf = r[np.isfinite(r)]
    return {"pixels": int(n),
            "mean_deg": float(a.mean()), "std_deg": float(a.std()),
            "p95_deg": float(np.percentile(a, 95)), "max_deg": float(a.max()),
            "mean_mm": float(d.mean()), "max_mm": float(d.max()),
            "mean_px": float(rf.mean()) if len(rf) else float("nan"),
            "max_px": float(rf.max()) if len(rf) else float("nan"),
            "unprojectable": int(n - len(rf)), "distance_m": float(distance),
            **({"align": {"kind": align,
                          "rotation_deg": float(np.degrees(np.arccos(np.clip(
                              (np.trace(f["R"]) - 1) / 2, -1, 1)))),
                          "R": f["R"].tolist(), "t_m": f["t"].tolist()}}
               if align != "none" else {})}
