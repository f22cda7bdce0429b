"""Pre-analysis of a test stand before it is built (001 §6.2, Appendices 11–12).

Given a nominal camera model, a stand design (``raycal-stand/1`` target), the camera's nominal pose
in the fixture and the expected image-measurement σ, the Gauss–Markov design matrix predicts what
a single-shot calibration will deliver:

* :func:`predict` — the covariance of intrinsics and pose, ``(Aᵀ P A)⁻¹`` with ``A`` the Jacobian
  of every visible marker's projection (001 Eq 10.4–10.10) and ``P`` the inverse of the
  equivalent image covariance ``σ_px² I + J_X Σ_X J_Xᵀ`` (the stand's measured-point σ seen in the
  image); from it the parameter σ and correlations (Eq 10.13), the projection σ over the field of
  view (mean and max over a dense grid of the image) and the points whose addition would reduce
  the mean projection variance most (a rank-2 update per candidate, Sherman–Morrison–Woodbury).
* :func:`point_distribution` — the image-point distribution statistics of §6.2.1 (L1690–1701):
  radial distances from the principal point, points closer than 1 px in radius dropped, the mean
  and σ of consecutive distances (uniform coverage: σ ≈ μ) and the occupancy of N radial bins.
* :func:`accuracy_requirement` — Eq 6.1: the image accuracy a stereo depth requirement implies;
  :func:`predict` evaluates it for the thesis's two cases at the camera's angular resolution and
  says whether the predicted mean projection σ meets them.
* :func:`depth_correlation` — Eq 6.10–6.11: extrinsic/intrinsic coupling errors of a stand's
  depth configuration.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geometry import so3

#: the thesis's stereo depth requirements (001 L359, L1717): 0.5 m at 20 m and 30 mm at 5 m
REQUIREMENTS = ((20.0, 0.5), (5.0, 0.03))


# ------------------------------------------------------------------ closed forms of §6.2
def accuracy_requirement(Z: float, dZ: float, base: float = 0.12, px_per_deg: float = 28.0) -> float:
    """Eq 6.1: ``dθ = atan(Z/(B/2)) − atan((Z − dZ)/(B/2))`` expressed in pixels (``px_per_deg``
    pixels per degree; the MPC's 1/28° per pixel, 001 L1717). Lengths in one unit."""
    if not (Z > dZ > 0 and base > 0 and px_per_deg > 0):
        raise InputError("accuracy requirement: need Z > dZ > 0, base > 0 and px_per_deg > 0")
    b2 = base / 2.0
    dtheta = np.degrees(np.arctan(Z / b2) - np.arctan((Z - dZ) / b2))
    return float(dtheta * px_per_deg)


def depth_correlation(z1: float, c1: float, h: float, x1: float, e_bv: float) -> dict:
    """Eq 6.10–6.11 (001 L1762–1766): the extrinsic error ``E_ext`` (along the optical axis, the
    unit of ``z1``) and the intrinsic error ``E_int`` (px) that an image error ``E_bv`` (px) can
    hide when the stand's depth configuration is ``z1`` (distance), ``h`` (depth range), ``x1``
    (lateral offset of the near points) and the focal length is ``c1`` (px)."""
    den = -e_bv * z1 * (z1 - h) - x1 * h * c1
    if den == 0:
        raise InputError("depth correlation: degenerate configuration (x1 h c1 = −E_bv z1 (z1 − h))")
    e_ext = e_bv * z1 * (z1 - h) ** 2 / den
    return {"E_ext": float(e_ext), "E_int": float(c1 / z1 * e_ext)}


def point_distribution(radii, bins: int = 10, min_step: float = 1.0) -> dict:
    """§6.2.1: sorted radial distances ``radii`` (px from the principal point) with points closer
    than ``min_step`` px to the previous one dropped; ``mu``/``sigma`` of the consecutive distances
    and each of ``bins`` equal radial bins' share of the points (uniform: ``1/bins`` each)."""
    r = np.sort(np.asarray(radii, dtype=np.float64).ravel())
    r = r[np.isfinite(r)]
    if len(r) < 3:
        raise InputError("point distribution: need at least 3 image points")
    keep = [r[0]]
    for x in r[1:]:
        if x - keep[-1] >= min_step:
            keep.append(x)
    keep = np.array(keep)
    d = np.diff(keep)
    hist, _ = np.histogram(keep, bins=bins, range=(0.0, keep.max() + 1e-9))
    share = hist / max(len(keep), 1)
    return {"points": int(len(keep)), "mu_px": float(d.mean()) if len(d) else float("nan"),
            "sigma_px": float(d.std()) if len(d) else float("nan"),
            "bin_share": share.tolist(), "uniform_share": 1.0 / bins,
            "max_bin_deviation": float(np.max(np.abs(share - 1.0 / bins)))}


# ------------------------------------------------------------------ the design matrix
def _jacobians(model, X_stand, pose):
    """``(A_int (K, 2, P), A_pose (K, 2, 6), J_X (K, 2, 3), uv (K, 2))`` at ``pose``; the pose
    perturbation is applied on the left: ``X_cam = exp(δr) (R X) + t + δt``."""
    R = so3.exp(pose[:3])
    Xc = X_stand @ R.T + pose[3:]
    uv, JP, Jt = model.project(Xc, jacobians=True)
    skew = np.zeros((len(Xc), 3, 3))
    RX = X_stand @ R.T
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -RX[:, 2], RX[:, 1], -RX[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = RX[:, 2], -RX[:, 1], RX[:, 0]
    A_pose = np.concatenate([JP @ (-skew), JP], axis=-1)
    return Jt, A_pose, JP @ R, uv


def _fov_gradients(model, grid: int = 48, distance: float = 10.0):
    """Projection Jacobians w.r.t. the intrinsics of the points ``distance`` m along the rays of
    a grid of valid pixels: ``(G (N, 2, P), pixels (N, 2))``."""
    from .compare import grid_pixels
    q = grid_pixels(model.image_size, grid)
    L = model.backproject(q)
    ok = np.all(np.isfinite(L), 1)
    q, L = q[ok], L[ok]
    d = L[:, :3] / np.linalg.norm(L[:, :3], axis=1, keepdims=True)
    F = np.cross(d, L[:, 3:] / np.linalg.norm(L[:, :3], axis=1, keepdims=True))
    uv, _, G = model.project(F + distance * d, jacobians=True)
    ok = np.all(np.isfinite(uv), 1) & np.all(np.isfinite(G), (1, 2))
    return G[ok], q[ok]


def predict(model, stand, pose=None, sigma_px: float = 0.1, *, stand_sigma=None, fixed=(),
            grid: int = 48, suggest: int = 5, high_correlation: float = 0.9) -> dict:
    """Predicted single-shot calibration quality of ``stand`` for the nominal ``model`` at
    ``pose`` (``T_cam_stand``, default identity: a camera mounted in the fixture).

    ``stand_sigma``: the stand's point σ (m) if the target holds no ``point_cov``. ``fixed``:
    intrinsic names held fixed. Returns the ``raycal stand design --json`` object."""
    pose = np.zeros(6) if pose is None else np.asarray(pose, dtype=np.float64)
    if not sigma_px > 0:
        raise InputError("stand design: --sigma-px must be positive")
    X_all = np.asarray(stand.points, dtype=np.float64)
    R = so3.exp(pose[:3])
    # the markers the camera can measure: facing it, the whole disc inside the image
    from ..targets.visibility import visible_markers
    vis = visible_markers(model, stand, pose, whole=True)
    n_vis = int(vis.sum())
    names = list(model.names())
    free = np.array([n not in fixed for n in names])
    P = int(free.sum())
    if 2 * n_vis < P + 6:
        raise InputError(f"stand design: {n_vis} visible markers cannot determine {P} intrinsics "
                         "and the pose; add markers in the camera's field of view")
    A_int, A_pose, JX, uv = _jacobians(model, X_all[vis], pose)
    A = np.concatenate([A_int[:, :, free], A_pose], axis=-1)            # (K, 2, P+6)
    Cx = stand.extra.get("point_cov")
    Cx = (np.asarray(Cx, dtype=np.float64)[vis] if Cx is not None else
          (np.eye(3) * float(stand_sigma) ** 2)[None].repeat(n_vis, 0) if stand_sigma else None)
    C = np.eye(2)[None] * sigma_px ** 2 + (0 if Cx is None else np.einsum("kij,kjl,kml->kim", JX, Cx, JX))
    W = np.linalg.inv(C)
    Nmat = np.einsum("kai,kab,kbj->ij", A, W, A)
    try:
        cond = np.linalg.cond(Nmat)
        Q = np.linalg.inv(Nmat)
    except np.linalg.LinAlgError:
        raise InputError("stand design: the design matrix is singular; the stand cannot determine "
                         "these parameters") from None
    if not np.isfinite(cond) or cond > 1e15:
        raise InputError("stand design: the design matrix is singular (condition "
                         f"{cond:.1e}); the stand cannot determine these parameters")
    sd = np.sqrt(np.clip(np.diag(Q), 0, None))
    corr = Q / np.outer(sd, sd)
    pnames = [n for n, f in zip(names, free) if f] + ["rx", "ry", "rz", "tx", "ty", "tz"]
    high = [[pnames[i], pnames[j], float(corr[i, j])] for i in range(len(pnames))
            for j in range(i + 1, len(pnames)) if abs(corr[i, j]) >= high_correlation]
    # projection σ over the field of view (intrinsics only: the camera frame is the model's)
    G, qg = _fov_gradients(model, grid)
    G = G[:, :, free]
    Qi = Q[:P, :P]
    var = np.einsum("nap,pq,naq->n", G, Qi, G)            # tr Σ_uv per pixel
    sig = np.sqrt(np.clip(var, 0, None))
    out = {"visible": n_vis, "sigma_px": float(sigma_px),
           "param_sigma": {n: float(s) for n, s in zip(pnames[:P], sd[:P])},
           "pose_sigma": {"rotation_deg": np.degrees(sd[P:P + 3]).tolist(),
                          "translation_mm": (1e3 * sd[P + 3:]).tolist()},
           "projection_sigma_px": {"mean": float(sig.mean()), "max": float(sig.max()),
                                   "pixels": int(len(sig))},
           "correlation": {"names": pnames, "matrix": corr.tolist()},
           "high_correlations": high, "condition": float(cond)}
    # §6.2.1 distribution of the visible points about the principal point
    c = model.project(np.array([[0.0, 0.0, 1.0]]))[0]
    out["distribution"] = point_distribution(np.linalg.norm(uv - c, axis=1))
    # Eq 6.1 for the thesis's two stereo depth requirements at this camera's angular resolution
    # (pixels per degree at the principal point)
    d0 = model.backproject(np.array([c, c + [1.0, 0.0]]))[:, :3]
    ppd = 1.0 / np.degrees(np.arccos(np.clip(d0[0] @ d0[1] / np.linalg.norm(d0[0]) / np.linalg.norm(d0[1]), -1, 1)))
    req = [{"Z_m": Z, "dZ_m": dZ, "base_m": 0.12,
            "px": accuracy_requirement(Z, dZ, base=0.12, px_per_deg=ppd)} for Z, dZ in REQUIREMENTS]
    out["accuracy_requirement"] = {"px_per_deg": float(ppd), "cases": req,
                                   "met": bool(out["projection_sigma_px"]["mean"] <= min(r["px"] for r in req))}
    # Eq 6.10–6.11 for this stand's depth configuration (perspective reading, as 001 §6.2.3)
    Xc = X_all[vis] @ R.T + pose[3:]
    z = Xc[:, 2]
    if np.all(z > 0):
        f_px = float(np.median(np.linalg.norm(uv - c, axis=1) / np.maximum(
            np.linalg.norm(Xc[:, :2], axis=1) / z, 1e-9)))
        zf = float(z.max())
        h = float(z.max() - z.min())
        x1 = float(np.median(np.linalg.norm(Xc[z < z.min() + 0.25 * max(h, 1e-9), :2], axis=1)))
        if h > 0 and x1 > 0:
            e = depth_correlation(1e3 * zf, f_px, 1e3 * h, 1e3 * x1, sigma_px)
            out["depth_correlation"] = dict(e, z1_mm=1e3 * zf, c1_px=f_px, h_mm=1e3 * h, x1_mm=1e3 * x1)
    # where added points would help most: candidate points on the rays of a coarse pixel grid at
    # the stand's median distance; gain = reduction of the mean projection variance
    if suggest:
        M = np.zeros((P + 6, P + 6))
        M[:P, :P] = np.einsum("nap,naq->pq", G, G) / len(G)
        Gc, qc = _fov_gradients(model, 16, distance=float(np.median(np.linalg.norm(Xc, axis=1))))
        Lc = model.backproject(qc)
        dc = Lc[:, :3] / np.linalg.norm(Lc[:, :3], axis=1, keepdims=True)
        Pc_cam = dc * float(np.median(np.linalg.norm(Xc, axis=1)))
        Pc_stand = (Pc_cam - pose[3:]) @ R
        Ai, Ap, Jx, uvc = _jacobians(model, Pc_stand, pose)
        Ac = np.concatenate([Ai[:, :, free], Ap], axis=-1)
        Cc = np.eye(2)[None] * sigma_px ** 2
        if Cx is not None:
            Cc = Cc + np.einsum("kij,jl,kml->kim", Jx, Cx.mean(0), Jx)
        QA = np.einsum("pq,kaq->kpa", Q, Ac)                              # Q Aᵀ  (K, P+6, 2)
        S = Cc + np.einsum("kap,kpb->kab", Ac, QA)
        Si = np.linalg.inv(S)
        # Δ tr(M Q) = tr(M Q Aᵀ S⁻¹ A Q)
        T = np.einsum("kpa,kab,kqb->kpq", QA, Si, QA)
        gain = np.einsum("pq,kqp->k", M, T)
        base = float(np.trace(M @ Q))
        order = np.argsort(-gain)[:suggest]
        out["suggestions"] = [{"pixel": uvc[k].tolist(), "stand_point_m": Pc_stand[k].tolist(),
                               "variance_reduction": float(gain[k] / base)} for k in order]
    return out
