"""Per-pixel projection uncertainty (as mrcal offers it) and residual statistics.

For a pixel ``q``, take the ray of the calibrated model (mean parameters) and the point at range
``r`` along it (``r = None``: the direction itself, i.e. a point at infinity for a central model);
its projection varies with the intrinsics as ``Σ_q = J_θ Σ_θ J_θᵀ`` (first order, ``J_θ`` the
projection Jacobian, ``Σ_θ`` = ``model.covariance``). This is the uncertainty of projecting a
point *fixed in the camera frame*; it excludes model error (a lean model's uncertainty is
optimistic when the model does not fit, as mrcal notes).
"""
from __future__ import annotations

import numpy as np


def projection_covariance(model, pixels, distance=None):
    """``(N, 2, 2)`` pixel covariances of re-projecting the rays of ``pixels``."""
    if model.covariance is None:
        raise ValueError(f"{model.kind} model has no covariance; calibrate it first")
    q = np.asarray(pixels, float).reshape(-1, 2)
    L = model.backproject(q)
    d, m = L[:, :3], L[:, 3:]
    P = np.cross(d, m)                            # closest point of the line to the origin
    P = d if distance is None and np.allclose(P, 0) else P + (1.0 if distance is None else distance) * d
    _, C = model.project_cov(P)
    return C


def uncertainty_map(model, *, step=16, distance=None):
    """``(xs, ys, sigma (H', W'))``: ``σ = sqrt(λ_max(Σ_q))`` in px over a pixel grid."""
    w, h = model.image_size
    xs = np.arange(step / 2, w, step)
    ys = np.arange(step / 2, h, step)
    X, Y = np.meshgrid(xs, ys)
    C = projection_covariance(model, np.stack([X.ravel(), Y.ravel()], -1), distance)
    ev = np.linalg.eigvalsh(np.nan_to_num(C, nan=np.nan))
    sig = np.sqrt(np.clip(ev[:, -1], 0, None)).reshape(X.shape)
    return xs, ys, sig


def plot_uncertainty(model, path, *, step=16, distance=None, observations=None):
    """Write a heat map of :func:`uncertainty_map` (matplotlib) to ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    xs, ys, sig = uncertainty_map(model, step=step, distance=distance)
    fig, ax = plt.subplots(figsize=(8, 8 * model.image_size[1] / model.image_size[0]))
    im = ax.imshow(sig, extent=(xs[0] - step / 2, xs[-1] + step / 2, ys[-1] + step / 2, ys[0] - step / 2),
                   cmap="viridis")
    if observations is not None:
        q = np.concatenate([v.pixels for v in observations.views])
        ax.plot(q[:, 0], q[:, 1], ".", ms=1, color="w", alpha=0.4)
    fig.colorbar(im, ax=ax, label="projection σ (px)")
    ax.set_title(f"{model.kind}: projection uncertainty"
                 + ("" if distance is None else f" at {distance} m"))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def residual_stats(result) -> dict:
    """Statistics of a :class:`~raycal.calibrate.CalibrationResult`'s inlier residuals."""
    r = np.concatenate([res[inl] for res, inl in zip(result.residuals, result.inliers)])
    e = np.linalg.norm(r, axis=1)
    return {"rms_px": float(np.sqrt(np.mean(e ** 2))), "median_px": float(np.median(e)),
            "p95_px": float(np.percentile(e, 95)), "max_px": float(e.max()),
            "mean_px": r.mean(axis=0).tolist(), "rms_xy_px": np.sqrt(np.mean(r ** 2, axis=0)).tolist(),
            "points": int(len(e)), "outliers": int(result.n_outliers)}
