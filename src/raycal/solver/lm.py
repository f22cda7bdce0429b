"""Sparse Levenberg–Marquardt over global + per-block parameters (Schur complement).

Normal equations of the whitened, IRLS-weighted problem (``J = [Jg | Jl_1 … Jl_B]``)::

    [ A    B_1 … B_B ] [δg ]   [bg ]       A   = Σ Jgᵀ Ω Jg,   B_b = Jgᵀ Ω Jl_b,
    [ B_bᵀ D_b       ] [δl_b] = [bl_b]     D_b = Jl_bᵀ Ω Jl_b, b = −Jᵀ Ω r,

(Ω = Wᵀ diag(w) W the whitening and robust weights). The local blocks are eliminated:
``S = A − Σ B_b D_b⁻¹ B_bᵀ``, ``S δg = bg − Σ B_b D_b⁻¹ bl_b``, ``δl_b = D_b⁻¹ (bl_b − B_bᵀ δg)``.
Marquardt damping adds ``λ diag(H)`` (plus a tiny floor). Fixed parameters are masked out; bounds
are enforced by projection. After convergence the solution covariance is, with unit weights on the
inliers, ``Cov(g) = σ0² S⁻¹`` and ``Cov(l_b) = σ0² (D_b⁻¹ + D_b⁻¹ B_bᵀ S⁻¹ B_b D_b⁻¹)`` where
``σ0² = Σ |W r|² / (n_obs − n_free)`` if σ is unknown (no ``sqrt_info``), else ``σ0² := 1``
(``sigma0`` is still reported, as a check of the given σ).

Outlier rejection (:func:`solve`): rounds of robust LM, then points with ``|W r| > k σ̂``
(``k² = χ²₂(1 − p)``) are dropped, repeated until the inlier set is stable; blocks left with fewer
than ``min_block_inliers`` points are deactivated. A final plain least-squares polish on the inliers
makes the covariance exact for Gaussian inlier noise.
"""
from __future__ import annotations

import os

import numpy as np
import scipy.linalg as sla

from . import loss as _loss
from . import lm_native as _lm_native
from .problem import ResidualProblem, Solution

try:  # pragma: no cover - depends on the build
    from ..core import _normal as _native_normal
except ImportError:  # pragma: no cover
    _native_normal = None
if os.environ.get("RAYCAL_NATIVE", "1") == "0":     # the NumPy assembly below (the reference)
    _native_normal = None


