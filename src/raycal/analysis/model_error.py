"""Is this model good enough for this lens? A test of the residual field for systematic structure.

A camera model that fits leaves residuals that are noise: their mean is zero everywhere in the
image. A model that cannot represent the lens leaves a smooth error field — the same at the same
image position in every view. The residuals of all views are pooled in cells of the image
(``grid`` cells; cells with fewer than ``min_count`` points are left out) and the test asks
whether per-cell mean offsets explain them better than noise allows.

**Of a calibration** (a result with its model and poses): the alternative hypothesis adds one
constant pixel offset ``δ_c`` per cell to the adjustment (Baarda's test of additional
parameters, :func:`raycal.solver.redundancy.offset_test`). With whitened residuals ``e``, the
offsets' design ``C`` and the residual cofactor ``Q = I − J N⁻¹ Jᵀ`` of the fit,
``T = (Cᵀe)ᵀ (CᵀQC)⁺ (Cᵀe)`` is the drop in the residual sum of squares the offsets would bring,
and under the null hypothesis (model right, Gaussian noise independent between points)

* ``T ~ χ²(q)`` when the covariances are given and the fit's variance factor accepts them,
* ``F = (T/q) / ((Ω − T)/(f − q)) ~ F(q, f − q)`` otherwise (``Ω`` the residual sum of
  squares, ``f`` the redundancy),

exactly in the linearised model. ``q = rank(CᵀQC)``: the degrees of freedom the fit's own
parameters absorb (a common offset is a principal-point shift; poses absorb smooth per-view
patterns) are not counted, and ``CᵀQC`` carries the correlations the fit induces between the
residuals of neighbouring points (they share the pose and the intrinsics). A plain analysis of
variance of the cell means ignores both and is conservative (fewer rejections than α for a model
that fits, and less power; tests/test_model_error.py measures both). The detection noise itself is
assumed independent between points (the observation format has no cross-point covariance):
corner errors correlated between neighbours would read as systematic error — ``per_view=True``
puts such an error, estimated per view, into the stochastic model of the test
(:mod:`raycal.calibrate.view_variance`); a per-view board flex estimated by the calibration
(:mod:`raycal.calibrate.flex`) is counted among its unknowns, like the target-point corrections.

**With adjusted target points** (the calibration estimated corrections ``δ_j`` of the board's
points with their prior ``N(0, Σ_X)``: :mod:`raycal.calibrate.warp`,
``result.target_adjustment``) the test is of that same adjustment: the residuals of the
corrected points, the corrections among the unknowns and their priors among the observations,
so the degrees of freedom the corrections take are counted (the nominal board at the adjusted
solution would read the corrections as a residual field; the adjusted points swapped in
without their unknowns would not count what they absorb). The pixels and the priors are two
groups of observations with variance factors of their own (the target σ's estimate makes the
priors' 1 and keeps the pixel covariances as given): ``Ω``, ``f`` and the χ² check above are the
pixel group's — its square sum and its redundancy, the priors' redundancy numbers taken out —
since the offsets compete with the pixel noise.

**Of bare residuals** (no model or poses: e.g. noise alone) it is that one-way ANOVA,
``F = [Σ_c n_c |m̄_c|² / (2C)] / [Σ_i |r_i − m̄_c(i)|² / (2(N − C))] ~ F(2C, 2(N − C))``
(``Σ_c n_c |m̄_c|² ~ χ²(2C)`` with covariances given).

``systematic_px`` estimates the per-point RMS of the systematic field in pixels — the part of
``T`` beyond what noise contributes (``q σ̂²``), per point — so the verdict reads "this model
leaves about X px of systematic error here".
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

ALPHA = 0.05


def _whiten(r, cov):
    if cov is None:
        return r
    L = np.linalg.cholesky(cov)
    return np.linalg.solve(L, r[..., None])[..., 0]


def model_error(result, alpha: float = ALPHA, grid=(8, 6), min_count: int = 5,
                per_view: bool = False) -> dict:
    """The model-error test of a :class:`~raycal.calibrate.result.CalibrationResult` (inlier
    residuals of every used view): ``{"p_value", "systematic_px", "verdict": "fits" |
    "systematic", "F", "dof", "cells", "points"}``. ``per_view``: with a per-view smooth error
    (corner errors correlated between neighbours of a view) in the stochastic model where the
    data keep it (generalised least squares, :func:`raycal.calibrate.view_variance.model_error_gls`;
    ``cov_px`` data only)."""
    if per_view:
        from ..calibrate.view_variance import model_error_gls
        return model_error_gls(result, image_cells, alpha, grid, min_count)
    obs = result.observations
    if obs is None:
        raise InputError("model-error test: the calibration result carries no observations")
    w, h = obs.image_size
    q, r, rw, tr = [], [], [], []
    known = all(v.cov_px is not None for v in obs.views)
    for v, res, inl in zip(obs.views, result.residuals, result.inliers):
        ok = np.asarray(inl, bool) & np.all(np.isfinite(res), axis=1)
        if not ok.any():
            continue
        q.append(np.asarray(v.pixels)[ok])
        r.append(res[ok])
        rw.append(_whiten(res[ok], None if v.cov_px is None else np.asarray(v.cov_px)[ok]))
        tr.append(np.zeros(ok.sum()) if v.cov_px is None else np.trace(np.asarray(v.cov_px)[ok], axis1=1, axis2=2))
    if not q:
        raise InputError("model-error test: no residuals to test")
    q, r, rw, tr = np.concatenate(q), np.concatenate(r), np.concatenate(rw), np.concatenate(tr)
    gx, gy = grid
    cell = image_cells(q, (w, h), grid)
    counts = np.bincount(cell, minlength=gx * gy)
    keep = counts[cell] >= min_count
    cell, r, rw, tr = cell[keep], r[keep], rw[keep], tr[keep]
    used = np.unique(cell)
    C, N = len(used), len(cell)
    if C < 2 or N - C < 2:
        raise InputError(f"model-error test: too few points per image cell ({N} points in {C} "
                         f"cells of ≥ {min_count}); the test needs observations over the image")
    idx = np.searchsorted(used, cell)
    n_c = np.bincount(idx).astype(float)
    nested = _nested(result, grid, min_count, alpha)
    if nested is not None and "no_power" not in nested:
        return nested

    def sums(x):
        m = np.stack([np.bincount(idx, x[:, k]) for k in range(2)], -1) / n_c[:, None]
        return float(np.sum(n_c[:, None] * m ** 2)), float(np.sum((x - m[idx]) ** 2))
    ssb, ssw = sums(rw)
    d1, d2 = 2 * C, 2 * (N - C)
    from scipy.stats import chi2, f as fdist
    if known:          # whitened by the given covariances: the noise level is known, χ²(2C)
        F = ssb / d1
        p = float(chi2.sf(ssb, d1))
    else:              # the within-cell scatter estimates it: F(2C, 2(N − C))
        F = (ssb / d1) / (ssw / d2) if ssw > 0 else np.inf
        p = float(fdist.sf(F, d1, d2)) if np.isfinite(F) else 0.0
    ssb_px, ssw_px = sums(r)
    # what noise alone puts into the between-cell sum: Σ_c mean tr Σ_i over the cell (known
    # covariances), else 2C × the within-cell variance per coordinate
    noise_b = float(np.sum(np.bincount(idx, tr) / n_c)) if known else d1 * ssw_px / d2
    systematic = float(np.sqrt(max(0.0, ssb_px - noise_b) / N))
    if nested is not None and p >= alpha:
        raise _no_power(result.model, *nested["no_power"])
    return {"p_value": p, "systematic_px": systematic,
            "verdict": "fits" if p >= alpha else "systematic", "F": float(F), "dof": [d1, d2],
            "cells": C, "points": N, "alpha": alpha, "method": "anova"}


def image_cells(q, image_size, grid):
    """The cell index (row-major over ``grid = (gx, gy)`` equal cells of the image) of each
    pixel ``q (N, 2)``; pixels beyond the border go to the border cells."""
    w, h = image_size
    gx, gy = grid
    cx = np.clip((q[:, 0] + 0.5) / w * gx, 0, gx - 1e-9).astype(int)
    cy = np.clip((q[:, 1] + 0.5) / h * gy, 0, gy - 1e-9).astype(int)
    return cy * gx + cx


def _problem(model, obs, data, act, free):
    """The calibration's reprojection problem at its solution: ``(problem, g, free)``; with the
    board warp it estimated (``metadata["warp"]``) the warp problem, its sags among the estimated
    parameters (the residuals are of the warped board, the warp's freedom is not counted)."""
    from ..calibrate.problem import ReprojectionProblem
    from ..calibrate.warp import WarpProblem, warp_layout
    from ..targets.warp import N_PARAMS
    from ..calibrate.flex import flex_problem
    fp = flex_problem(model, obs, act, free)
    if fp is not None:           # the per-view deformation it estimated (its unknowns counted)
        return fp
    g = np.asarray(model.params, float)
    warp = (getattr(model, "metadata", None) or {}).get("warp") or {}
    est = {t for t, w in warp.items() if w.get("estimated")}
    if not est:
        return ReprojectionProblem(model, data), g, free
    offsets, per_view = warp_layout(obs, act)
    w = np.zeros(N_PARAMS * len(offsets))
    fw = np.zeros(len(w), bool)
    for t, off in offsets.items():
        if t in est:
            w[off:off + N_PARAMS] = 1e-3 * np.asarray(warp[t]["sag_mm"], float)
            fw[off:off + N_PARAMS] = True
    return (WarpProblem(model, data, per_view, len(w)), np.concatenate([g, w]),
            np.concatenate([free, fw]))


def _adjusted_offset_test(adj, groups, n_groups):
    """:func:`~raycal.solver.redundancy.offset_test` on the target-point adjustment the
    calibration solved (:class:`raycal.calibrate.warp.TargetAdjustment`): the point corrections
    are unknowns (the problem's blocks) and their priors pseudo-observations, so the test is of
    the same estimation problem — residuals of the corrected points, the corrections' degrees
    of freedom counted. A cell's offset acts on the pixel rows of its points (``groups`` per
    view and point), not on the priors; the priors' zero pad rows are not observations. Also
    returns the prior group's square sum ``omega_prior`` and redundancy ``r_prior`` (the sum
    of its rows' redundancy numbers, :func:`~raycal.solver.redundancy.hat_blocks`): the two
    groups have variance factors of their own (the target σ's variance-component estimate sets
    the priors' to 1 and keeps the pixel covariances as given)."""
    from ..solver.redundancy import hat_blocks, offset_test
    prob = adj.problem
    rg = np.full(prob.n_rows, -1)
    rg[prob.obs_row] = [groups[v][k] for v, k in zip(prob.o_view, prob.o_k)]
    ends = prob.start + prob.sizes
    bg = [rg[a:b] for a, b in zip(prob.start, ends)]
    masks = [np.ones(int(k), bool) for k in prob.sizes]
    act = np.ones(prob.n_blocks, bool)
    t = offset_test(prob, adj.g, adj.delta, act, masks, adj.free, bg, n_groups)
    t["n_obs"] -= prob.n_pad
    prior = np.ones(prob.n_rows, bool)
    prior[prob.obs_row] = False
    hb = hat_blocks(prob, adj.g, adj.delta, act, masks, adj.free)
    h = np.concatenate([hb[b][0] for b in range(prob.n_blocks)])
    e = np.concatenate([hb[b][1] for b in range(prob.n_blocks)])
    if not (np.all(np.isfinite(h[prior])) and np.all(np.isfinite(e[prior]))):
        raise ValueError("the target-point priors' redundancy is not finite")
    t["r_prior"] = float(np.sum(2.0 - np.trace(h[prior], axis1=1, axis2=2))) - prob.n_pad
    t["omega_prior"] = float(np.sum(e[prior] ** 2))
    return t


def _no_power(model, qd, f):
    """The error of a test without power: the fit absorbs the offsets or leaves no redundancy
    (raised where the fallback analysis of variance does not reject: its acceptance would be
    read as "fits")."""
    return InputError(f"model-error test: the {model.kind} fit leaves no redundancy to test "
                      f"per-cell offsets against ({qd} testable offsets, redundancy {f}): its "
                      "own parameters absorb them; the test cannot tell a systematic error "
                      "here (more views, or a coarser grid)")


def _nested(result, grid, min_count, alpha):
    """The test of per-cell offsets as additional parameters of the calibration (module
    docstring); ``None`` when the result has no model and poses to linearise at."""
    from scipy.stats import chi2, f as fdist
    from ..solver.redundancy import offset_test
    model = getattr(result, "model", None)
    poses = getattr(result, "poses", None)
    if model is None or poses is None or not hasattr(model, "params"):
        return None
    obs = result.observations
    poses = np.asarray(poses, float)
    act = np.all(np.isfinite(poses), 1)
    masks = [np.asarray(m, bool) & np.all(np.isfinite(r), 1) & a
             for m, r, a in zip(result.inliers, result.residuals, act)]
    act &= np.array([m.sum() > 0 for m in masks])
    if not act.any():
        return None
    cells = [image_cells(np.asarray(v.pixels, float), obs.image_size, grid) for v in obs.views]
    allc = np.concatenate([c[m] for c, m in zip(cells, masks)])
    counts = np.bincount(allc, minlength=grid[0] * grid[1])
    used = np.flatnonzero(counts >= min_count)
    lut = np.full(grid[0] * grid[1], -1)
    lut[used] = np.arange(len(used))
    groups = [lut[c] for c in cells]
    adj = getattr(result, "target_adjustment", None)
    try:
        if adj is not None:
            t = _adjusted_offset_test(adj, groups, len(used))
        else:
            data = [(obs.object_points(v), np.asarray(v.pixels, float), v.cov_px) for v in obs.views]
            cov = model.covariance
            free = (np.ones(model.n_params, bool) if cov is None
                    else ~(np.diag(np.asarray(cov, float)) == 0.0))
            prob, g, free = _problem(model, obs, data, act, free)
            t = offset_test(prob, g, poses, act, masks, free, groups, len(used))
    except (NotImplementedError, TypeError, ValueError, np.linalg.LinAlgError):
        return None
    T, qd, f = t["T"], t["q"], t["n_obs"] - t["n_unknowns"]
    N = int(sum(int((m & (g >= 0)).sum()) for m, g in zip(masks, groups)))
    if qd < 1 or f - qd < 2:
        # the fit's own parameters absorb the per-cell offsets (or leave no redundancy beside
        # them): this test has no power. The analysis of variance of the residuals' cell means
        # ignores what the fit absorbs: its rejection stands (conservative), its "fits" does not
        return {"no_power": (qd, f)}
    known = all(v.cov_px is not None for v in obs.views)
    omega, priors_ok = t["omega"], True
    if "r_prior" in t:
        # adjusted target points: the offsets compete with the pixels' noise, whose variance
        # factor is the pixel group's own (square sum and redundancy without the priors'); a
        # factor pooled with the priors' (1 by the target σ's estimate) would take pixel
        # covariances that are too small for a systematic error
        omega -= t["omega_prior"]
        f = f - t["r_prior"]
        rp = max(t["r_prior"], 1.0)
        priors_ok = abs(t["omega_prior"] / rp - 1.0) <= 4.0 * np.sqrt(2.0 / rp)
        if f - qd < 2:
            return {"no_power": (qd, f)}
    s2_alt = max(omega - T, 0.0) / (f - qd)                 # σ̂² with the offsets in the model
    if known and priors_ok and abs(omega / f - 1.0) <= 4.0 * np.sqrt(2.0 / f):
        stat, p, dof, s2 = T / qd, float(chi2.sf(T, qd)), [qd], 1.0
        method = "chi2"
    else:
        stat = (T / qd) / s2_alt if s2_alt > 0 else np.inf
        p = float(fdist.sf(stat, qd, f - qd)) if np.isfinite(stat) else 0.0
        dof, s2, method = [qd, int(round(f - qd))], s2_alt, "nested-F"
    # in pixels: whitened units × the points' mean σ per coordinate (px when no covariances)
    px2 = 1.0
    if known:
        tr = np.concatenate([np.trace(np.asarray(v.cov_px)[m], axis1=1, axis2=2)
                             for v, m in zip(obs.views, masks) if m.any()])
        px2 = float(np.mean(tr) / 2.0)
    systematic = float(np.sqrt(max(0.0, T - qd * s2) * px2 / max(N, 1)))
    return {"p_value": p, "systematic_px": systematic,
            "verdict": "fits" if p >= alpha else "systematic", "F": float(stat), "dof": dof,
            "cells": int(len(used)), "points": N, "alpha": alpha, "method": method}
