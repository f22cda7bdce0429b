"""Data snooping after the robust stage: gross errors found by tests on standardised residuals.

The robust stage (Huber loss, rejection at ``k σ̂`` of the raw residual, :func:`raycal.solver.solve`)
compares raw residuals with one threshold; but a point that pulls the fit towards itself (low
redundancy: near the image edge, in a view with few points) hides part of its error in the
parameters. Data snooping (Baarda 1968; Pope 1976) tests each point's residual against its own
standard deviation instead. With whitened residual ``e_k`` (2-D) and its cofactor
``Q_k = I − h_k`` (``h_k`` the hat-matrix block, :func:`raycal.solver.redundancy.hat_blocks`;
``diag Q_k`` are the redundancy numbers ``r_i = diag(Q_vv P)``) the point's statistic is
``T_k = e_kᵀ Q_k⁻¹ e_k`` and

* **Baarda's w-test** (σ known: the observations carry covariances and the variance-factor test
  accepts them): ``w_k = √T_k``, ``T_k ~ χ²(2)``;
* **Pope's τ-test** (σ estimated by σ̂0 from the same residuals, redundancy ``f``):
  ``τ_k = √T_k / σ̂0``, ``τ_k² / f ~ Beta(1, (f − 2)/2)`` exactly (``T_k`` is part of ``f σ̂0²``).

A point left out of the adjustment (rejected) is tested by its prediction: cofactor ``I + h_k``,
``T_k ~ χ²(2)`` resp. ``T_k / (2 σ̂0²) ~ F(2, f)``. Every test is at the per-point level
``α0 = 1 − (1 − α)^(1/n)`` (Šidák; Pope's choice of a family-wise ``α`` over the ``n`` tested
points), so an outlier-free calibration loses no point with probability ``1 − α``.

Procedure (:func:`snoop`): robust-stage rejections whose prediction test accepts are re-admitted
once; then each round rejects, in each view, its worst point whose test rejects (an error
spreads mainly into its own view through the pose), re-adjusts with a few least-squares LM
iterations warm-started at the current solution, and tests again, until no point is rejected.
A view left with fewer than ``min_view_points`` points is rejected as a whole. Finally every
rejected point and view is reported with its test value at the final solution.
"""
from __future__ import annotations

import numpy as np

from ..solver.redundancy import hat_blocks, refit

#: family-wise significance of the tests over all points of a calibration
ALPHA = 0.05
#: snooping rounds (each rejects at most one point per view) before the procedure stops
MAX_ROUNDS = 25
#: LM iterations of the warm-started re-adjustment after each round
ROUND_ITER = 5
#: a point whose residual cofactor has an eigenvalue below this has (almost) no redundancy and
#: cannot be tested (its residual is ≈ 0 whatever its error)
MIN_REDUNDANCY = 1e-6


def _stats(hb, in_fit, known, s0, f):
    """Per point of one view: ``(T, value, p)``; ``value`` is w (known σ) or τ; NaN / p = 1
    where untestable."""
    h, e = hb
    K, d = e.shape
    I = np.eye(d)
    Q = np.where(in_fit[:, None, None], I - h, I + h)
    T = np.full(K, np.nan)
    ok = np.all(np.isfinite(e), 1) & np.all(np.isfinite(h.reshape(K, -1)), 1)
    if ok.any():
        ev = np.linalg.eigvalsh(Q[ok])
        good = ev[:, 0] > MIN_REDUNDANCY
        idx = np.flatnonzero(ok)[good]
        T[idx] = np.einsum("ki,ki->k", e[idx], np.linalg.solve(Q[idx], e[idx][..., None])[..., 0])
    p = np.ones(K)
    fin = np.isfinite(T)
    if known:
        val = np.sqrt(T)
        p[fin] = np.exp(-0.5 * T[fin])
    else:
        val = np.sqrt(T) / s0
        x = T / (f * s0 ** 2)
        a = fin & in_fit
        p[a] = np.clip(1.0 - x[a], 0.0, 1.0) ** ((f - 2) / 2.0)
        b = fin & ~in_fit
        p[b] = (1.0 + x[b]) ** (-f / 2.0)
    return T, val, p


