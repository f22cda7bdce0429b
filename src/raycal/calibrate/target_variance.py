"""The target points' σ estimated from the calibration data when the target does not state it.

A printed board's points are off their nominal positions (printer, paper, mounting) by an error
that is the *same* in every view of the board; the detector's pixel covariances cannot show it.
When the target states no point accuracy, this module decides from the data whether such an
error is present and, if so, estimates its σ by variance-component estimation (Förstner 1979;
Helmert), so that the target-point adjustment of :mod:`.warp` carries it:

1. **Test** (:func:`point_repeat_test`): do the residuals repeat at the same target point in
   every view? Per target point, the correction ``δ̂_j`` that best explains its residuals in all
   views (whitened by the pixel covariances, through the projection's Jacobian ``∂q/∂X``) takes
   ``SS_b`` of the residuals' ``χ²``; errors independent between images leave
   ``F = (SS_b/f_b) / (SS_w/f_w) ≈ 1`` (one-way analysis of variance by point id). ``F`` is a
   ratio, independent of the pixel covariances' overall scale. The σ is estimated only when
   ``p < ALPHA`` and each point is seen in at least :data:`MIN_VIEWS` views (median).
2. **Estimate** (:func:`estimate_target_sigma`): with the points' prior ``δ_j ~ N(0, σ_X² I)``
   the group of prior observations has the redundancy ``r_X = Σ_j (3 − tr(C_δj)/σ_X²)``
   and the weighted square sum ``Ω_X = Σ_j |δ_j|²/σ_X²``; the iteration
   ``σ_X² ← σ_X² · Ω_X / r_X`` converges to the σ at which that group's variance factor is 1
   (accelerated by a secant step in ``log σ_X²``). The pixel group keeps the detector's
   covariances (it is *not* rescaled: its own σ̂0 is reported beside the overall one, so that a
   dishonest pixel covariance stays visible). The estimate's standard deviation is
   ``σ̂_X / √(2 r_X)``. Only with pixel covariances (``cov_px``) on every view: with an unknown
   pixel σ as well, the flat fit's σ0 already absorbs the target error and the test is the
   only evidence; such data keep the flat target unless its σ is stated.

One σ (isotropic, metres) is estimated for all targets without a stated accuracy.
"""
from __future__ import annotations

import math

import numpy as np

from ..geometry import so3
from ..solver import solve
from .problem import sqrt_info_from_cov
from .warp import AUTO_ALPHA, n_per, target_point_setup

#: significance level of the point-repeat test (the same strict level as ``warp="auto"``)
ALPHA = AUTO_ALPHA
#: each target point must be seen in at least this many views (median) for its error to be
#: separable from the pixel noise
MIN_VIEWS = 3
#: iteration limit and tolerance on ``|log(Ω_X / r_X)|`` of the variance-component iteration
VCE_ITERATIONS = 15
VCE_TOL = 2e-3


