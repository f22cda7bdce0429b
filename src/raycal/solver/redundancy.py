"""Redundancy numbers and the refit after a change of the inlier set (data snooping's solver side).

**Per-point cofactors, sparsely.** With whitened Jacobians ``J_k = [G_k | H_k]`` of point ``k``
in block ``b`` (``G`` the free global columns, ``H`` the block's local ones) and the arrow normal
matrix ``N = [[A, B], [Bᵀ, D]]`` (``D`` block diagonal), the inverse's blocks are
``S⁻¹``, ``−S⁻¹ B_b D_b⁻¹`` and ``D_b⁻¹ + D_b⁻¹ B_bᵀ S⁻¹ B_b D_b⁻¹`` (``S = A − Σ B_b D_b⁻¹ B_bᵀ``),
so the ``d × d`` block of the hat matrix ``J N⁻¹ Jᵀ`` at point ``k`` is

    h_k = H_k D_b⁻¹ H_kᵀ + Z_k S⁻¹ Z_kᵀ,      Z_k = G_k − H_k D_b⁻¹ B_bᵀ,

O(n_points · n_global²) and no ``n_obs × n_obs`` matrix. The residual cofactor of a point in the
adjustment is ``Q_k = I − h_k`` (its diagonal: the redundancy numbers ``r_i = diag(Q_vv P)``,
summing to the redundancy ``f``); the prediction cofactor of a point left out is ``I + h_k``.
``S`` is inverted on its determined subspace (pseudo-inverse of the scaled matrix), so
undeterminable parameters do not make every point look untestable.
"""
from __future__ import annotations

import numpy as np

from . import lm as _lm
from . import lm_native
from .problem import Solution


def _pinv_scaled(S):
    if not np.all(np.isfinite(S)):
        raise np.linalg.LinAlgError("the normal matrix is not finite")
    dd = np.diag(S)
    # a column without information (diagonal zero, or negative by round-off in a Schur
    # complement) is a null direction: scaled by 1 and zeroed (dividing by its √1e-300 overflowed)
    zero = dd <= 1e-300 * max(dd.max(), 1e-300)
    d = np.where(zero, 1.0, np.sqrt(np.where(zero, 1.0, dd)))
    Ss = S / d[:, None] / d[None, :]
    Ss[zero, :] = 0.0
    Ss[:, zero] = 0.0
    w, V = _lm.symmetric_eig(Ss)
    keep = w > _lm.RANK_RTOL * len(S) * np.finfo(float).eps * max(w.max(), 1e-300)
    inv = (V[:, keep] / w[keep]) @ V[:, keep].T
    return inv / d[:, None] / d[None, :]


def _block_sums(X, sizes):
    """Sums of the per-point terms ``X (K, ...)`` over each block's consecutive points
    (``sizes``): the sums of ``np.add.at(zeros, bid, X)`` in the same order (a reduction over
    the leading axis adds row after row; 0 + s normalises a −0 as ``add.at`` from zeros does),
    without ``add.at``'s slow indexed loop."""
    out = np.zeros((len(sizes),) + X.shape[1:])
    if X.size and X[0].size < 2:            # a 1-element row would be summed pairwise
        np.add.at(out, np.repeat(np.arange(len(sizes)), sizes), X)
        return out
    s = 0
    for i, n in enumerate(sizes):
        if n:
            out[i] += X[s:s + n].sum(axis=0)
        s += int(n)
    return out


def _pinv_blocks(Db):
    """Pseudo-inverses of a stack of symmetric blocks (numpy's batched ``pinv``: per matrix the
    same LAPACK call and cut-off as one at a time)."""
    return np.linalg.pinv(Db, hermitian=True) if len(Db) else Db.copy()


def _whitened(problem, g, L, active, free, masks):
    """The active blocks and their stacked whitened design:
    ``(blocks, raw, W, G, H, e, fin, inm, bid)`` with ``W`` the whitening,
    ``G = W J_global[:, free]``, ``H = W J_local``, ``e`` the whitened residuals, ``fin`` the
    points whose residual and Jacobians are finite, ``inm`` those of them in ``masks`` and
    ``bid`` each point's index among the active blocks."""
    d, nl = problem.dim, problem.n_local
    blocks = [b for b in range(problem.n_blocks) if active[b]]
    L = np.where(np.isfinite(L), L, 0.0)
    raw = lm_native.raw_at(problem, g, L, blocks, _lm._Raw) or _lm._Raw(problem, g, L, blocks, True)
    n = len(raw.r)
    W = np.broadcast_to(np.eye(d), (n, d, d)) if raw.W is None else raw.W
    G = W @ raw.Jg[:, :, np.asarray(free, bool)]
    H = W @ raw.Jl if nl else np.zeros((n, d, 0))
    e = raw.rw
    fin = (np.all(np.isfinite(e), 1) & np.all(np.isfinite(G.reshape(n, -1)), 1)
           & np.all(np.isfinite(H.reshape(n, -1)), 1))
    inm = np.concatenate([masks[b] for b in blocks]) & fin
    bid = np.repeat(np.arange(len(blocks)), raw.sizes)
    return blocks, raw, W, G, H, e, fin, inm, bid