def standardised(problem, sol, *, free):
    """The tests of every point of ``sol``'s active views at ``sol``: ``{view: {"T", "value",
    "p", "redundancy" (K, 2) = diag Q_k, "in_fit"}}`` and whether σ counts as known (w-test)
    or is estimated (τ-test): ``(tests, known, σ̂0, f)``."""
    masks = [np.asarray(m, bool) for m in sol.inliers]
    known, s0, f = _sigma(sol, masks, sol.active)
    out = {}
    for b, (h, e) in hat_blocks(problem, sol.g, sol.L, sol.active, masks, free).items():
        T, val, p = _stats((h, e), masks[b], known, s0, f)
        red = np.where(masks[b][:, None], 1.0 - np.diagonal(h, axis1=1, axis2=2), np.nan)
        out[b] = {"T": T, "value": val, "p": p, "redundancy": red, "in_fit": masks[b]}
    return out, known, s0, f


def _critical(known, f, a0):
    """Critical value of w (χ²₂) or of τ (Beta(1, (f−2)/2)) at the per-point level ``a0``."""
    if known:
        return float(np.sqrt(-2.0 * np.log(a0)))
    return float(np.sqrt(f * (1.0 - a0 ** (2.0 / (f - 2)))))


def _sigma(sol, masks, active):
    """``(known, σ̂0, f)`` of a solution: σ counts as known when the covariances were given and
    the solver's variance-factor test accepted them (no message)."""
    known = bool(sol.sigma_known and not sol.message)
    f = max(int(sol.n_obs - sol.n_free), 3)
    return known, float(sol.sigma0), f


def _view_test(model, X, q, W, known, s0, f):
    """Variance ratio of a rejected view: its whole point set against a robust pose with the
    final model, ``F = Σ|W e|² / (2K − 6) / σ̂0²`` and its p-value (F(2K−6, f), or χ² when σ is
    known); ``(None, None)`` if the view cannot be posed."""
    from scipy.stats import chi2, f as fdist

    from ..errors import DegenerateError
    from .pose import estimate_pose
    try:
        pose, _, r = estimate_pose(model, X, q, None)
    except (DegenerateError, np.linalg.LinAlgError, ValueError):
        return None, None
    if not np.all(np.isfinite(pose)):
        return None, None
    ok = np.all(np.isfinite(r), 1)
    dv = 2 * int(ok.sum()) - 6
    if dv < 1:
        return None, None
    e = r[ok] if W is None else np.einsum("kij,kj->ki", W[ok], r[ok])
    ss = float(np.sum(e ** 2))
    if known:
        return ss / dv, float(chi2.sf(ss, dv))
    F = ss / dv / s0 ** 2
    return F, float(fdist.sf(F, dv, f))


def _view_points(problem, g, b):
    """Object points and pixels of block ``b`` of ``problem`` at ``g``: a warp problem's
    points with its estimated warp (``per_view`` bases, :class:`raycal.calibrate.warp.WarpProblem`)."""
    X, q = problem.views[b]
    pv = getattr(problem, "per_view", None)
    if pv is not None and pv[b] is not None:
        B, off = pv[b]
        nm = problem.n_model
        X = X + B @ np.asarray(g, float)[nm + off:nm + off + B.shape[2]]
    return X, q


def snoop(problem, sol, *, free, bounds=None, min_view_points=6, alpha=ALPHA, **kw):
    """:func:`snoop_solution`; when the linear algebra of the tests fails (a numerically singular
    normal matrix), the robust solution unchanged and a report that says the snooping was not
    done and why (``"test": null``, ``"note"``)."""
    try:
        return snoop_solution(problem, sol, free=free, bounds=bounds,
                              min_view_points=min_view_points, alpha=alpha, **kw)
    except (np.linalg.LinAlgError, FloatingPointError, ValueError) as e:
        return sol, {"test": None, "alpha": alpha, "alpha_point": None, "critical": None,
                     "sigma0": float(sol.sigma0), "redundancy": int(sol.n_obs - sol.n_free),
                     "rounds": 0, "readmitted": 0, "points": [], "views": [],
                     "note": f"data snooping not done: {type(e).__name__}: {e}"}


