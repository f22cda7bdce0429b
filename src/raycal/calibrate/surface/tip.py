"""The tip of an axial ray field on the surface's grid: where the spline cannot follow it, and
the corners left out of the adjustment there (issue 12, the conic catadioptric camera).

A cone mirror's tip pixel looks sideways (θ ≈ 120°), so around the axis's image every azimuth
occurs within a few pixels: the ray field's derivatives grow like ``1/r`` with the distance
``r`` from that pixel, and a cubic spline of spacing ``h`` misses it by a relative error of order
``(h/r)⁴``. The earlier rule (a fixed mask of one control spacing, its corners still in the
adjustment) left corners whose start surface misses the rays it was fitted to by many noise σ.
Measured with the *true* rays fitted on the grid (30 views, seed 2, corners' pixels, RMS of the
miss in px; noise σ = 0.1 px per coordinate): on a 35 px grid 5.7 px at 30–60 px from the tip,
0.68 at 60–90, 0.25 at 90–120, 0.10 at 120–200, 0.05 at 200–300, 0.015 beyond; on a 57 px grid
still 0.47 px at 200–300 and 0.20 beyond 300 px. Such corners are not noise: the adjustment
bends the surface and the poses to absorb them.

Here the start surface is compared with the axial rays it was fitted to at every corner, the
difference measured in pixels (the board miss between the two rays at the fitted pose, mapped by
the axial field's local ``∂X/∂q``), and the mask radius is the smallest radius beyond which that
representation error stays within ``REPRESENTATION_FRACTION`` of the axial fit's RMS (a quarter
of the noise variance; 35 px grid above: 118 px, 9 % of the corners). The corners within it are
left out of the adjustment (the model has no rays there). Where no radius meets the rule (the
57 px grid) the grid is too coarse for the camera; that is reported, with the largest radius.
"""
from __future__ import annotations

import numpy as np

#: the start surface may miss its axial start at the corners beyond the mask by at most this
#: fraction of the axial fit's RMS: the representation error then adds at most a quarter of the
#: noise variance (a tenth, the grid's rule for parametric starts, is beyond a cubic spline's
#: reach near a cone's tip: on the truth itself, 34 px grid, it is not met within 6 spacings)
REPRESENTATION_FRACTION = 0.5
#: candidate mask radii in control spacings, from the fit's own mask (one spacing) up (the
#: smallest that satisfies the rule is taken)
RADII = tuple(np.arange(1.0, 6.01, 0.25))
#: pixel step of the finite-difference ``∂X/∂q``
FD_PX = 0.25


def _hits(L, R, t):
    """Board-plane hits ``(N, 2)`` of lines ``L (N, 6)`` for board poses ``R (N, 3, 3), t (N, 3)``
    (``X_cam = R X_b + t``, board plane ``z = 0``); NaN where the ray misses."""
    n = np.linalg.norm(L[:, :3], axis=1, keepdims=True)
    d, m = L[:, :3] / n, L[:, 3:] / n
    p = np.cross(d, m)
    RT = np.swapaxes(R, 1, 2)
    db = np.einsum("nij,nj->ni", RT, d)
    pb = np.einsum("nij,nj->ni", RT, p - t)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -pb[:, 2] / db[:, 2]
        X = pb[:, :2] + s[:, None] * db[:, :2]
    X[~(s > 0)] = np.nan
    return X


def representation_error(rays, surf, views, R, t):
    """Per corner (concatenated over ``views``), the pixel distance by which ``surf``'s ray
    misses ``rays``' ray on the board: ``|J_q⁻¹ (X_surf − X_rays)|`` with ``J_q = ∂X_rays/∂q``
    (finite differences). NaN where either ray misses its board."""
    q = np.concatenate([v[1] for v in views]).astype(float)
    view_of = np.repeat(np.arange(len(views)), [len(v[1]) for v in views])
    Rv, tv = np.asarray(R)[view_of], np.asarray(t)[view_of]
    Xa = _hits(rays.backproject(q), Rv, tv)
    Xs = _hits(surf.backproject(q), Rv, tv)
    J = np.stack([(_hits(rays.backproject(q + [FD_PX, 0.0]), Rv, tv) - Xa) / FD_PX,
                  (_hits(rays.backproject(q + [0.0, FD_PX]), Rv, tv) - Xa) / FD_PX], -1)
    e = np.full(len(q), np.nan)
    ok = np.all(np.isfinite(J), (1, 2)) & np.all(np.isfinite(Xs - Xa), 1)
    ok[ok] &= np.abs(np.linalg.det(J[ok])) > 1e-300
    e[ok] = np.linalg.norm(np.linalg.solve(J[ok], (Xs - Xa)[ok][..., None])[..., 0], axis=1)
    return e


def mask_radius(err, dist, spacing, rms):
    """The smallest of ``RADII`` (× ``spacing``) beyond which the RMS of the representation
    error ``err`` of the corners at distance ``dist`` from the tip is at most
    ``REPRESENTATION_FRACTION · rms``. Returns ``(radius px, info)``; when no candidate meets the
    rule the largest is returned and ``info["met"]`` is False (reported)."""
    tol = REPRESENTATION_FRACTION * float(rms)
    table = []
    chosen = None
    for k in RADII:
        rad = float(k * spacing)
        out = np.isfinite(err) & (dist >= rad)
        miss = int(np.sum(~np.isfinite(err) & (dist >= rad)))
        e = float(np.sqrt(np.mean(err[out] ** 2))) if out.any() else 0.0
        table.append({"radius_px": rad, "rms_px": e, "corners_outside": int(out.sum()),
                      "missing": miss})
        if chosen is None and e <= tol:
            chosen = table[-1]
            break
    met = chosen is not None
    chosen = chosen or table[-1]
    return chosen["radius_px"], {"tolerance_px": tol, "met": met, "scan": table,
                                 "representation_rms_px": chosen["rms_px"],
                                 "corners_masked": int(np.sum(dist < chosen["radius_px"]))}


def keep_outside(views, centre, radius):
    """``views`` without the corners within ``radius`` px of ``centre``, and per view the
    boolean of the corners kept (to expand an adjustment's per-corner output back)."""
    out, keeps = [], []
    for X, q, C in views:
        k = np.hypot(*(np.asarray(q, float) - centre).T) >= radius
        out.append((X[k], q[k], None if C is None else C[k]))
        keeps.append(k)
    return out, keeps


def expand(out, keeps, prob=None, views=None):
    """An adjustment of the kept corners with per-corner residuals (NaN) and inliers (False)
    restored at the left-out corners (marked in ``out.left_out``), so that it lines up with the
    full ``views``; ``prob``'s
    whitening (``Wpx``, used when candidates are compared over every corner) is likewise
    extended to the full views' corners (their ``cov_px``)."""
    res, inl = [], []
    for r, i, k in zip(out.residuals, out.inliers, keeps):
        rr = np.full((len(k), 2), np.nan)
        ii = np.zeros(len(k), bool)
        rr[k], ii[k] = r, i
        res.append(rr)
        inl.append(ii)
    out.residuals, out.inliers = res, inl
    out.left_out = [~np.asarray(k, bool) for k in keeps]
    if prob is not None and prob.Wpx is not None and views is not None:
        prob.Wpx = np.linalg.inv(np.linalg.cholesky(np.concatenate([v[2] for v in views])))
    return out


__all__ = ["representation_error", "mask_radius", "keep_outside", "expand"]
