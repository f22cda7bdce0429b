"""What a calibration report shows, computed (``raycal report``; the HTML is
:mod:`raycal.analysis.report_html`).

:func:`collect` gathers, for a model and the observations it was calibrated from (and optionally
held-out test observations):

* the summary: all-points and robust (inlier) RMS of the observations with the intrinsics fixed
  and every view re-posed robustly (the protocol of :func:`raycal.analysis.evaluate.evaluate`),
  the held-out RMS of the test observations, the calibration's stored ``rms_px`` and ``sigma0``,
  the parameters with their σ (square roots of the covariance diagonal);
* per point residual vectors with the inlier flags of the robust poses, per view RMS by image;
* the projection-uncertainty map (:mod:`raycal.analysis.uncertainty`);
* "which views next" (:func:`next_views`).

Which views next: a new view of the board at pose ``ξ`` adds to the intrinsics' information
``I = Jθᵀ Jθ − Jθᵀ Jξ (Jξᵀ Jξ)⁻¹ Jξᵀ Jθ`` (divided by the point variance σ²: the new view's pose is
unknown and is eliminated, the Schur complement), where ``Jθ``, ``Jξ`` are the projection
Jacobians of the board's points w.r.t. the intrinsics and the board pose. The updated covariance
is ``Σ' = (Σ⁻¹ + I)⁻¹`` (a rank-``2K`` update); each candidate is scored by the mean projection
σ over the image it leaves, ``σ(q) = √λ_max(J_q Σ' J_qᵀ)``. Candidates: the board centred on the
rays of a 3×3 grid of image regions, at the median distance of the observed boards, facing the
camera or tilted 35° about the image x or y axis (both signs).
"""
from __future__ import annotations

import numpy as np

from ..errors import DegenerateError, InputError

REGIONS = 3
TILT_DEG = 35.0


def view_residuals(model, obs):
    """Per view: ``{"image", "pixels", "residuals" (K, 2) model − observed, "inliers", "pose"}``
    with each view posed robustly, intrinsics fixed (views that cannot be posed are skipped)."""
    from ..calibrate.pose import estimate_pose
    from ..geometry import so3
    out = []
    for i, v in enumerate(obs.views):
        X = obs.object_points(v)
        if len(X) < 6:
            continue
        try:
            pose, inl, _ = estimate_pose(model, X, v.pixels, robust=True)
        except (DegenerateError, np.linalg.LinAlgError):
            continue
        r = model.project(so3.transform(pose[:3], pose[3:], X)) - v.pixels
        out.append({"view": i, "image": v.image, "pixels": v.pixels, "residuals": r,
                    "inliers": np.asarray(inl, bool) & np.all(np.isfinite(r), -1),
                    "pose": np.asarray(pose, float), "object": X})
    if not out:
        raise DegenerateError("report: no view of the observations could be posed with this model")
    return out


def _rms(r):
    r = r[np.all(np.isfinite(r), -1)]
    return float(np.sqrt(np.mean(np.sum(r * r, -1)))) if len(r) else float("nan")


def grid(model, step):
    w, h = model.image_size
    xs = np.arange(step / 2, w, step)
    ys = np.arange(step / 2, h, step)
    X, Y = np.meshgrid(xs, ys)
    return xs, ys, np.stack([X.ravel(), Y.ravel()], -1)


def grid_jacobians(model, step):
    """Parameter Jacobians ``(N, 2, P)`` of re-projecting the rays of a pixel grid."""
    xs, ys, q = grid(model, step)
    L = model.backproject(q)
    P = np.cross(L[:, :3], L[:, 3:]) + L[:, :3]        # 1 m along each ray from its foot point
    _, _, Jt = model.project(P, jacobians=True)
    return xs, ys, Jt


def sigma_map(Jt, cov, shape):
    """``√λ_max(J Σ Jᵀ)`` per grid pixel (NaN outside the valid image)."""
    C = Jt @ cov @ np.swapaxes(Jt, -1, -2)
    ok = np.all(np.isfinite(C.reshape(len(C), -1)), -1)
    s = np.full(len(C), np.nan)
    s[ok] = np.sqrt(np.clip(np.linalg.eigvalsh(C[ok])[:, -1], 0, None))
    return s.reshape(shape)


def board_pose(model, target_pts, centre_px, distance, tilt_axis, tilt):
    """Rotation, translation placing the board's centre on the ray of ``centre_px`` at
    ``distance``, facing the camera, tilted by ``tilt`` rad about camera ``tilt_axis``."""
    from ..geometry import so3
    d = model.backproject(np.asarray(centre_px, float)[None])[0, :3]
    if not np.all(np.isfinite(d)):
        return None
    z = d / np.linalg.norm(d)                      # board normal along the viewing ray
    x = np.cross([0.0, 1.0, 0.0], z)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], 1)
    if tilt_axis is not None and tilt != 0:
        R = so3.exp(np.asarray(tilt_axis, float) * tilt) @ R
    c = target_pts.mean(0)
    t = distance * z - R @ c
    return R, t