def snoop_solution(problem, sol, *, free, bounds=None, min_view_points=6, alpha=ALPHA,
                   max_rounds=MAX_ROUNDS, round_iter=ROUND_ITER, final_iter=50):
    """Data snooping on the robust solution ``sol`` of ``problem`` (a
    :class:`~raycal.calibrate.problem.ReprojectionProblem`). Returns ``(solution, report)``:
    (or its warp extension, :class:`~raycal.calibrate.warp.WarpProblem`: the final model's
    problem, so that the tests use its redundancy). Returns ``(solution, report)``:
    the solution after the snooping (``sol`` itself when nothing changed) and
    ``{"test": "baarda-w" | "pope-tau", "alpha", "alpha_point", "critical", "sigma0",
    "redundancy", "rounds", "readmitted", "points": [{"view", "index", "residual_px", "test",
    "p_value", "stage": "robust" | "snooping"}], "views": [{"view", "stage", "test",
    "p_value"}]}`` (view/point indices into the problem's blocks and their points)."""
    B = problem.n_blocks
    active0 = np.asarray(sol.active, bool).copy()
    active = active0.copy()
    masks = [np.asarray(m, bool).copy() for m in sol.inliers]
    for b in range(B):
        if not active[b] and sol.residuals[b] is not None:
            masks[b] = np.zeros(len(masks[b]), bool)
    stage = [np.where(m, "", "robust").astype(object) for m in masks]
    view_stage = {}
    cur = sol
    n_test = max(sum(int(m.sum()) for m in masks), 1)
    a0 = 1.0 - (1.0 - alpha) ** (1.0 / n_test)
    changed = False
    readmitted = 0
    rounds = 0
    last = [None, None, None, {}]   # solution and inlier sets of the last hat blocks; them; tests

    def blocks_at(cur):
        # the hat blocks at (cur, masks, active), reused where none of them changed since the
        # last call (a round that re-admits nothing, a final test at the last round's point)
        key = active.tobytes() + b"".join(m.tobytes() for m in masks)
        if last[0] is not cur or last[1] != key:
            last[:] = [cur, key, hat_blocks(problem, cur.g, cur.L, active, masks, free), {}]
        return last[2]

    def stats(hb, b, known, s0, f):
        # _stats of block b of the hat blocks hb (the last ones), computed for all its blocks
        # at once (per point the same operations; one call instead of one per view) and kept
        # for the same arguments
        bl = list(hb)
        k = (known, s0, f, b"".join(masks[c].tobytes() for c in bl))
        if last[3].get("hb") is not hb or last[3].get("key") != k:
            T, val, p = _stats((np.concatenate([hb[c][0] for c in bl]),
                                np.concatenate([hb[c][1] for c in bl])),
                               np.concatenate([masks[c] for c in bl]), known, s0, f)
            ends = np.cumsum([len(masks[c]) for c in bl])
            last[3] = {"hb": hb, "key": k, "val": {
                c: (T[e - len(masks[c]):e], val[e - len(masks[c]):e], p[e - len(masks[c]):e])
                for c, e in zip(bl, ends.tolist())}}
        return last[3]["val"][b]
    for rnd in range(max_rounds + 1):
        known, s0, f = _sigma(cur, masks, active)
        hb = blocks_at(cur)
        picks = {}
        for b in hb:
            T, val, p = stats(hb, b, known, s0, f)
            if rnd == 0:
                # robust-stage rejections that their own prediction test accepts come back
                back = ~masks[b] & np.isfinite(T) & (p >= a0)
                if back.any():
                    masks[b] = masks[b] | back
                    stage[b][back] = ""
                    readmitted += int(back.sum())
                    changed = True
                continue
            bad = masks[b] & (p < a0)
            if bad.any():
                picks[b] = int(np.flatnonzero(bad)[np.argmin(p[bad])])
        if rnd > 0 and not picks:
            break
        for b, k in picks.items():
            masks[b][k] = False
            stage[b][k] = "snooping"
            if masks[b].sum() < min_view_points:
                active[b] = False
                view_stage[b] = "snooping"
        if picks or (rnd == 0 and changed):
            changed = True
            rounds += bool(picks)
            if active.sum() == 0:
                break
            cur = refit(problem, cur, masks, active, free=free, bounds=bounds, max_iter=round_iter)
    if changed and active.any():
        cur = refit(problem, cur, masks, active, free=free, bounds=bounds, max_iter=final_iter)
        # converged: the robust solve did and the final re-adjustment did (a round's few
        # warm-started iterations need not)
        cur.converged = bool(sol.converged and cur.converged)
    # the report: every rejected point's test at the final solution
    known, s0, f = _sigma(cur, masks, active)
    n_test = max(sum(int(masks[b].sum()) for b in range(B) if active[b]), 1)
    a0 = 1.0 - (1.0 - alpha) ** (1.0 / n_test)
    hb = blocks_at(cur) if active.any() else {}
    points = []
    for b in hb:
        T, val, p = stats(hb, b, known, s0, f)
        r = cur.residuals[b]
        for k in np.flatnonzero(~masks[b] & np.all(np.isfinite(r), 1)):
            points.append({"view": int(b), "index": int(k),
                           "residual_px": [float(r[k, 0]), float(r[k, 1])],
                           "test": float(val[k]) if np.isfinite(val[k]) else None,
                           "p_value": float(p[k]) if np.isfinite(T[k]) else None,
                           "stage": stage[b][k] or "robust"})
    views = []
    nm = getattr(problem, "n_model", problem.n_global)
    m_final = problem.model.with_params(np.asarray(cur.g)[:nm])
    for b in range(B):
        if active[b] or len(masks[b]) < min_view_points:
            continue
        X, q = _view_points(problem, cur.g, b)
        if b not in view_stage and not active0[b]:
            view_stage[b] = "robust"
        F, pv = _view_test(m_final, X, q, problem.sqrt_info(b), known, s0, f)
        views.append({"view": int(b), "stage": view_stage.get(b, "robust"), "test": F,
                      "p_value": pv})
    report = {"test": "baarda-w" if known else "pope-tau", "alpha": alpha, "alpha_point": a0,
              "critical": _critical(known, f, a0), "sigma0": s0, "redundancy": int(f),
              "rounds": rounds, "readmitted": readmitted, "points": points, "views": views}
    return (cur if changed else sol), report