def hat_blocks(problem, g, L, active, masks, free):
    """``{block: (h (K, d, d), e (K, d))}`` for every active block: the hat-matrix block of each
    point (see the module docstring; NaN where the residual or Jacobian is not finite) and its
    whitened residual, with the normal matrix built from the points in ``masks``."""
    d, nl = problem.dim, problem.n_local
    blocks, raw, W, G, H, e, fin, inm, bid = _whitened(problem, g, L, active, free, masks)
    G0, H0 = np.where(fin[:, None, None], G, 0.0), np.where(fin[:, None, None], H, 0.0)
    Gm, Hm = G0 * inm[:, None, None], H0 * inm[:, None, None]
    nat = getattr(_lm._native_normal, "hat_sums", None)
    if nat is not None and nl:          # the same sums in numpy's order, compiled
        A, Bb, Db = nat(np.ascontiguousarray(Gm), np.ascontiguousarray(Hm),
                        np.asarray(raw.sizes, np.int64))
    else:
        A = np.einsum("kdi,kdj->ij", Gm, Gm)
        Bb = _block_sums(np.einsum("kdi,kdj->kij", Gm, Hm), raw.sizes)
        Db = _block_sums(np.einsum("kdi,kdj->kij", Hm, Hm), raw.sizes)
    Dinv = _pinv_blocks(Db) if nl else Db
    S = A - (np.einsum("bij,bjk,blk->il", Bb, Dinv, Bb) if nl else 0.0)
    Sinv = _pinv_scaled(S) if len(S) else S
    HD = H0 @ Dinv[bid] if nl else H0
    Z = G0 - (HD @ np.swapaxes(Bb, 1, 2)[bid] if nl else 0.0)
    h = np.einsum("kdi,kei->kde", HD, H0) + Z @ Sinv @ np.swapaxes(Z, 1, 2)
    h[~fin] = np.nan
    out = {}
    ends = np.cumsum(raw.sizes)
    for b, s1, k in zip(blocks, ends, raw.sizes):
        out[b] = (h[s1 - k:s1], e[s1 - k:s1])
    return out


def refit(problem, sol: Solution, masks, active, *, free, bounds=None, max_iter=5,
          tol=1e-10) -> Solution:
    """The solution after the inlier set changed to ``masks``/``active``: a few plain
    least-squares LM iterations warm-started at ``sol``, then σ0, the variance-factor check and
    the covariance exactly as :func:`raycal.solver.solve` ends (``converged``: of these
    iterations)."""
    B, nl, d = problem.n_blocks, problem.n_local, problem.dim
    free = np.asarray(free, bool)
    L0 = np.where(np.isfinite(sol.L), sol.L, 0.0)
    g, L, st, it, conv = _lm.levenberg_marquardt(
        problem, sol.g, L0, free=free, bounds=bounds, active=active, masks=masks, loss="linear",
        sigma=1.0, max_iter=max_iter, tol=tol)
    n_obs = d * st.n
    n_free = int(free.sum()) + nl * int(active.sum())
    dof = max(n_obs - n_free, 1)
    ssq = sum(float(np.sum(st.wn[b][masks[b]] ** 2)) for b in range(B) if active[b])
    sigma0 = float(np.sqrt(ssq / dof))
    scale, cov_ok = sigma0 ** 2, True
    if sol.sigma_known:
        cov_ok = abs(sigma0 ** 2 - 1.0) <= 4.0 * np.sqrt(2.0 / dof)
        scale = 1.0 if cov_ok else sigma0 ** 2
    cov_g, cov_l, und = _lm._covariance(problem, g, L, active, masks, free, scale, st)
    Lout = L.copy()
    Lout[~active] = np.nan
    inl = [masks[b] if active[b] else np.zeros_like(masks[b]) for b in range(B)]
    return Solution(g=g, L=Lout, converged=bool(conv),
                    iterations=sol.iterations + it, cost=st.cost,
                    residuals=[st.r[b] for b in range(B)],
                    whitened_norm=[st.wn[b] for b in range(B)], inliers=inl, active=active,
                    sigma0=sigma0, sigma_known=sol.sigma_known, n_obs=n_obs, n_free=n_free,
                    cov_global=cov_g, cov_local=cov_l, history=sol.history,
                    undetermined=[int(i) for i in und],
                    message="" if cov_ok else (f"the given point covariances disagree with the "
                                               f"residuals (sigma0 = {sigma0:.3g}); covariance "
                                               f"scaled by sigma0²"))


