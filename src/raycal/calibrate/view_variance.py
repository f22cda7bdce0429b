"""A per-view smooth error in the stochastic model of a weighted calibration and of its
model-error test (generalised least squares; issue 11).

The residuals of hand-held boards carry a smooth error of their own in every view (a few
hundredths of a pixel on the OpenCV left images): it does not repeat between views (the
split-half correlation of the cell means is ≈ 0), so it is no error of the camera model, but
corner errors correlated between neighbours read as a systematic error in a test that takes
the points as independent (:mod:`raycal.analysis.model_error`). Modelled as parameters — a
board shape per view — it is not taken by the out-of-plane flex (:mod:`.flex`), and an in-plane
field of each view that does take it takes the views' perspective with it, which is what
determines the focal length (BENCHMARKS.md section ``flex11``). Here it is a variance
component instead, beside the detector's covariances:

``C = C_det + σ_X² J_X J_Xᵀ + σ_W² K_W(ℓ)``, ``K_W`` the Wendland field of
:mod:`.image_variance` between corners *of the same view* within ``ℓ`` (2, 4 or 8 corner
spacings, the best), ``C_det`` as given (coefficient 1). The components are estimated by REML
(:func:`.image_variance.reml`) *beside* a field shared by the views and a white per-corner
excess, so that a camera-model error goes to the shared field, not to the per-view one; only
the per-view component (and the board's) enters ``C``, and only where the likelihood-ratio test
keeps it (χ², 1 dof, :data:`ALPHA`). The excess and the shared field stay out of ``C``: they
are what σ̂0 and the test are to show. Where the calibration put an image-fixed field into its
stochastic model (``--image-fixed``, :mod:`.image_variance`) it is re-estimated beside them and
kept in ``C``.

The test (:func:`model_error_gls`) is the model-error test's offset test in that stochastic
model: with ``P = C⁻¹ − C⁻¹J (JᵀC⁻¹J)⁻¹ JᵀC⁻¹`` (``J``: free intrinsics and poses, linearised at
the solution), the cells' offset design ``D``, ``T = (DᵀPy)ᵀ (DᵀPD)⁺ (DᵀPy)``, ``q = rank DᵀPD``,
``Ω = yᵀPy``, ``f = n − u`` and ``F = (T/q) / ((Ω − T)/(f − q)) ~ F(q, f − q)``; σ̂0 = ``√(Ω/f)``.
The estimate itself is the calibration's (its block-diagonal weights give an unbiased one).
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from . import image_variance as iv

#: level of the likelihood-ratio test that puts the per-view component into the model (that of
#: the image-fixed field and the target-point σ)
ALPHA = 1e-3
#: support radii of the per-view component profiled, in corner spacings: beyond
#: :data:`.image_variance.SMOOTH_FRACTIONS` up to a board's whole extent (a view's own error
#: can be as wide as its board)
LENGTH_FRACTIONS = (2.0, 4.0, 8.0)


def _cells(lin, image_size, grid, min_count, image_cells):
    c = image_cells(lin.q, image_size, grid)
    counts = np.bincount(c, minlength=grid[0] * grid[1])
    used = np.flatnonzero(counts >= min_count)
    lut = np.full(grid[0] * grid[1], -1)
    lut[used] = np.arange(len(used))
    return lut[c], len(used)


def per_view_component(result, free=None):
    """The REML decomposition behind the stochastic model (module): ``(lin, C, report)`` with
    ``C`` the dense covariance of the test and σ̂0, and the report (components' σ, the
    likelihood-ratio p of the per-view component, its support ``ℓ``, whether it is in ``C``)."""
    from scipy import sparse
    from scipy.special import chdtrc
    lin = iv.Linearised(result, free)
    n, u = lin.J.shape
    if n > iv.MAX_OBSERVATIONS:
        raise InputError(f"per-view variance: {n} observations exceed the dense estimator's "
                         f"{iv.MAX_OBSERVATIONS}")
    V0 = iv._det_matrix(lin)
    VE = sparse.identity(n, format="csr")
    VX = iv.board_matrix(lin)
    # the image-fixed field where the calibration put it into its stochastic model
    # (--image-fixed, .image_variance): re-estimated here beside the others, and kept in C
    imf = (getattr(result.model, "metadata", None) or {}).get("image_fixed") or {}
    extra = [iv.field_matrix(lin.q, float(imf["length_px"]))[0]] if imf.get("determined") else []
    best = None
    for ell in [f * lin.spacing for f in LENGTH_FRACTIONS]:
        VS, _ = iv.field_matrix(lin.q, ell)
        VW, _ = iv.field_matrix(lin.q, ell, lin.view)
        th, cov, ll, _ = iv.reml(lin.y, lin.J, V0, [VE, VX, VS, VW] + extra)
        th0, _, ll0, _ = iv.reml(lin.y, lin.J, V0, [VE, VX, VS] + extra,
                                 theta0=list(th[:3]) + list(th[4:]))
        if best is None or ll > best["ll"]:
            best = dict(ell=ell, th=th, cov=cov, ll=ll, ll0=ll0, th0=th0, VW=VW)
    lr = max(2.0 * (best["ll"] - best["ll0"]), 0.0)
    p = float(chdtrc(1, lr))
    th = best["th"]
    on = p < ALPHA and th[3] > 0
    C = V0 + th[1] * VX + (th[3] * best["VW"] if on else 0.0 * VX)
    if extra:
        C = C + th[4] * extra[0]
    rep = {"in_model": bool(on), "alpha": ALPHA, "p_value": p, "lr": lr,
           "length_px": best["ell"], "spacing_px": lin.spacing,
           "per_view_sigma_px": math.sqrt(max(th[3], 0.0)),
           "per_view_sigma_sd_px": (math.sqrt(max(best["cov"][3, 3], 0.0)) / (2 * math.sqrt(th[3]))
                                    if th[3] > 0 else None),
           "shared_sigma_px": math.sqrt(max(th[2], 0.0)),
           "excess_sigma_px": math.sqrt(max(th[0], 0.0)),
           "board_sigma_mm": math.sqrt(max(th[1], 0.0)), "observations": n, "unknowns": u,
           "image_fixed_sigma_px": math.sqrt(max(th[4], 0.0)) if extra else None}
    return lin, C.toarray(), rep


def model_error_gls(result, image_cells, alpha=0.05, grid=(8, 6), min_count=5, free=None) -> dict:
    """The model-error test with the per-view smooth component in the stochastic model (module):
    ``{"p_value", "verdict", "F", "dof", "sigma0", "systematic_px", "cells", "points",
    "method": "gls-F", "per_view": report}``; ``image_cells(q, image_size, grid)``: the cell
    of each pixel (:func:`raycal.analysis.model_error.image_cells`, the test's own cells)."""
    from scipy.stats import f as fdist
    obs = result.observations
    if obs is None:
        raise InputError("model-error test: the calibration result carries no observations")
    if ((getattr(result.model, "metadata", None) or {}).get("flex") or {}).get("estimated"):
        raise InputError("model-error test with the per-view component: it linearises on the "
                         "nominal board, and this calibration estimated a per-view flex; "
                         "calibrate without --flex (the component takes a per-view error)")
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1, user_api="blas"):
        lin, C, rep = per_view_component(result, free)
        grp, ng = _cells(lin, obs.image_size, grid, min_count, image_cells)
        n, u = lin.J.shape
        P, Py, _, _ = iv._reml_terms(C, lin.J, lin.y)
        rows = np.flatnonzero(grp >= 0)
        D = np.zeros((n, 2 * ng))
        D[2 * rows, 2 * grp[rows]] = 1.0
        D[2 * rows + 1, 2 * grp[rows] + 1] = 1.0
        w = D.T @ Py
        M = D.T @ (P @ D)
        ev, U = np.linalg.eigh(M)
        keep = ev > 1e-9 * ev.max()
        q = int(keep.sum())
        T = float(np.sum((U[:, keep].T @ w) ** 2 / ev[keep]))
        omega = float(lin.y @ Py)
    f = n - u
    if q < 1 or f - q < 2:
        raise InputError(f"model-error test: the fit leaves no redundancy to test per-cell "
                         f"offsets against ({q} testable offsets, redundancy {f})")
    F = (T / q) / (max(omega - T, 1e-300) / (f - q))
    pv = float(fdist.sf(F, q, f - q))
    s2 = max(omega - T, 0.0) / (f - q)
    px2 = float(np.mean(np.trace(lin.cdet, axis1=1, axis2=2)) / 2.0)
    return {"p_value": pv, "verdict": "fits" if pv >= alpha else "systematic", "F": float(F),
            "dof": [q, int(f - q)], "sigma0": math.sqrt(omega / f),
            "systematic_px": math.sqrt(max(0.0, T - q * s2) * px2 / len(rows)),
            "cells": int(ng), "points": int(len(rows)), "alpha": alpha, "method": "gls-F",
            "per_view": rep}