def describe(report, obs) -> dict:
    """``report`` of :func:`snoop` with each view's ``image`` and each point's target ``id``
    (the names a user finds the detection by), as written to ``--json`` and MODEL.rejected.json."""
    out = dict(report)
    pts = []
    for p in report["points"]:
        v = obs.views[p["view"]]
        pts.append({"view": p["view"], "image": v.image, "id": int(v.ids[p["index"]]),
                    **{k: p[k] for k in ("residual_px", "test", "p_value", "stage")}})
    out["points"] = pts
    out["views"] = [{"view": v["view"], "image": obs.views[v["view"]].image,
                     **{k: v[k] for k in ("stage", "test", "p_value")}} for v in report["views"]]
    out["rejected_points"] = len(pts)
    out["rejected_views"] = len(out["views"])
    return _finite(out)


def _finite(x):
    if isinstance(x, float):
        return x if np.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return x


def rejected_file(result, observations_path=None) -> dict:
    """The content of MODEL.rejected.json (``raycal-rejected/1``): the snooping report of a
    calibration result (:func:`describe`: test, levels, every rejected point and view with its
    test value; ``"snooping": false`` and empty lists when it did not run: ``--no-reject`` /
    ``--no-snooping``), JSON-safe (non-finite numbers as null)."""
    sn = (result.info or {}).get("snooping")
    head = {"format": "raycal-rejected/1",
            "observations": None if observations_path is None else str(observations_path),
            "model": result.model.kind, "snooping": sn is not None}
    return _finite({**head, **(sn or {"points": [], "views": [], "rejected_points": 0,
                                      "rejected_views": 0})})