def _point_keys(views):
    """Per view ``(target code, point ids)`` → ``(keys per view, number of keys)``: the target
    points numbered in order of first appearance over the views in order (what a dict filled
    point after point gives), by one ``np.unique`` over all points."""
    if not views:
        return [], 0
    ids = [np.asarray(i, np.int64) for _, i in views]
    allid = np.concatenate(ids)
    lo = int(allid.min()) if len(allid) else 0
    span = (int(allid.max()) - lo + 1) if len(allid) else 1
    if span * (len(views) + 1) >= 2 ** 62:      # ids too far apart to pack: one at a time
        index = {}
        return [[index.setdefault((t, int(i)), len(index)) for i in iv]
                for (t, _), iv in zip(views, ids)], len(index)
    packed = np.concatenate([t * span + (iv - lo) for (t, _), iv in zip(views, ids)])
    _, first, inv = np.unique(packed, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    k = rank[inv.ravel()]
    ends = np.cumsum([len(iv) for iv in ids])
    return [k[e - len(iv):e] for iv, e in zip(ids, ends)], len(first)


def _sums_by_point(keys, JJ, Jr, n_keys):
    """``(A (P, 3, 3), b (P, 3), n (P,))``: the per-point terms summed by point key in their
    order (0 + first + second …, as accumulating them one at a time)."""
    A, b, n = np.zeros((n_keys, 3, 3)), np.zeros((n_keys, 3)), np.zeros(n_keys, np.int64)
    if not keys:
        return A, b, n
    k = np.concatenate([np.asarray(x, np.int64) for x in keys])
    JJ, Jr = np.concatenate(JJ), np.concatenate(Jr)
    order = np.argsort(k, kind="stable")
    n = np.bincount(k, minlength=n_keys)
    ends = np.cumsum(n)
    for p, (s0, s1) in enumerate(zip(ends - n, ends)):
        sel = order[s0:s1]
        A[p] += JJ[sel].sum(axis=0)       # a leading-axis reduction adds row after row
        b[p] += Jr[sel].sum(axis=0)
    return A, b, n


def point_repeat_test(model, data, obs, sol, per_view=None, w=None):
    """One-way analysis of variance of the whitened residuals of ``sol`` by target point (see
    module). ``data``: per view ``(X, q, cov_px or None)`` of ``obs``; ``per_view``/``w``: a kept board
    warp (the points' Jacobians are taken at the warped points). Returns a dict with ``F``,
    ``dof``, ``p_value``, ``views_per_point`` (median) (``F`` ``None``, ``p_value`` 1 when no
    point is seen twice), and the moment estimate of the corrections' in-plane σ
    (``moment_sigma_m``, m, NaN when not positive: a start value)."""
    from scipy.special import fdtrc        # F survival function (scipy.stats: seconds to import)
    s_px = 1.0 if sol.sigma_known else max(float(sol.sigma0), 1e-12)
    tcode, keys, JJ, Jr, ssq = {}, [], [], [], 0.0
    for v in np.flatnonzero(sol.active):
        X, q, cov = data[v]
        r = np.asarray(sol.residuals[v], float)
        ok = np.asarray(sol.inliers[v], bool) & np.all(np.isfinite(r), axis=1)
        if ok.sum() == 0:
            continue
        Xv = X.copy()
        if per_view is not None and per_view[v] is not None and w is not None:
            Bv, off = per_view[v]
            Xv = Xv + Bv @ w[off:off + Bv.shape[2]]
        R = so3.exp(sol.L[v][:3])
        _, JP, _ = model.project(Xv[ok] @ R.T + sol.L[v][3:], jacobians=True)
        J = JP @ R                                                   # ∂q/∂X (K, 2, 3)
        W = (np.broadcast_to(np.eye(2) / s_px, (int(ok.sum()), 2, 2)) if cov is None
             else sqrt_info_from_cov(np.asarray(cov)[ok]))
        Jw, rw = W @ J, np.einsum("kij,kj->ki", W, r[ok])
        ssq += float(np.sum(rw ** 2))
        tname = obs.views[v].target
        # per target point (numbered in order of first appearance): Σ JᵀJ and Σ Jᵀr over its
        # views, in view order (the batched products and sequential sums below give the bits
        # of adding Jk.T @ Jk point after point)
        keys.append((tcode.setdefault(tname, len(tcode)), np.asarray(obs.views[v].ids)[ok]))
        JJ.append(np.swapaxes(Jw, 1, 2) @ Jw)
        Jr.append((np.swapaxes(Jw, 1, 2) @ rw[..., None])[..., 0])
    keys, n_keys = _point_keys(keys)
    A, b, n = _sums_by_point(keys, JJ, Jr, n_keys)
    ssb, f_b, mom = 0.0, 0, []
    f_obs = 2 * int(n.sum())
    rep = np.flatnonzero(n >= 2)                    # points seen at least twice, in key order
    if len(rep):
        lam_all = np.linalg.eigvalsh(A[rep])        # per matrix the LAPACK call of one at a time
        try:
            Ci_all = np.linalg.inv(A[rep])
        except np.linalg.LinAlgError:               # a singular one: each on its own, as before
            Ci_all = None
    for j, kk in enumerate(rep):
        Ak, bk, lam = A[kk], b[kk], lam_all[j]
        rank = int(np.sum(lam > 1e-9 * lam[-1]))
        d = np.linalg.lstsq(Ak, bk, rcond=1e-9)[0]
        ssb += float(d @ bk)
        f_b += rank
        try:
            Ci = Ci_all[j] if Ci_all is not None else np.linalg.inv(Ak)
            mom.append(float(d[0] ** 2 + d[1] ** 2 - Ci[0, 0] - Ci[1, 1]) / 2.0)
        except np.linalg.LinAlgError:
            pass
    f_w = f_obs - f_b
    vpp = float(np.median(n)) if len(n) else 0.0
    if f_b == 0 or f_w <= 0 or ssq - ssb <= 0:
        return {"F": None, "dof": [int(f_b), int(f_w)], "p_value": 1.0, "views_per_point": vpp,
                "moment_sigma_m": float("nan")}
    F = (ssb / f_b) / ((ssq - ssb) / f_w)
    m2 = float(np.mean(mom)) if mom else float("nan")
    return {"F": float(F), "dof": [int(f_b), int(f_w)], "p_value": float(fdtrc(f_b, f_w, F)),
            "views_per_point": vpp, "moment_sigma_m": math.sqrt(m2) if m2 > 0 else float("nan")}


def _group_sums(prob, s2):
    """``(Ω_X, r_X)`` of the target-point adjustment's solution ``s2`` (covariance at unit scale)."""
    scale = 1.0 if not s2.message else s2.sigma0 ** 2
    prob.sqrt_info(0)
    r_all = prob.evaluate_stacked(s2.g, s2.L, False)[0]
    rw = np.einsum("kij,kj->ki", prob._Wblocks, r_all)
    ssq_px = float(np.sum(rw[prob.obs_row] ** 2))
    ssq_x = float(np.sum(rw ** 2)) - ssq_px
    info = np.swapaxes(prob.Lam, 1, 2) @ prob.Lam
    red_x = float(np.sum(3.0 - np.einsum("bij,bji->b", info, s2.cov_local / scale)))
    return ssq_x, red_x


def estimate_target_sigma(model, data, obs, sol, free, per_view, offsets, kept, max_iter=200):
    """Decide (test) and estimate the target points' σ for the solution ``sol`` of the flat or
    warped fit (``sol.g_full`` holds the warp, ``offsets``/``kept`` as in :mod:`.warp`).
    Returns ``(sigma_m or None, report)``; ``report`` is the ``target_sigma_mm`` entry of the
    model's metadata: ``value`` (mm, ``None`` when not estimated), ``sigma`` (its standard
    deviation, mm), ``estimated``, ``determined``, the test's ``F``/``p_value``/``dof``,
    ``views_per_point``, ``redundancy`` and ``iterations`` of the estimation, or ``reason``."""
    nm = model.n_params
    n_warp = n_per(per_view) * len(offsets)
    g_full = np.asarray(getattr(sol, "g_full", sol.g), float)
    w = g_full[nm:nm + n_warp] if n_warp and kept else None
    m = model.with_params(g_full[:nm])
    test = point_repeat_test(m, data, obs, sol, per_view if n_warp else None, w)
    rep = {"value": None, "sigma": None, "estimated": False, "determined": False,
           "F": test["F"], "p_value": test["p_value"], "dof": test["dof"],
           "views_per_point": test["views_per_point"], "alpha": ALPHA}
    if test["views_per_point"] < MIN_VIEWS:
        rep["reason"] = (f"each target point is seen in {test['views_per_point']:g} views "
                         f"(median); estimating its error needs at least {MIN_VIEWS}")
        return None, rep
    if not test["p_value"] < ALPHA:
        rep["reason"] = ("the residuals do not repeat at the same target point "
                         + ("" if test["F"] is None else
                            f"(F = {test['F']:.3g}, p = {test['p_value']:.2g} ≥ {ALPHA:g})"))
        return None, rep
    views = [int(v) for v in np.flatnonzero(sol.active)]
    if not all(data[v][2] is not None for v in views):
        rep["reason"] = ("the views state no pixel covariances (cov_px): the target points' σ "
                         "is estimated only beside known pixel covariances; state it "
                         "(point_sigma, --target-sigma)")
        return None, rep
    s_x = test["moment_sigma_m"]
    if not math.isfinite(s_x):
        s_x = 1e-4 * float(np.median([np.ptp(t.points, axis=0).max() for t in obs.targets.values()]))
    covs = {n: (np.broadcast_to(np.eye(3), (len(t.points), 3, 3)).copy(), None)
            for n, t in obs.targets.items()}
    prob, g0, L0, fr, (lo, hi) = target_point_setup(model, data, obs, sol, g_full, free,
                                                   per_view, offsets, kept, covs, 1.0)
    eye = np.eye(3)
    prev = None
    x = math.log(s_x ** 2)
    floor = x - math.log(1e6)                  # σ a thousandth of the start: not determined
    for it in range(1, VCE_ITERATIONS + 1):
        prob.Lam = np.broadcast_to(eye * math.exp(-0.5 * x), prob.Lam.shape).copy()
        s2 = solve(prob, g0, L0, free=fr, bounds=(lo, hi), loss="linear", reject=False,
                   max_iter=max_iter, sigma_known=True)
        g0, L0 = s2.g, np.nan_to_num(s2.L)
        ssq_x, red_x = _group_sums(prob, s2)
        h = math.log(max(ssq_x, 1e-300) / max(red_x, 1e-9))
        if abs(h) < VCE_TOL:
            break
        step = h
        if prev is not None and abs(h - prev[1]) > 1e-12:
            sec = -h * (x - prev[0]) / (h - prev[1])
            if sec * h > 0:                       # same direction as the fixed-point step
                step = sec
        prev = (x, h)
        x += float(np.clip(step, -3.0, 3.0))
        if x < floor:
            break
    sigma = math.exp(0.5 * x)
    rep.update(iterations=it, redundancy=red_x)
    if x < floor or red_x < 1.0 or not (abs(h) < 10 * VCE_TOL):
        rep["reason"] = ("the variance-component estimation did not determine the target "
                         f"points' σ (after {it} iterations: σ → {1e3 * sigma:.3g} mm, "
                         f"redundancy {red_x:.3g})")
        return None, rep
    rep.update(value=1e3 * sigma, sigma=1e3 * sigma / math.sqrt(2.0 * red_x), estimated=True,
               determined=True)
    return sigma, rep
