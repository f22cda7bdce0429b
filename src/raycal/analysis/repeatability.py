"""Repeatability of calibrations (001 §6.5–6.7): N calibrations of one camera compared over a
dense sphere of directions.

The directions are a Fibonacci sphere; those every model projects into its image, and within the
angle from the optical axis that every calibration's data covered (``metadata["coverage_deg"]``,
or ``max_angle_deg``) are kept: beyond the data a model only extrapolates. The
camera is re-mounted between calibrations, so each model's frame may be rotated against the
others: unless ``align=False``, each model gets the rotation ``R_i`` that best maps its
projections onto the first model's (least squares over all directions). The deviation of
calibration ``i`` in direction ``d`` is ``e_i(d) = |π_i(R_i d) − ū(d)|`` with ``ū`` the mean of the
aligned projections; ``mean_px`` and ``max_px`` are the mean and maximum of ``e`` over all
calibrations and directions, ``std_px`` the standard deviation of the coordinate differences
(per coordinate, pooled).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geometry import so3


def sphere_directions(n: int) -> np.ndarray:
    """``n`` nearly uniform unit vectors (Fibonacci sphere)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5 ** 0.5) * k
    s = np.sqrt(1 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], -1)


def _align(model, d, target):
    from scipy.optimize import least_squares

    def f(r):
        uv = model.project(d @ so3.exp(r).T)
        e = (uv - target).ravel()
        return np.nan_to_num(e, nan=1e3)
    return least_squares(f, np.zeros(3), x_scale=1e-3, xtol=1e-12, ftol=1e-12).x


def repeatability(models, directions: int = 4000, align: bool = True, max_angle_deg=None) -> dict:
    """The ``raycal repeatability --json`` object; ``_pixels``/``_dev`` (per-direction mean
    pixel and largest deviation) feed :func:`write_map`."""
    if len(models) < 2:
        raise InputError("repeatability: need at least two calibrations")
    size = tuple(models[0].image_size)
    if any(tuple(m.image_size) != size for m in models):
        raise InputError("repeatability: the models have different image sizes; compare "
                         "calibrations of one camera")
    d = sphere_directions(int(directions))
    if max_angle_deg is None:
        cov = [m.metadata.get("coverage_deg") for m in models]
        max_angle_deg = min(cov) if all(isinstance(c, (int, float)) for c in cov) else 180.0
    ok = d[:, 2] >= np.cos(np.radians(float(max_angle_deg)))
    for m in models:
        uv = m.project(d)
        ok &= np.all(np.isfinite(uv), 1) & m.in_image(uv)
    d = d[ok]
    if len(d) < 10:
        raise InputError("repeatability: fewer than 10 directions are seen by every model")
    ref = models[0].project(d)
    rots = [np.zeros(3)] + [(_align(m, d, ref) if align else np.zeros(3)) for m in models[1:]]
    U = np.stack([m.project(d @ so3.exp(r).T) for m, r in zip(models, rots)])      # (M, N, 2)
    good = np.all(np.isfinite(U), axis=(0, 2))
    U, d = U[:, good], d[good]
    mean = U.mean(0)
    diff = U - mean
    e = np.linalg.norm(diff, axis=-1)
    return {"models": len(models), "directions": int(len(d)), "mean_px": float(e.mean()),
            "max_px": float(e.max()), "std_px": float(diff.reshape(-1).std()),
            "rotations_deg": [float(np.degrees(np.linalg.norm(r))) for r in rots],
            "max_angle_deg": float(max_angle_deg),
            "aligned": bool(align), "_pixels": mean, "_dev": e.max(0)}


def write_map(result, path) -> None:
    """A PNG of the largest deviation per direction at its image position."""
    from ..io.atomic import atomic_write_bytes
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError("--map needs matplotlib (pip install 'raycal[plot]')") from None
    import io
    q, e = result["_pixels"], result["_dev"]
    fig, ax = plt.subplots(figsize=(7, 5), dpi=110)
    sc = ax.scatter(q[:, 0], q[:, 1], c=e, s=6, cmap="viridis")
    ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.set_xlabel("x [px]")
    ax.set_ylabel("y [px]")
    ax.set_title(f"largest deviation of {result['models']} calibrations (mean {result['mean_px']:.3f} px)")
    fig.colorbar(sc, ax=ax, label="px")
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
