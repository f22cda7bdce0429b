"""Is the calibration problem well posed, and did the fit fit? (checked before and after solving)

* :func:`check_view_geometry` — a view whose target points are coincident, collinear or fewer
  than 4 distinct ones cannot fix a pose (a line leaves the rotation about it free): refused
  before any solving, naming the view's image.
* :func:`detection_scatter` — the corners' own scatter, measured without any camera model: each
  point is predicted by a local quadratic map (board coordinates → pixels) fitted to its nearest
  neighbours on the target; the leave-in residuals, corrected by their hat-matrix diagonal
  ``r / √(1 − h)``, estimate the noise per coordinate (a robust, median-based figure). Any
  smooth camera maps a small patch of a board by an almost quadratic map, so this is the noise
  plus at most a small misfit of the local map — an upper bound on what a good model may leave.
* :func:`fit_failure` — the reason a finished fit is clearly broken, or ``None``.

Why a ratio and not a χ² test of σ̂0: with thousands of points a χ² test rejects any model error,
however small (that is the "systematic" verdict, not a broken fit); "clearly broken" needs a
tolerance on the misfit, so the bound is on RMS / noise (:data:`MAX_NOISE_RATIO`). The noise is
the measured scatter, or the σ the given covariances state where that is larger (a pessimistic
claim only loosens the bound); the stated σ alone is not trusted to tighten it, since detector
covariances can be far too small (σ̂0 ≈ 100 on real images, issue 11).
"""
from __future__ import annotations

import numpy as np

#: refuse a fit that leaves more than this fraction of the points unexplained (rejected as
#: outliers, unprojectable, or in rejected views): the model describes too little of the data
MAX_REJECTED_FRACTION = 0.20
#: refuse a fit whose per-coordinate RMS exceeds this multiple of the detections' noise: its
#: residuals are then ≥ 99 % model misfit (misfit² = RMS² − σ²), not measurement noise
MAX_NOISE_RATIO = 10.0
#: refuse a fit whose per-point RMS exceeds this fraction of the image diagonal whatever the noise
#: (a sanity bound for data without a usable noise reference: no working camera model is that far off)
MAX_RMS_DIAGONAL = 0.01
#: neighbours of the local quadratic map (6 coefficients per coordinate; 2× the unknowns)
LOCAL_NEIGHBOURS = 12
#: distinct points closer than this fraction of the target's extent coincide
COINCIDENT_REL = 1e-9


def check_view_geometry(obs, used) -> None:
    """Raise :class:`~raycal.errors.DegenerateError` naming the first used view whose target
    points are coincident or collinear (fewer than 4 distinct points off one line)."""
    from ..errors import DegenerateError
    passed = set()          # point sets already checked (the views of one board share theirs)
    for i in np.flatnonzero(used):
        v = obs.views[i]
        X = obs.object_points(v)
        key = (X.shape, X.tobytes())
        if key in passed:
            continue
        ext = float(np.max(np.ptp(X, axis=0))) if len(X) else 0.0
        tol = COINCIDENT_REL * max(ext, 1e-300)
        where = f"view {i} ({v.image})"
        if ext == 0.0:
            raise DegenerateError(f"{where}: all {len(X)} target points coincide; a pose needs "
                                  "at least 4 distinct points not on one line — fix the target "
                                  "definition or remove the view")
        D = np.linalg.norm(X[:, None] - X[None], axis=-1)
        np.fill_diagonal(D, np.inf)
        a, b = np.unravel_index(np.argmin(D), D.shape)
        if len(X) > 1 and D[a, b] <= tol:
            raise DegenerateError(f"{where}: target points {int(v.ids[a])} and {int(v.ids[b])} "
                                  "coincide; every id must name a distinct point — fix the "
                                  "target definition")
        if len(X) < 4:
            raise DegenerateError(f"{where}: only {len(X)} target points; a pose needs at least "
                                  "4 points not on one line — remove the view")
        s = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)    # all distinct now
        if s[1] <= COINCIDENT_REL * s[0]:
            raise DegenerateError(f"{where}: its {len(X)} target points lie on one "
                                  "line; a pose needs at least 4 points not on one line — use a "
                                  "2-D target or remove the view")
        passed.add(key)


def _quadratic_terms(d):
    cols = [np.ones(d.shape[:-1])]
    D = d.shape[-1]
    for a in range(D):
        cols.append(d[..., a])
    for a in range(D):
        for b in range(a, D):
            cols.append(d[..., a] * d[..., b])
    return np.stack(cols, -1)