def _safe_inv_spd(M):
    try:
        c = sla.cho_factor(M, lower=True, check_finite=False)
        return sla.cho_solve(c, np.eye(len(M)), check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return np.linalg.pinv(M, hermitian=True)


def _solve_spd(M, b):
    d = np.sqrt(np.maximum(np.diag(M), 1e-300))
    with np.errstate(over="ignore", invalid="ignore"):
        Ms = M / d[:, None] / d[None, :]
    if not np.all(np.isfinite(Ms)):        # caller damps more (levenberg_marquardt)
        raise np.linalg.LinAlgError("normal equations not representable in float64")
    try:
        c = sla.cho_factor(Ms, lower=True, check_finite=False)
        x = sla.cho_solve(c, b / d, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        x = np.linalg.lstsq(Ms, b / d, rcond=1e-14)[0]
    return x / d


class _State:
    """Residuals, weights and normal-equation pieces at one parameter point.

    ``A (nf, nf)``, ``bg (nf,)``: global normal matrix and gradient; ``Bb (P, nf, nl)``,
    ``Db (P, nl, nl)``, ``lb (P, nl)``: the blocks ``pb`` (indices into the problem's blocks)."""

    r: list
    wn: list
    cost: float
    n: int


def _stacked(problem, g, L, jac, blocks):
    """All blocks' residuals and Jacobians stacked: ``(r (N, d), Jg, Jl, sizes)``."""
    f = getattr(problem, "evaluate_stacked", None)
    if f is not None:
        return f(g, L, jac, blocks)
    d = problem.dim
    outs = problem.evaluate(g, L, jac, blocks)
    rs = [np.asarray(o[0], dtype=np.float64).reshape(-1, d) for o in outs]
    sizes = np.array([len(r) for r in rs], dtype=np.int64)
    if len(outs) == 1:                 # one block (pose, ray fit): no copies
        if not jac:
            return rs[0], None, None, sizes
        K = len(rs[0])
        return (rs[0], np.asarray(outs[0][1], dtype=np.float64).reshape(K, d, -1),
                np.asarray(outs[0][2], dtype=np.float64).reshape(K, d, problem.n_local), sizes)
    r = np.concatenate(rs) if rs else np.zeros((0, d))
    if not jac:
        return r, None, None, sizes
    Jg = np.concatenate([np.asarray(o[1], dtype=np.float64).reshape(len(rr), d, -1)
                         for o, rr in zip(outs, rs)])
    Jl = np.concatenate([np.asarray(o[2], dtype=np.float64).reshape(len(rr), d, problem.n_local)
                         for o, rr in zip(outs, rs)])
    return r, Jg, Jl, sizes


def _stacked_W(problem, blocks, sizes):
    Ws = [problem.sqrt_info(b) for b in blocks]
    if all(W is None for W in Ws):
        return None
    d = problem.dim
    return np.concatenate([np.broadcast_to(np.eye(d), (n, d, d)) if W is None else np.asarray(W)
                           for W, n in zip(Ws, sizes)])


def _whiten(W, r):
    return r if W is None else np.einsum("kij,kj->ki", W, r)


class _Raw:
    """The problem's output at one parameter point for the blocks ``blocks``: stacked residuals,
    Jacobians (``None`` without ``jac``), sizes, whitening, whitened residuals and their norms.
    Independent of inlier masks, loss and noise scale, so one evaluation serves every
    normal-equation assembly at that point (the next rejection round, the polish)."""

    __slots__ = ("blocks", "r", "Jg", "Jl", "sizes", "W", "rw", "wn")

    def __init__(self, problem, g, L, blocks, jac):
        self.blocks = list(blocks)
        self.r, self.Jg, self.Jl, self.sizes = _stacked(problem, g, L, jac, self.blocks)
        self.W = _stacked_W(problem, self.blocks, self.sizes)
        self.rw = _whiten(self.W, self.r)
        self.wn = np.linalg.norm(self.rw, axis=1)

    def subset(self, blocks):
        """The same point restricted to ``blocks`` (a subset of ``self.blocks``, same order)."""
        blocks = list(blocks)
        if blocks == self.blocks:
            return self
        if not set(blocks) <= set(self.blocks):
            return None
        keep_b = np.isin(self.blocks, blocks)
        rows = np.repeat(keep_b, self.sizes)
        out = _Raw.__new__(_Raw)
        out.blocks = blocks
        out.sizes = self.sizes[keep_b]
        for k in ("r", "Jg", "Jl", "W", "rw", "wn"):
            v = getattr(self, k)
            setattr(out, k, None if v is None else v[rows])
        return out


def _evaluate(problem, g, L, active, masks, jac, loss, c, sigma, free, raw=None):
    """Residuals, robust cost and (``jac``) the normal-equation pieces at ``(g, L)``. ``raw``:
    a :class:`_Raw` of this very point (with Jacobians if ``jac``) to assemble from instead of
    evaluating the problem again."""
    B = problem.n_blocks
    d = problem.dim
    blocks = [b for b in range(B) if active[b]]
    if raw is not None:
        raw = raw.subset(blocks)
        if raw is not None and jac and raw.Jg is None:
            raw = None
    if raw is None:
        raw = _Raw(problem, g, L, blocks, jac)
    r, Jg, Jl, sizes, W, rw, wn = raw.r, raw.Jg, raw.Jl, raw.sizes, raw.W, raw.rw, raw.wn
    st = _State()
    st.raw = raw
    st.r = [None] * B
    st.wn = [None] * B
    st.n = 0
    nf = int(free.sum())
    nl = problem.n_local
    ends = np.cumsum(sizes)
    starts = ends - sizes
    for b, s0, s1 in zip(blocks, starts, ends):
        st.r[b] = r[s0:s1]
        st.wn[b] = wn[s0:s1]
    use = (np.concatenate([masks[b] for b in blocks]) if blocks else np.zeros(0, bool)) \
        & np.isfinite(wn)
    if jac:
        if not np.isfinite(Jg).all():
            use &= np.all(np.isfinite(Jg.reshape(len(r), -1)), axis=1)
        if nl and not np.isfinite(Jl).all():
            use &= np.all(np.isfinite(Jl.reshape(len(r), -1)), axis=1)
    s = (wn[use] / sigma) ** 2
    rh = _loss.rho(s, loss, c)
    # used points per block (for the per-block sums, kept in the order of the original loop)
    nuse = np.add.reduceat(use.astype(np.int64), starts) if len(r) else np.zeros(len(blocks), int)
    nuse[sizes == 0] = 0
    ue = np.cumsum(nuse)
    us = ue - nuse
    st.cost = 0.0
    s2 = sigma ** 2
    for a0, a1 in zip(us.tolist(), ue.tolist()):     # (the ndarray method: no wrapper per block)
        st.cost += s2 * float(rh[a0:a1].sum())
    st.n = int(use.sum())
    if not jac:
        return st
    w = _loss.weight(s, loss, c)
    if _native_normal is not None and len(r):
        # the compiled assembly (one pass over the groups, cpp/python/_normal.cpp)
        wfull = np.zeros(len(r))
        wfull[use] = w
        pb = np.array([b for b, k in zip(blocks, nuse) if k > 0], dtype=np.int64)
        st.pb = pb
        Jlc = Jl if nl else np.zeros((len(r), d, 0))
        A, bgv, Bb, Db, lb = _native_normal.assemble(
            np.ascontiguousarray(Jg, dtype=np.float64), np.ascontiguousarray(Jlc, dtype=np.float64),
            np.ascontiguousarray(rw, dtype=np.float64),
            np.zeros(0) if W is None else np.ascontiguousarray(W, dtype=np.float64), wfull,
            np.flatnonzero(free).astype(np.int64),
            np.concatenate(([0], ends)).astype(np.int64))
        nz = nuse > 0
        st.A, st.bg = A, bgv
        if nz.all():                       # (no copies when every block has used points)
            st.Bb, st.Db, st.lb = Bb, Db, lb
        else:
            st.Bb, st.Db, st.lb = Bb[nz], Db[nz], lb[nz]
        return st
    sw = np.sqrt(w)[:, None]
    alluse = st.n == len(r)            # skip the copies of fancy indexing when nothing is masked
    ru = (rw if alluse else rw[use]) * sw
    if nf:
        Jg = Jg if alluse else Jg[use]
        Jg = Jg if nf == len(free) else Jg[:, :, free]
    else:
        Jg = np.zeros((st.n, d, 0))
    Jl = (Jl if alluse else Jl[use]) if nl else np.zeros((st.n, d, 0))
    if W is not None:
        Wu = W if alluse else W[use]
        Jg = Wu @ Jg
        Jl = Wu @ Jl
    if loss != "linear":               # unit weights otherwise (multiplying by 1 is exact)
        Jg = Jg * sw[:, :, None]
        Jl = Jl * sw[:, :, None]
    mrows = Jg.shape[0] * d
    Jg2 = Jg.reshape(mrows, nf)
    ru2 = ru.reshape(-1)
    st.A = Jg2.T @ Jg2
    st.bg = -Jg2.T @ ru2
    pb = np.array([b for b, k in zip(blocks, nuse) if k > 0], dtype=np.int64)
    st.pb = pb
    if nl and len(pb):
        nz = nuse > 0
        idx = us[nz]
        st.Bb = np.add.reduceat(np.einsum("kdi,kdj->kij", Jg, Jl), idx, axis=0)
        st.Db = np.add.reduceat(np.einsum("kdi,kdj->kij", Jl, Jl), idx, axis=0)
        st.lb = -np.add.reduceat(np.einsum("kdi,kd->ki", Jl, ru), idx, axis=0)
    else:
        st.Bb = np.zeros((len(pb), nf, nl))
        st.Db = np.zeros((len(pb), nl, nl))
        st.lb = np.zeros((len(pb), nl))
    return st


def _batch_inv_spd(M):
    """Inverses of a stack of SPD matrices (per-matrix fallback as :func:`_safe_inv_spd`)."""
    if len(M) == 0:
        return M.copy()
    try:
        np.linalg.cholesky(M)
        return np.linalg.inv(M)
    except np.linalg.LinAlgError:
        return np.stack([_safe_inv_spd(m) for m in M])


def _step(problem, st, lam, nf, nl):
    """Damped Schur solve; returns δg (free), δl (P, nl) for the blocks ``st.pb``, predicted
    cost decrease."""
    if _native_normal is not None and hasattr(_native_normal, "schur_step"):
        # compiled (cpp/python/_normal.cpp); None where a factorisation fails: the fallbacks below
        P = len(st.pb) if nl else 0
        out = _native_normal.schur_step(
            np.ascontiguousarray(st.A, dtype=np.float64), np.ascontiguousarray(st.bg, dtype=np.float64),
            np.ascontiguousarray(st.Bb, dtype=np.float64).reshape(P, nf, nl),
            np.ascontiguousarray(st.Db, dtype=np.float64).reshape(P, nl, nl),
            np.ascontiguousarray(st.lb, dtype=np.float64).reshape(P, nl), float(lam))
        if out is not None:
            dg, dl, pred = out
            if P == len(st.pb):
                return dg, dl, pred
            return dg, np.zeros((len(st.pb), nl)), pred
    return _step_fallback(st, lam, nf, nl)


class _Pieces:
    """The normal-equation pieces of a state (what :func:`_step_fallback` reads)."""

    __slots__ = ("A", "bg", "Bb", "Db", "lb", "pb")


def _native_step_fallback(nf, nl):
    """The compiled run's step where its factorisation fails (``raycal.core._lm``):
    :func:`_step_fallback` on the state's pieces, ``None`` where that raises ``LinAlgError``
    (the Python loop's failed step, damped more)."""
    def step(A, bg, Bb, Db, lb, lam):
        st = _Pieces()
        st.A, st.bg, st.Bb, st.Db, st.lb = A, bg, Bb, Db, lb
        st.pb = range(len(lb))
        try:
            dg, dl, pred = _step_fallback(st, lam, nf, nl)
        except np.linalg.LinAlgError:
            return None
        return (np.ascontiguousarray(dg, dtype=np.float64),
                np.ascontiguousarray(dl, dtype=np.float64).reshape(-1), float(pred))
    return step


def _step_fallback(st, lam, nf, nl):
    """:func:`_step` in NumPy (the reference, and the fallbacks where a factorisation fails:
    per-block pseudo-inverse, least squares of the scaled reduced system)."""
    A = st.A
    bg = st.bg
    dA = np.diag(A).copy()
    Ad = A + np.diag(lam * dA + 1e-12 * np.maximum(dA, 1e-300))
    S = Ad.copy()
    rhs = bg.copy()
    Dinv = None
    if nl and len(st.pb):
        Db = st.Db
        dD = np.diagonal(Db, axis1=1, axis2=2)
        fl = 1e-12 * np.maximum(dD.max(axis=1), 1e-300)
        Dd = Db.copy()
        ii = np.arange(nl)
        Dd[:, ii, ii] += lam * dD + fl[:, None]
        Dinv = _batch_inv_spd(Dd)
        BD = st.Bb @ Dinv
        S -= np.einsum("bij,bkj->ik", BD, st.Bb)
        rhs -= np.einsum("bij,bj->i", BD, st.lb)
    dg = _solve_spd(S, rhs) if nf else np.zeros(0)
    pred = float(dg @ bg)
    dlam = float(dg @ (lam * dA * dg))
    if Dinv is not None:
        v = st.lb - np.einsum("bij,i->bj", st.Bb, dg)
        dl = np.einsum("bij,bj->bi", Dinv, v)
        pred += float(np.sum(dl * st.lb))
    else:
        dl = np.zeros((len(st.pb), nl))
    # predicted decrease of 2× cost model: 2 δᵀb − δᵀHδ  = δᵀb + δᵀ λ diag δ  (δ solves (H+λD)δ=b)
    return dg, dl, 0.5 * (pred + dlam)


def levenberg_marquardt(problem: ResidualProblem, g, L, *, free=None, bounds=None, active=None,
                        masks=None, loss="linear", loss_scale=2.0, sigma=1.0, max_iter=100,
                        tol=1e-10, lam0=1e-3, raw=None):
    """One robust LM run at fixed inlier masks and fixed noise scale ``sigma``. A trial step
    that leaves a used point without a residual (NaN: outside the model's valid domain) is
    refused like a cost increase, so the iterate keeps every used point inside the domain.

    ``raw``: the problem's residuals and Jacobians at ``(g, L)`` if already known (the ``raw``
    attribute of a returned state), so the start point is not evaluated again.
    Returns ``(g, L, state, iterations, converged)``."""
    g = np.array(g, dtype=np.float64)
    L = np.array(L, dtype=np.float64).reshape(problem.n_blocks, problem.n_local)
    ng, nl = problem.n_global, problem.n_local
    free = np.ones(ng, bool) if free is None else np.asarray(free, bool)
    nf = int(free.sum())
    lo, hi = (np.full(ng, -np.inf), np.full(ng, np.inf)) if bounds is None else bounds
    active = np.ones(problem.n_blocks, bool) if active is None else active
    lam = lam0
    it0 = 1
    # the compiled loop where the problem and the loss allow it (lm_native: the same iterate)
    nat = _lm_native.run(problem, g, L, free=free, lo=lo, hi=hi, active=active, masks=masks,
                         loss=loss, loss_scale=loss_scale, sigma=sigma, max_iter=max_iter,
                         tol=tol, lam=lam0, step=_native_step_fallback(nf, nl)
                         ) if masks is not None else None
    if nat is not None:
        g, L, it_n, conv_n, lam_n, fallback, pieces = nat
        if not fallback:
            return g, L, _lm_native.as_state(problem, pieces, _Raw, _State), it_n, conv_n
        # a failed factorisation: the Python fallbacks go on from there
        st = _evaluate(problem, g, L, active, masks, True, loss, loss_scale, sigma, free)
        lam, it0 = lam_n, it_n
    else:
        st = _evaluate(problem, g, L, active, masks, True, loss, loss_scale, sigma, free, raw=raw)
    converged = False
    it = 0
    for it in range(it0, max_iter + 1):
        try:
            dg, dl, pred = _step(problem, st, lam, nf, nl)
        except np.linalg.LinAlgError:      # damped system not solvable in float64: more damping
            dg = dl = None
        if dg is None or not (np.all(np.isfinite(dg)) and np.all(np.isfinite(dl))):
            lam *= 5.0
            if lam > 1e12:
                break
            continue
        g_new = g.copy()
        g_new[free] += dg
        g_new = problem.normalize_global(np.clip(g_new, lo, hi))
        L_new = L.copy()
        if len(st.pb) and nl:
            L_new[st.pb] += dl
        L_new = problem.normalize_local(L_new)
        ok = bool(np.all(np.isfinite(g_new)) and np.all(np.isfinite(L_new[active])))
        if ok:
            try:
                st_new = _evaluate(problem, g_new, L_new, active, masks, True, loss, loss_scale,
                                   sigma, free)
            except (np.linalg.LinAlgError, ValueError, FloatingPointError, ZeroDivisionError):
                ok = False            # the trial point is outside the model's domain
        ok = ok and np.isfinite(st_new.cost) and st_new.cost <= st.cost and st_new.n == st.n
        if ok:
            rel = (st.cost - st_new.cost) / max(st.cost, 1e-300)
            g, L, st = g_new, L_new, st_new
            lam = max(lam / 3.0, 1e-12)
            if rel < tol or (pred <= tol * max(st.cost, 1e-300)):
                converged = True
                break
        else:
            lam *= 5.0
            if lam > 1e12:
                converged = pred <= 1e-10 * max(st.cost, 1e-300)
                break
    return g, L, st, it, converged


#: sigma clipping trusts the RMS of the inliers unless it exceeds this many robust (median-based)
#: σ — for Gaussian residuals the ratio is ≈ 1, for heavy-tailed model error 1.5–2.5; beyond 3
#: the RMS is dominated by gross outliers
GROSS_RMS_FACTOR = 3.0

#: relative cost decrease at which a rejection round's robust LM stops while the inlier set is
#: still moving (Ceres' default function tolerance): a slowly converging model (the rational one's
#: flat numerator/denominator valley) does not pay a full convergence per round; the stable inlier
#: set is confirmed by one round at the full tolerance, and the polish converges to ``tol``
ROUND_TOL = 1e-6


def solve(problem: ResidualProblem, g0, L0=None, *, free=None, bounds=None, active=None,
          loss="huber", loss_scale=2.0, outlier_p=1e-4, max_outlier_rounds=6,
          min_block_inliers=None, max_iter=200, tol=1e-10, reject=True,
          sigma_known=None, covariance=True) -> Solution:
    """Robust solve with iterative outlier rejection, final least-squares polish and covariance.

    ``free``: mask of estimated global parameters (others fixed at ``g0``). ``bounds``: ``(lo, hi)``.
    ``active``: initially used blocks. ``sigma_known``: whitening gives true covariances (default:
    the problem has ``sqrt_info`` for every block)."""
    ng, nl, B, d = problem.n_global, problem.n_local, problem.n_blocks, problem.dim
    g = np.array(g0, dtype=np.float64)
    L = np.zeros((B, nl)) if L0 is None else np.array(L0, dtype=np.float64).reshape(B, nl)
    free = np.ones(ng, bool) if free is None else np.asarray(free, bool).copy()
    active = np.ones(B, bool) if active is None else np.asarray(active, bool).copy()
    if min_block_inliers is None:
        min_block_inliers = max(1, (nl + d - 1) // d + 1)
    if sigma_known is None:
        sigma_known = all(problem.sqrt_info(b) is not None for b in range(B))
    blocks0 = [b for b in range(B) if active[b]]
    # the start point with Jacobians: its residuals give the first masks and noise scale, and
    # the first LM run starts from the same evaluation
    raw = _lm_native.raw_at(problem, g, L, blocks0, _Raw) or _Raw(problem, g, L, blocks0, True)
    r0, sizes0 = raw.r, raw.sizes
    masks = [None] * B
    wn0 = {}
    ok0 = np.all(np.isfinite(r0), axis=1)
    wnall = raw.wn
    for b, s0, s1 in zip(blocks0, np.cumsum(sizes0) - sizes0, np.cumsum(sizes0)):
        masks[b] = ok0[s0:s1]
        wn0[b] = wnall[s0:s1]
    for b in range(B):
        if masks[b] is None:
            masks[b] = np.zeros(0, bool)
    k = float(np.sqrt(_loss.chi2_quantile(1.0 - outlier_p, d)))
    history = []
    total_it = 0
    converged = False
    # without rejection the rounds only re-admit points (see below)
    rounds = max_outlier_rounds
    # rounds run to ROUND_TOL while the inlier set moves; once it is stable, one more round at
    # the full tolerance confirms it (the inlier set is then a fixed point of a converged robust
    # fit, as when every round converges fully; a confirmation round is not counted in
    # ``max_outlier_rounds``)
    tight = not reject
    rnd = 0
    first = True
    while rnd < rounds:
        # noise scale for the robust loss: estimated from the residuals, also when covariances
        # are given (then σ̂ ≈ 1 if they are right; mis-scaled ones must not reject everything)
        if first:               # the residuals at the start point are known already
            wnr = wn0
        else:                   # those of the point the last round ended at
            wnr = st.wn
        allw = np.concatenate([wnr[b][masks[b]] for b in range(B) if active[b]] or [np.zeros(0)])
        sig = max(_loss.robust_sigma(allw, d), 1e-12)
        if sigma_known:
            sig = max(sig, 1.0)
        g, L, st, it, converged = levenberg_marquardt(
            problem, g, L, free=free, bounds=bounds, active=active, masks=masks, loss=loss,
            loss_scale=loss_scale, sigma=sig, max_iter=max_iter,
            tol=tol if tight else max(tol, ROUND_TOL), raw=raw)
        first = False
        raw = st.raw
        total_it += it
        if not reject:
            # a point outside the model's domain at the start (NaN residual: a pixel beyond the
            # monotonic limit or the field) is not dropped for good: once the solution has
            # brought it inside, it is used and the minimisation goes on. (Within one LM run a
            # step that pushes a used point out of the domain is refused, see
            # levenberg_marquardt, so points only ever come in.)
            grown = False
            for b in range(B):
                if active[b]:
                    new = masks[b] | np.isfinite(st.wn[b])
                    grown |= not np.array_equal(new, masks[b])
                    masks[b] = new
            if not grown:
                break
            rnd += 1
            continue
        # new inlier sets: |W r| > k σ̂, σ̂ the RMS (per coordinate) of the current inliers —
        # sigma clipping, which tolerates heavier-than-Gaussian tails (model error) better than
        # a median-based σ — but at most GROSS_RMS_FACTOR robust (median) σ: in the first round
        # the inliers are all points, and gross outliers (a fifth of the points hundreds of
        # pixels off) would inflate the RMS until nothing is rejected and the final
        # least-squares polish is pulled away
        allw = np.concatenate([st.wn[b][masks[b]] for b in range(B) if active[b]] or [np.zeros(0)])
        allw = allw[np.isfinite(allw)]
        sig = float(np.sqrt(np.mean(allw ** 2) / d)) if allw.size else 1.0
        if allw.size:
            sig = min(sig, GROSS_RMS_FACTOR * _loss.robust_sigma(allw, d))
        sig = max(sig, 1e-12)
        if sigma_known:
            sig = max(sig, 1.0)
        changed = False
        for b in range(B):
            if not active[b]:
                continue
            wn = st.wn[b]
            new = np.isfinite(wn) & (wn <= k * sig)
            if new.sum() < min_block_inliers:
                active[b] = False
                changed = True
                continue
            if not np.array_equal(new, masks[b]):
                changed = True
                masks[b] = new
        history.append({"round": rnd, "sigma": sig, "iterations": it,
                        "inliers": int(sum(masks[b].sum() for b in range(B) if active[b]))})
        if not changed:
            if tight:
                break
            tight = True
            continue
        rnd += 1
    # final plain least-squares polish on the inliers (not needed after a converged plain
    # least-squares run without rejection: it would restart the same minimisation at its end)
    if reject or loss != "linear" or not converged:
        g, L, st, it, conv2 = levenberg_marquardt(
            problem, g, L, free=free, bounds=bounds, active=active, masks=masks, loss="linear",
            sigma=1.0, max_iter=max_iter, tol=tol, raw=raw)
        total_it += it
        converged = conv2
    n_obs = d * st.n
    n_free = int(free.sum()) + nl * int(active.sum())
    dof = max(n_obs - n_free, 1)
    ssq = sum(float(np.sum(st.wn[b][masks[b]] ** 2)) for b in range(B) if active[b])
    sigma0 = float(np.sqrt(ssq / dof))
    # variance-factor test: given covariances that the residuals contradict (σ0² outside
    # 1 ± 4·√(2/dof)) are rescaled by σ0², and the solution says so
    scale = sigma0 ** 2
    cov_ok = True
    if sigma_known:
        cov_ok = abs(sigma0 ** 2 - 1.0) <= 4.0 * np.sqrt(2.0 / dof)
        scale = 1.0 if cov_ok else sigma0 ** 2
    cov_g = cov_l = None
    undetermined = np.zeros(0, np.int64)
    if covariance:
        # the polish is plain least squares at unit σ: its final state holds the normal matrix
        cov_g, cov_l, undetermined = _covariance(problem, g, L, active, masks, free, scale, st)
    Lout = L.copy()
    Lout[~active] = np.nan
    inl = [masks[b] if active[b] else np.zeros_like(masks[b]) for b in range(B)]
    return Solution(g=g, L=Lout, converged=bool(converged), iterations=total_it, cost=st.cost,
                    residuals=[st.r[b] for b in range(B)], whitened_norm=[st.wn[b] for b in range(B)],
                    inliers=inl, active=active, sigma0=sigma0, sigma_known=bool(sigma_known),
                    n_obs=n_obs, n_free=n_free, cov_global=cov_g, cov_local=cov_l, history=history,
                    undetermined=[int(i) for i in undetermined],
                    message="" if cov_ok else (f"the given point covariances disagree with the "
                                               f"residuals (sigma0 = {sigma0:.3g}); covariance "
                                               f"scaled by sigma0²"))


def _covariance(problem, g, L, active, masks, free, scale, st=None):
    ng, nl, B = problem.n_global, problem.n_local, problem.n_blocks
    if st is None or not hasattr(st, "A"):
        st = _evaluate(problem, g, L, active, masks, True, "linear", 1.0, 1.0, free)
    nf = int(free.sum())
    S = st.A.copy()
    Dinv = None
    if nl and len(st.pb):
        Dinv = _batch_inv_spd(st.Db)
        S -= np.einsum("bij,bjk,blk->il", st.Bb, Dinv, st.Bb)
    Sinv = _safe_inv_spd(S) if nf else np.zeros((0, 0))
    und = _undetermined(S, Sinv) if nf else np.zeros(0, bool)
    cov_g = np.zeros((ng, ng))
    cov_g[np.ix_(free, free)] = scale * Sinv
    # parameters in the numerical null space of S: the (pseudo-)inverse would give them a
    # finite σ the data do not support — σ = inf, correlations NaN
    gi = np.flatnonzero(free)[und]
    cov_g[gi, :] = np.nan
    cov_g[:, gi] = np.nan
    cov_g[gi, gi] = np.inf
    cov_l = np.full((B, nl, nl), np.nan)
    if Dinv is not None:
        X = Dinv @ np.swapaxes(st.Bb, 1, 2)          # (P, nl, nf)
        cov_l[st.pb] = scale * (Dinv + X @ Sinv @ np.swapaxes(X, 1, 2))
    return cov_g, cov_l, gi


#: an eigenvalue of the unit-diagonal normal matrix below RANK_RTOL × its size × float64 ε is not
#: known to one digit (forming JᵀJ loses that much): its direction is not determined by the data
RANK_RTOL = 1e3


def symmetric_eig(A):
    """``eigh`` of a symmetric matrix, with the SVD as the fallback where LAPACK's divide and
    conquer does not converge (badly scaled normal matrices): for a positive semi-definite
    matrix the singular values and vectors are its eigenvalues and eigenvectors."""
    try:
        return np.linalg.eigh(A)
    except np.linalg.LinAlgError:
        import scipy.linalg
        U, sv, _ = scipy.linalg.svd(A, lapack_driver="gesvd")
        return sv[::-1], U[:, ::-1]


def _undetermined(S, Sinv):
    """Mask of the free global parameters that the data cannot determine: those with a share
    > 1e-4 in the eigenvectors of the scaled ``S`` whose eigenvalue is numerically zero."""
    d = np.sqrt(np.maximum(np.diag(S), 0.0))
    n = len(S)
    tol = RANK_RTOL * n * np.finfo(float).eps
    zero_col = d <= 1e-300 * max(d.max(), 1e-300)
    ds = np.where(zero_col, 1.0, d)
    # cheap tests first (O(n²)): a near-null direction inflates some diagonal of the scaled
    # inverse; a pseudo-inverse (singular S) leaves diag(S S⁺) < 1 on the null directions
    vif = np.diag(Sinv) * ds * ds
    proj = np.einsum("ij,ji->i", S, Sinv)
    if (not zero_col.any() and np.all(np.isfinite(vif)) and vif.max() < 1.0 / (n * tol)
            and np.all(np.abs(proj - 1.0) < 1e-6)):
        return np.zeros(n, bool)
    Ss = S / ds[:, None] / ds[None, :]
    Ss[zero_col, :] = 0.0
    Ss[:, zero_col] = 0.0
    w, V = symmetric_eig(Ss)
    null = w <= tol * max(w.max(), 1e-300)
    return zero_col | (np.sum(V[:, null] ** 2, axis=1) > 1e-4)
