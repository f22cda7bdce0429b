"""Per-view board flex in the parametric calibration: the board's own out-of-plane shape in
each view (:mod:`raycal.targets.flex`) as unknowns of the adjustment.

A hand-held board bends a little differently in every view; the board warp of :mod:`.warp` (one
paraboloid shared by the views) cannot take that. Here every view of a planar target gets its
own low-order shape along the board's normal. On the OpenCV left images the flex is
significant (F test p ≪ 1e-3) and lowers σ̂0, but it is not the per-view error the model-error
test reads there: what takes that is an in-plane field that contains each view's perspective,
which leaves the focal length undetermined — not shipped (BENCHMARKS.md section ``flex11``;
the variance-component alternative is :mod:`.view_variance`).

The stage runs after the board warp (whose estimated sag is kept, baked into the board's
points) and the data snooping, before the target-point adjustment, which then carries the
flex coefficients among its unknowns (so the model-error test of that adjustment counts them,
as it counts the point corrections):

* ``flex="quadratic"`` / ``"cubic"``: every view of a planar target gets the coefficients of
  that degree (3 / 7 per view), estimated jointly with intrinsics and poses by the
  robust pipeline (:class:`.warp.WarpProblem` with one column block per view);
* ``flex="auto"``: degree by degree (none → quadratic → cubic), on the current fit's inliers
  by plain least squares, the F test of the added coefficients (``F = (ΔΩ/Δp) / (Ω/f)``, which
  holds whatever the pixel covariances' overall scale) keeps a degree when ``p < AUTO_ALPHA``
  (the warp's strict level: a rigid board switches it on about once in a thousand); the first
  degree not kept ends the search. The kept degree is then estimated by the robust pipeline
  and declined, like the warp, where it is no refinement of the rigid fit.

Coefficients have no prior (the test decides whether they are in the model); the report
(``metadata["flex"]``) gives each view's coefficients, their σ and the displacement's RMS.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..solver import solve
from ..targets import flex as tflex
from ..targets.warp import N_PARAMS
from .warp import (AUTO_ALPHA, MIN_VIEW_POINTS, WarpProblem, _declined, _strip, warp_layout,
                   warped_data)

FLEX_MODES = ("none", "quadratic", "cubic", "auto")
DEGREE = {"quadratic": 2, "cubic": 3}


def flex_layout(obs, used, degree):
    """Used views of planar targets → their column offset among the flex coefficients
    (``{view index: offset}``), and per view ``(basis (K, 3, k), offset)`` or ``None``."""
    k = tflex.n_params(degree)
    offsets, per_view = {}, []
    for i, v in enumerate(obs.views):
        t = obs.targets[v.target]
        B = tflex.basis(obs.object_points(v), degree, reference=t.points) if used[i] else None
        if B is None:
            per_view.append(None)
            continue
        offsets[i] = k * len(offsets)
        per_view.append((B, offsets[i]))
    return offsets, per_view


@dataclass
class FlexStage:
    """What :func:`flex_stage` decided: the report, and where kept the solution (in the form
    of :mod:`.warp`'s, ``g_full = [θ | coefficients]``), the data it is of (the warp baked in),
    the layout and the number of coefficients."""
    report: dict
    sol: object = None
    data: list = None
    offsets: dict = None
    per_view: list = None
    n_params: int = 0

    @property
    def kept(self):
        return self.sol is not None

    def update(self, obs, g, C, nm):
        """The report's coefficients and σ after the target-point adjustment re-estimated them
        (``g``/``C`` its globals and covariance)."""
        self.report["views"] = view_report(obs, self.offsets, self.per_view, g[nm:], C, nm,
                                           self.report["degree"])


def _inlier_data(data, sol, per_view):
    d, pv = [], []
    for v, (X, q, c) in enumerate(data):
        mk = (sol.inliers[v] & np.all(np.isfinite(sol.residuals[v]), axis=1)
              if sol.active[v] else np.ones(len(X), bool))
        d.append((X[mk], q[mk], None if c is None else np.asarray(c)[mk]))
        pv.append(None if per_view[v] is None else (per_view[v][0][mk], per_view[v][1]))
    return d, pv


def _omega(s):
    return float(sum(np.sum(s.whitened_norm[v][np.isfinite(s.whitened_norm[v])] ** 2)
                     for v in np.flatnonzero(s.active)))


def flex_stage(obs, data, sol, m0, free, mode, *, loss="huber", loss_scale=2.0, outlier_p=1e-4,
               reject=True, max_iter=200):
    """The flex stage (module docstring) from the rigid-board fit ``sol`` (its model
    parameters ``sol.g``, poses, inliers) on ``data`` (the warp already baked in)."""
    if mode not in FLEX_MODES:
        raise InputError(f"flex={mode!r}: choose one of {', '.join(FLEX_MODES)}")
    report = {"mode": mode, "estimated": False, "alpha": AUTO_ALPHA, "tests": []}
    if mode == "none":
        return FlexStage(report)
    nm = m0.n_params
    lo0, hi0 = m0.bounds()
    L0 = np.where(np.isfinite(sol.L), sol.L, 0.0)

    def problem(degree, dat, inl):
        offsets, per_view = flex_layout(obs, sol.active, degree)
        if inl:
            dat, per_view = _inlier_data(dat, sol, per_view)
        n = tflex.n_params(degree) * len(offsets)
        prob = WarpProblem(m0, dat, per_view, n)
        bounds = (np.concatenate([lo0, np.full(n, -np.inf)]), np.concatenate([hi0, np.full(n, np.inf)]))
        return prob, offsets, per_view, n, bounds

    degrees = [DEGREE[mode]] if mode in DEGREE else sorted(DEGREE.values())
    chosen = None
    if mode == "auto":
        from scipy.stats import f as fdist
        # the rigid fit on its own inliers by plain least squares: the reference of the F tests
        prob, _, _, n, bnds = problem(degrees[0], data, True)
        fr = np.concatenate([free, np.zeros(n, bool)])
        s_prev = solve(prob, np.concatenate([sol.g, np.zeros(n)]), L0, free=fr, bounds=bnds,
                       active=sol.active.copy(), loss="linear", reject=False, max_iter=max_iter,
                       sigma_known=sol.sigma_known)
        for d in degrees:
            prob, _, _, n, bnds = problem(d, data, True)
            fr = np.concatenate([free, np.ones(n, bool)])
            s_d = solve(prob, np.concatenate([s_prev.g[:nm], np.zeros(n)]), L0, free=fr,
                        bounds=bnds, active=sol.active.copy(), loss="linear", reject=False,
                        max_iter=max_iter, sigma_known=sol.sigma_known)
            o_prev, o_d = _omega(s_prev), _omega(s_d)
            dp = int(s_d.n_free - s_prev.n_free - len(s_d.undetermined) + len(s_prev.undetermined))
            f = int(s_d.n_obs - s_d.n_free + len(s_d.undetermined))
            F = ((o_prev - o_d) / dp) / (o_d / f) if dp > 0 and f > 0 and o_d > 0 else float("nan")
            p = float(fdist.sf(F, dp, f)) if np.isfinite(F) else 1.0
            report["tests"].append({"degree": d, "F": float(F), "dof": [dp, f], "p_value": p})
            if not p < AUTO_ALPHA:
                break
            chosen, s_prev = d, s_d
    else:
        chosen = degrees[0]
    if chosen is None:
        report["reason"] = (f"no per-view flex is significant (p = "
                            f"{report['tests'][0]['p_value']:.2g} ≥ {AUTO_ALPHA:g})")
        return FlexStage(report)
    prob, offsets, per_view, n, bnds = problem(chosen, data, False)
    fr = np.concatenate([free, np.ones(n, bool)])
    sf = solve(prob, np.concatenate([sol.g, np.zeros(n)]), L0, free=fr, bounds=bnds,
               active=sol.active.copy(), loss=loss, loss_scale=loss_scale, outlier_p=outlier_p,
               reject=reject, max_iter=max_iter, min_block_inliers=MIN_VIEW_POINTS)
    if mode == "auto":
        why = _declined(sf, sol, n)
        if why:
            report["reason"] = why.replace("warp", "per-view flex")
            return FlexStage(report)
    out = _strip(sf, nm)
    out.g_full = sf.g
    report.update(estimated=True, degree=chosen, params_per_view=tflex.n_params(chosen))
    report["views"] = view_report(obs, offsets, per_view, sf.g[nm:], sf.cov_global, nm, chosen)
    return FlexStage(report, out, data, offsets, per_view, n)


def view_report(obs, offsets, per_view, w, C, nm, degree):
    """Per view (image name): the coefficients (mm), their σ (mm; ``None`` undetermined) and
    the RMS displacement of the view's points (mm)."""
    k = tflex.n_params(degree)
    out = {}
    for v, off in offsets.items():
        c = np.asarray(w[off:off + k], float)
        sd = (np.sqrt(np.clip(np.diag(C)[nm + off:nm + off + k], 0, None))
              if C is not None else np.full(k, np.nan))
        disp = per_view[v][0] @ c
        out[str(obs.views[v].image)] = {
            "view": int(v), "coef_mm": [1e3 * float(x) for x in c],
            "sigma_mm": [1e3 * float(s) if np.isfinite(s) else None for s in sd],
            "rms_mm": 1e3 * float(np.sqrt(np.mean(np.sum(disp ** 2, axis=1))))}
    return out


def flex_problem(model, obs, act, free):
    """The calibration's reprojection problem with its estimated flex at its solution (for the
    model-error test of a fit without adjusted target points): ``(problem, g, free)`` or
    ``None`` when no flex was estimated. The estimated board warp is baked into the points."""
    md = getattr(model, "metadata", None) or {}
    fl = md.get("flex") or {}
    if not fl.get("estimated"):
        return None
    data = [(obs.object_points(v), np.asarray(v.pixels, float), v.cov_px) for v in obs.views]
    warp = md.get("warp") or {}
    offs_w, pv_w = warp_layout(obs, act)
    gw = np.zeros(N_PARAMS * len(offs_w))
    for t, off in offs_w.items():
        if (warp.get(t) or {}).get("estimated"):
            gw[off:off + N_PARAMS] = 1e-3 * np.asarray(warp[t]["sag_mm"], float)
    data = warped_data(data, pv_w, gw)
    offsets, per_view = flex_layout(obs, act, fl["degree"])
    k = tflex.n_params(fl["degree"])
    w = np.zeros(k * len(offsets))
    by_view = {e["view"]: e for e in fl["views"].values()}
    for v, off in offsets.items():
        if v in by_view:
            w[off:off + k] = 1e-3 * np.asarray(by_view[v]["coef_mm"], float)
    prob = WarpProblem(model, data, per_view, len(w))
    return (prob, np.concatenate([np.asarray(model.params, float), w]),
            np.concatenate([free, np.ones(len(w), bool)]))