def next_views(model, obs, views, *, sigma_px, step=32):
    """Candidate board placements ranked by the mean projection σ they leave (see the module
    docstring): a list of ``{"region": (col, row), "centre_px", "tilt", "mean_sigma_px",
    "max_sigma_px", "points"}``, best first, plus the current mean/max σ."""
    from ..geometry import so3
    if model.covariance is None:
        raise InputError("report: the model has no parameter covariance (calibrate it with raycal "
                         "to get one); no uncertainty map or next-view advice")
    cov = np.asarray(model.covariance, float)
    xs, ys, Jq = grid_jacobians(model, step)
    shape = (len(ys), len(xs))
    now = sigma_map(Jq, cov, shape)
    info = np.linalg.pinv(cov, rcond=1e-12, hermitian=True)
    target = obs.targets[obs.views[views[0]["view"]].target] if views else None
    pts = target.points
    dist = float(np.median([np.linalg.norm(v["pose"][3:] + so3.rotate(v["pose"][:3],
                                                                      pts.mean(0)[None])[0])
                            for v in views]))
    w, h = model.image_size
    tilts = [("facing", None, 0.0), ("tilted about x +", (1, 0, 0), 1), ("tilted about x −", (1, 0, 0), -1),
             ("tilted about y +", (0, 1, 0), 1), ("tilted about y −", (0, 1, 0), -1)]
    out = []
    for row in range(REGIONS):
        for col in range(REGIONS):
            c = ((col + 0.5) * w / REGIONS - 0.5, (row + 0.5) * h / REGIONS - 0.5)
            for name, axis, sgn in tilts:
                rt = board_pose(model, pts, c, dist, axis, sgn * np.radians(TILT_DEG))
                if rt is None:
                    continue
                R, t = rt
                P = pts @ R.T + t
                q, JP, Jt = model.project(P, jacobians=True)
                ok = np.all(np.isfinite(q), -1) & (q[:, 0] >= 0) & (q[:, 0] <= w - 1) \
                    & (q[:, 1] >= 0) & (q[:, 1] <= h - 1) & np.all(np.isfinite(Jt.reshape(len(q), -1)), -1)
                if ok.sum() < 6:
                    continue
                Jxi = JP[ok] @ np.concatenate([-np.stack([so3.skew(p - t) for p in P[ok]]),
                                               np.broadcast_to(np.eye(3), (ok.sum(), 3, 3))], -1)
                A = Jt[ok].reshape(-1, Jt.shape[-1])
                B = Jxi.reshape(-1, 6)
                BtB = B.T @ B
                Inew = (A.T @ A - A.T @ B @ np.linalg.solve(BtB, B.T @ A)) / sigma_px ** 2
                cov2 = np.linalg.pinv(info + Inew, rcond=1e-12, hermitian=True)
                s = sigma_map(Jq, cov2, shape)
                out.append({"region": (col, row), "centre_px": [float(c[0]), float(c[1])],
                            "tilt": name, "mean_sigma_px": float(np.nanmean(s)),
                            "max_sigma_px": float(np.nanmax(s)), "points": int(ok.sum()),
                            "board_px": q[ok]})
    out.sort(key=lambda d: d["mean_sigma_px"])
    return {"now_mean_sigma_px": float(np.nanmean(now)), "now_max_sigma_px": float(np.nanmax(now)),
            "sigma_map": now, "xs": xs, "ys": ys, "distance_m": dist, "candidates": out}


def collect(model, obs, test=None, *, step=32) -> dict:
    """Everything the report shows (see the module docstring)."""
    from .evaluate import evaluate
    if tuple(model.image_size) != tuple(obs.image_size):
        raise InputError(f"report: the model's image size {list(model.image_size)} differs from "
                         f"the observations' {list(obs.image_size)}")
    views = view_residuals(model, obs)
    r_all = np.concatenate([v["residuals"] for v in views])
    inl = np.concatenate([v["inliers"] for v in views])
    sig = {} if model.covariance is None else dict(zip(
        model.names(), np.sqrt(np.clip(np.diag(model.covariance), 0, None)).tolist()))
    summary = {"model": model.kind, "image_size": list(model.image_size),
               "views": len(views), "views_in_file": len(obs.views),
               "points": int(len(r_all)), "rejected": int((~inl).sum()),
               "rms_all_px": _rms(r_all), "rms_robust_px": _rms(r_all[inl]),
               "calibration_rms_px": model.metadata.get("rms_px"),
               "sigma0": model.metadata.get("sigma0"),
               "parameters": model.param_dict(), "sigma": sig,
               "units": model.param_units()}
    if test is not None:
        ev = evaluate(model, test)
        summary["heldout_rms_px"] = ev["rms_px"]
        summary["heldout_views"] = ev["views"]
        summary["heldout_points"] = ev["points"]
    data = {"summary": summary, "views": views}
    if model.covariance is not None:
        sigma_px = summary["rms_robust_px"] / np.sqrt(2.0)      # per coordinate
        data["next"] = next_views(model, obs, views, sigma_px=max(sigma_px, 1e-3), step=step)
    return data


def diff(A, B, grid_n=96) -> dict:
    """Projection difference of two models (as mrcal's show-projection-diff): the
    :func:`raycal.analysis.compare.compare_fields` arrays and the summary statistics."""
    from .compare import compare, compare_fields
    return {"fields": compare_fields(A, B, grid=grid_n), "summary": compare(A, B, grid=grid_n)}