def offset_test(problem, g, L, active, masks, free, groups, n_groups):
    """Pieces of the test for additional parameters ``δ_c`` (a constant ``d``-vector offset of
    the residuals of every point in group ``c``; ``groups`` per block, ``-1`` = none) against
    the fitted solution ``(g, L)`` (Baarda's test of an alternative hypothesis): with whitened
    residuals ``e``, the offsets' design ``C`` (rows ``W_k`` for the points of each group) and
    the residual cofactor ``Q = I − J N⁻¹ Jᵀ``,

        T = wᵀ M⁺ w,   w = Cᵀ e,   M = Cᵀ Q C = CᵀC − (CᵀJ) N⁻¹ (JᵀC),

    is the drop of the residual sum of squares when the offsets are added to the adjustment,
    ``σ² χ²(q)`` under the null hypothesis with ``q = rank M`` (what the model's own parameters
    absorb — a common offset is a principal point shift — is not counted). ``N⁻¹`` by the Schur
    structure; no ``n_obs × n_obs`` matrix.

    ``e`` is the residual of the adjustment linearised at ``(g, L)``: the whitened residual
    minus its least-squares part ``J N⁻¹ Jᵀ e`` (one Gauss–Newton step; nothing at a converged
    minimum, where ``Jᵀe = 0``), so that ``T`` is the linearised model's statistic wherever it
    is linearised — short of convergence, or at the truth (there ``e = Q ε``: exactly
    ``σ² χ²(q)``). Returns ``{"T", "q", "omega" (Σ|e|² of the points in the fit), "n_obs",
    "n_unknowns"}``."""
    d, nl = problem.dim, problem.n_local
    blocks, raw, W, G, H, e, fin, inm, bid = _whitened(problem, g, L, active, free, masks)
    grp = np.concatenate([np.asarray(groups[b]) for b in blocks])
    z = inm[:, None, None]
    G, H, Wm = np.where(z, G, 0.0), np.where(z, H, 0.0), np.where(z, W, 0.0)
    e = np.where(inm[:, None], e, 0.0)
    nb, nf, q = len(blocks), G.shape[2], n_groups * d
    A = np.einsum("kdi,kdj->ij", G, G)
    Bb = _block_sums(np.einsum("kdi,kdj->kij", G, H), raw.sizes)
    Db = _block_sums(np.einsum("kdi,kdj->kij", H, H), raw.sizes)
    Dinv = _pinv_blocks(Db) if nl else Db
    S = A - (np.einsum("bij,bjk,blk->il", Bb, Dinv, Bb) if nl else 0.0)
    Sinv = _pinv_scaled(S) if nf else S
    # the linearised residual e − J N⁻¹ Jᵀ e (N⁻¹ by the Schur structure)
    bg = np.einsum("kdi,kd->i", G, e)
    if nl:
        bl = _block_sums(np.einsum("kdi,kd->ki", H, e), raw.sizes)
        xg = Sinv @ (bg - np.einsum("bij,bj->i", Bb, np.einsum("bij,bj->bi", Dinv, bl)))
        xl = np.einsum("bij,bj->bi", Dinv, bl - np.einsum("bij,i->bj", Bb, xg))
        e = e - np.einsum("kdi,i->kd", G, xg) - np.einsum("kdi,ki->kd", H, xl[bid])
    else:
        e = e - np.einsum("kdi,i->kd", G, Sinv @ bg)
    e = np.where(inm[:, None], e, 0.0)
    sel = inm & (grp >= 0)
    # Cᵀ-sums per group: w (q,), CᵀC (q, q), CᵀG (q, nf), CᵀH per block (nb, q, nl)
    gs = grp[sel]
    Wt = np.swapaxes(Wm[sel], 1, 2)                       # (k, d, d): W_kᵀ
    w = np.zeros((n_groups, d))
    np.add.at(w, gs, np.einsum("kij,kj->ki", Wt, e[sel]))
    CC = np.zeros((n_groups, d, d))
    np.add.at(CC, gs, np.einsum("kij,kjl->kil", Wt, Wm[sel]))
    CG = np.zeros((n_groups, d, nf))
    np.add.at(CG, gs, Wt @ G[sel])
    CH = np.zeros((nb, n_groups, d, nl))
    np.add.at(CH, (bid[sel], gs), Wt @ H[sel])
    CG = CG.reshape(q, nf)
    CH = CH.reshape(nb, q, nl)
    M = np.zeros((q, q))
    for c in range(n_groups):
        M[c * d:(c + 1) * d, c * d:(c + 1) * d] = CC[c]
    if nl:
        CHD = CH @ Dinv                                   # (nb, q, nl)
        M -= np.einsum("bij,bkj->ik", CHD, CH)
        Z = CG - np.einsum("bij,bkj->ik", CHD, Bb)
    else:
        Z = CG
    M -= Z @ Sinv @ Z.T
    M = 0.5 * (M + M.T)
    ev, V = np.linalg.eigh(M)
    keep = ev > 1e-7 * max(ev.max(), 1e-300)
    wv = w.reshape(q)
    proj = V[:, keep].T @ wv
    T = float(np.sum(proj ** 2 / ev[keep]))
    return {"T": T, "q": int(keep.sum()), "omega": float(np.sum(e[inm] ** 2)),
            "n_obs": int(d * inm.sum()), "n_unknowns": int(nf + nl * nb)}