def _local_fits(P, K):
    """``(nb (n, K), pinv (n, t, K))`` of the local quadratic maps at target points ``P``: each
    point's ``K`` nearest (itself first) and the pseudo-inverse of its quadratic design
    (``None`` where the SVD fails)."""
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    nb = np.argsort(D, axis=1, kind="stable")[:, :K]
    nb[:, 0] = np.arange(len(P))            # the point itself first (ties at distance 0)
    d = P[nb] - P[:, None]
    s = np.maximum(np.abs(d).max(axis=(1, 2)), 1e-300)
    A = _quadratic_terms(d / s[:, None, None])           # (n, K, t)
    try:
        return nb, np.linalg.pinv(A)                     # (n, t, K)
    except np.linalg.LinAlgError:
        return nb, None


def detection_scatter(obs, views=None) -> float:
    """Robust per-coordinate noise σ (px) of the detections from local quadratic maps, or NaN if
    no view has enough points (:data:`LOCAL_NEIGHBOURS`, 20 for a 3-D target)."""
    from .init import plane_frame
    z = []
    # the neighbourhoods and the local fits' pseudo-inverses depend on the target points only:
    # views of the same point set (every full board) share them — computed once, the same bits
    local = {}
    for i in (range(len(obs.views)) if views is None else views):
        v = obs.views[i]
        X = obs.object_points(v)
        q = np.asarray(v.pixels, float)
        pf = plane_frame(X) if len(X) >= 3 else None
        P = pf[2] if pf is not None else X
        K = LOCAL_NEIGHBOURS if P.shape[1] == 2 else 20
        if len(q) < K:
            continue
        key = (P.shape, P.tobytes())
        if key not in local:
            local[key] = _local_fits(P, K)
        nb, Ainv = local[key]
        if Ainv is None:
            continue
        c = Ainv @ q[nb]                                     # (n, t, 2): value at d = 0 is c[:, 0]
        h = Ainv[:, 0, 0]                                    # hat diagonal of the point itself
        ok = (h < 1.0 - 1e-6) & np.all(np.isfinite(c[:, 0]), axis=1)
        r = (q - c[:, 0])[ok] / np.sqrt(1.0 - h[ok])[:, None]
        z.append(r.ravel())
    if not z:
        return float("nan")
    z = np.concatenate(z)
    # median absolute deviation of a zero-mean Gaussian coordinate: 0.6745 σ
    return float(np.median(np.abs(z)) / 0.6744897501960817)


def fit_failure(*, rms_px, n_points, n_all, image_size, sigma_ref=float("nan"),
                sigma0=float("nan"), sigma_known=False) -> str | None:
    """Why a fit is clearly broken (one line), or ``None``.

    ``rms_px``: per-point RMS of the inliers; ``n_points``/``n_all``: inliers / all points;
    ``sigma_ref``: the detections' scatter per coordinate (:func:`detection_scatter`);
    ``sigma0``: σ̂ of unit weight when the points carry covariances (``sigma_known``)."""
    if n_all == 0 or n_points == 0:
        return "no point is explained by the fit"
    lost = 1.0 - n_points / n_all
    if lost > MAX_REJECTED_FRACTION:
        return (f"{n_all - n_points} of {n_all} points ({100 * lost:.0f} %) are rejected or "
                f"unprojectable (limit {100 * MAX_REJECTED_FRACTION:.0f} %)")
    diag = float(np.hypot(*image_size))
    if rms_px > MAX_RMS_DIAGONAL * diag:
        return (f"RMS {rms_px:.3g} px exceeds {100 * MAX_RMS_DIAGONAL:.0f} % of the image "
                f"diagonal ({diag:.0f} px)")
    per_coord = rms_px / np.sqrt(2.0)
    ref = sigma_ref
    if sigma_known and np.isfinite(sigma0) and sigma0 > 0:
        # the noise the given covariances state is per_coord / σ̂0; a stated σ larger than the
        # measured scatter is the user's (pessimistic) claim and only loosens the bound
        stated = per_coord / sigma0
        ref = stated if not np.isfinite(ref) else max(ref, stated)
    if np.isfinite(ref) and ref > 0 and per_coord > MAX_NOISE_RATIO * ref:
        return (f"RMS {per_coord:.3g} px per coordinate is {per_coord / ref:.0f}× the "
                f"detections' own scatter ({ref:.3g} px; limit {MAX_NOISE_RATIO:.0f}×)")
    return None
