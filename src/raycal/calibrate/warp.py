"""Imperfect targets in the parametric calibration: board warp and uncertain target points.

Two extensions of the reprojection problem of :mod:`.problem`, run after the flat-board
refinement of :func:`raycal.calibrate.calibrate` (its solution is the start):

**Board warp** (:class:`WarpProblem`): every planar target gets mrcal's two-parameter
paraboloid (:mod:`raycal.targets.warp`; sag ``s_x``, ``s_y`` of the centre relative to the
edges) as two more *global* parameters, shared by all views of that physical target, estimated
jointly with the intrinsics and poses by the same robust pipeline (loss, outlier rejection,
Schur complement over the poses, covariance). ``warp="auto"`` keeps a target's warp when

* it is *determinable*: its σ is finite (the warp is not in the numerical null space), and
* it is *significant*: ``T = ŵᵀ C_ŵ⁻¹ ŵ`` (χ²₂ under "the board is flat", ``C_ŵ`` already
  scaled by σ̂0² when σ is estimated) has ``p = exp(−T/2) < AUTO_ALPHA``.

The test is made on the flat fit's inliers by plain least squares (a few iterations from the
flat solution); a kept warp is then estimated by the full robust pipeline from the flat start.
Otherwise that target is flat and the fit is the flat one (re-solved without it where other
targets keep theirs). ``"paraboloid"`` keeps every planar target's warp; ``"none"`` skips the
stage.

**Uncertain target points** (:class:`TargetPointProblem`): a board's error is the *same* in
every view that sees it, so per-view weighting ``Σ_px + J_X Σ_X J_Xᵀ`` would treat a shared
error as independent and average it away over the views (too small a covariance). The honest
equivalent of the Gauss–Helmert model is to estimate a correction ``δ_j`` of every target point
as an unknown with the prior ``δ_j ~ N(0, Σ_X,j)`` (a pseudo-observation ``0 = δ_j``), the same
``δ_j`` in every view, and optionally a per-target scale ``(1 + s) X`` with ``s ~ N(0, σ_s²)``
(a printed board's scale). That is a bundle adjustment: the points are the sparse blocks (three
local parameters each, eliminated by the solver's Schur complement), the intrinsics, warp,
scales and all view poses are global. The stage runs on the inliers of the robust stage with
plain least squares. With unknown pixel σ the two groups of observations (pixels, target
priors) are balanced by variance-component estimation (Förstner): the redundancy of the prior
group is ``Σ_j (3 − tr(Σ_X,j⁻¹ C_δj))``, the pixels' the rest, and the pixel σ is re-estimated
from its own residuals and redundancy until it is stable.

Target point covariances come from the target (``extra["point_cov"]``, ``(M, 3, 3)`` m², as a
``raycal-stand/1`` file provides, or ``extra["point_sigma"]``, a per-coordinate σ in metres)
or from ``target_sigma`` (metres, every target), or else (unless ``warp="none"``) are estimated
from the data where they determine them (``estimate_sigma``, :mod:`.target_variance`); ``extra["scale_sigma"]`` (relative) adds the
scale unknown. Targets without any stay fixed (their corrections get a prior of
:data:`FIXED_SIGMA_M`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import DegenerateError, InputError
from ..geometry import so3
from ..solver import solve
from ..solver.problem import ResidualProblem, Solution
from ..targets.warp import N_PARAMS, basis
from .problem import ReprojectionProblem, _exp_and_left_jacobian, sqrt_info_from_cov

#: significance level of ``warp="auto"``: a warp is kept when flatness is rejected at this level
#: (strict: the default must not switch the warp on for a flat board more than 1 in 1000 times)
AUTO_ALPHA = 1e-3
#: σ (m) of the corrections of a target without stated uncertainty in a target-point adjustment
FIXED_SIGMA_M = 1e-9
#: BLAS threads of the stage: its dense products are small (≤ a few hundred columns), where a
#: multi-threaded BLAS on a shared machine waits for descheduled threads (10× slower measured
#: on 2 busy cores; the same reason as raycal.calibrate.freefunction.joint)
STAGE_BLAS_THREADS = 1
WARP_MODES = ("none", "paraboloid", "auto")
MIN_VIEW_POINTS = 6


# -- the warp problem -----------------------------------------------------------------------
def warp_layout(obs, used):
    """Planar targets seen by the used views → their column offset among the warp parameters,
    and per view ``(basis (K, 3, 2), offset)`` or ``None``."""
    offsets, per_view = {}, []
    for i, v in enumerate(obs.views):
        t = obs.targets[v.target]
        if not used[i] or t.name in offsets:
            continue
        if basis(t.points) is not None:
            offsets[t.name] = N_PARAMS * len(offsets)
    for v in obs.views:
        t = obs.targets[v.target]
        if t.name in offsets:
            per_view.append((basis(obs.object_points(v), reference=t.points), offsets[t.name]))
        else:
            per_view.append(None)
    return offsets, per_view


def n_per(per_view):
    """Parameters per column block of a layout's bases (``per_view`` entries ``(B (K, 3, k),
    offset)``): ``k`` — the warp's :data:`N_PARAMS`, or a per-view flex's
    (:mod:`raycal.calibrate.flex`)."""
    for pv in per_view or ():
        if pv is not None:
            return int(pv[0].shape[2])
    return N_PARAMS


def warped_data(data, per_view_w, g_warp):
    """``data`` with the estimated board warp baked into the object points (``per_view_w`` and
    the warp vector ``g_warp`` of :func:`warp_layout`; ``None``: unchanged)."""
    if per_view_w is None or g_warp is None or not np.any(g_warp):
        return list(data)
    out = []
    for (X, q, c), pv in zip(data, per_view_w):
        if pv is not None:
            X = X + pv[0] @ g_warp[pv[1]:pv[1] + N_PARAMS]
        out.append((X, q, c))
    return out


class WarpProblem(ReprojectionProblem):
    """:class:`ReprojectionProblem` plus ``N_PARAMS`` global warp parameters per planar target:
    ``g = [θ | w]``, object points ``X + B w`` (``B`` the per-point warp basis),
    ``∂e/∂w = −J_X R B``."""

    def __init__(self, model, views, per_view, n_warp):
        super().__init__(model, views)
        self.n_model = model.n_params
        self.n_global = self.n_model + int(n_warp)
        self.per_view = per_view
        self.n_per = n_per(per_view)

    def _with(self, g):
        return super()._with(np.asarray(g)[:self.n_model])

    def _stack_warp(self, blocks):
        key = tuple(blocks)
        if getattr(self, "_wkey", None) != key:
            Bs, cols = [], []
            for b in blocks:
                K = len(self.views[b][0])
                pv = self.per_view[b]
                Bs.append(np.zeros((K, 3, self.n_per)) if pv is None else pv[0])
                cols.append(np.full(K, -1 if pv is None else pv[1], np.int64))
            self._wkey = key
            self._wval = (np.concatenate(Bs), np.concatenate(cols))
        return self._wval

    def native_warp(self, blocks):
        """The warp basis and columns of ``blocks`` for the compiled LM run
        (:meth:`ReprojectionProblem.native_spec`)."""
        return self._stack_warp(blocks)

    def evaluate_stacked(self, g, L, jac, blocks=None):
        blocks = list(range(self.n_blocks)) if blocks is None else list(blocks)
        ng = self.n_global
        if not blocks:
            return np.zeros((0, 2)), np.zeros((0, 2, ng)), np.zeros((0, 2, 6)), np.zeros(0, np.int64)
        g = np.asarray(g, dtype=np.float64)
        nm = self.n_model
        m = self._with(g)
        X, obs, sizes, rep = self._stack(blocks)
        B, col = self._stack_warp(blocks)
        w = g[nm:]
        fused = getattr(m, "reproject_posed", None)    # the compiled pass (problem.py)
        out = fused(np.asarray(L, dtype=np.float64)[blocks], X, rep, obs, jacobians=jac,
                    warp=(B, col, w, ng)) if fused is not None else None
        if out is not None:
            return (out + (sizes,)) if jac else (out, None, None, sizes)
        has = col >= 0
        if has.any():
            ws = np.zeros((len(X), self.n_per))
            ws[has] = w[col[has][:, None] + np.arange(self.n_per)]
            X = X + np.einsum("kij,kj->ki", B, ws)
        Lb = np.asarray(L, dtype=np.float64)[blocks]
        if not jac:
            Y = np.einsum("...ij,...j->...i", so3.exp(Lb[:, :3])[rep], X) + Lb[rep, 3:]
            return obs - m.project(Y), None, None, sizes
        Rb, Jb = _exp_and_left_jacobian(Lb[:, :3])
        R = Rb[rep]
        Y = np.einsum("...ij,...j->...i", R, X)
        JR = -so3.skew(Y) @ Jb[rep]
        uv, JP, Jt = m.project(Y + Lb[rep, 3:], jacobians=True)
        Jl = -np.concatenate([JP @ JR, JP], axis=2)
        Jg = np.zeros((len(X), 2, ng))
        Jg[:, :, :nm] = -Jt
        if has.any():
            Jw = -(JP @ R) @ B                                   # (N, 2, 2)
            for c in np.unique(col[has]):
                rows = col == c
                Jg[rows, :, nm + c:nm + c + self.n_per] = Jw[rows]
        return obs - uv, Jg, Jl, sizes


def _warp_test(w, C):
    """``(T, p)`` of the χ²₂ test of ``w = 0`` with covariance ``C`` (``p = 1`` if undetermined)."""
    if not (np.all(np.isfinite(C)) and np.all(np.isfinite(w))):
        return float("nan"), 1.0
    try:
        T = float(w @ np.linalg.solve(C, w))
    except np.linalg.LinAlgError:
        return float("nan"), 1.0
    return T, float(math.exp(-0.5 * T))


def _strip(sol, nm, pose_cov=None):
    """A solution of an extended problem reduced to the model's parameters ``[:nm]``."""
    C = sol.cov_global
    return Solution(g=sol.g[:nm].copy(), L=sol.L, converged=sol.converged,
                    iterations=sol.iterations, cost=sol.cost, residuals=sol.residuals,
                    whitened_norm=sol.whitened_norm, inliers=sol.inliers, active=sol.active,
                    sigma0=sol.sigma0, sigma_known=sol.sigma_known, n_obs=sol.n_obs,
                    n_free=sol.n_free, cov_global=None if C is None else C[:nm, :nm].copy(),
                    cov_local=sol.cov_local if pose_cov is None else pose_cov,
                    message=sol.message, history=sol.history,
                    undetermined=[i for i in sol.undetermined if i < nm])


def _warp_entry(w, Cw, kept, p):
    sd = np.sqrt(np.clip(np.diag(Cw), 0, None)) if Cw is not None else np.full(N_PARAMS, np.nan)
    sag = [1e3 * float(x) for x in w]
    sig = [1e3 * float(s) if np.isfinite(s) else None for s in sd]
    det = all(s is not None for s in sig)
    if kept:
        return {"sag_mm": sag, "sigma_mm": sig, "estimated": True, "determined": det,
                "p_value": p}
    return {"sag_mm": [0.0, 0.0], "sigma_mm": [0.0, 0.0], "estimated": False,
            "tested_sag_mm": sag, "tested_sigma_mm": sig, "determined": det, "p_value": p}


# -- the target-point problem ---------------------------------------------------------------
def target_point_covariances(obs, target_sigma=None):
    """Per target name: ``(M, 3, 3)`` m² covariance of its points (or ``None``) and its relative
    scale σ (or ``None``). ``target_sigma`` (m) overrides every target's; ``0`` models none."""
    out = {}
    for name, t in obs.targets.items():
        M = len(t.points)
        cov = None
        if target_sigma is not None:
            if target_sigma > 0:
                cov = float(target_sigma) ** 2 * np.broadcast_to(np.eye(3), (M, 3, 3)).copy()
        elif "point_cov" in t.extra:
            cov = np.asarray(t.extra["point_cov"], dtype=np.float64).reshape(M, 3, 3)
        elif "point_sigma" in t.extra:
            s = np.asarray(t.extra["point_sigma"], dtype=np.float64)
            s = np.broadcast_to(s, (M,)) if s.ndim <= 1 else s
            cov = (s ** 2)[:, None, None] * np.eye(3)
        ss = None if target_sigma is not None and target_sigma == 0 else t.extra.get("scale_sigma")
        if ss is not None and not (math.isfinite(float(ss)) and float(ss) > 0):
            raise InputError(f"target {name!r}: scale_sigma must be a positive relative σ")
        if cov is not None:
            if not np.all(np.isfinite(cov)) or np.any(np.linalg.eigvalsh(cov)[:, 0] < -1e-24):
                raise InputError(f"target {name!r}: its point covariance must be finite and "
                                 "positive semi-definite")
        out[name] = (cov, None if ss is None else float(ss))
    return out


class TargetPointProblem(ResidualProblem):
    """Bundle adjustment over uncertain target points (see module). Blocks: the observed target
    points (local ``δ`` in metres, object frame). Globals: ``[θ | w | s | poses of the active
    views]``. Residual groups of a block: its observations ``q − π(R_v((1+s)X + B w + δ) + t_v)``
    (whitened by the view's ``cov_px`` or ``1/σ_px``) then its prior ``−Λ δ`` (``ΛᵀΛ = Σ_X⁻¹``)
    in two groups ``(a₀, a₁)``, ``(a₂, 0)``, and in a target's first block its scale prior
    ``(−s/σ_s, 0)``. The zero pads carry no information; :attr:`n_pad` counts them."""

    n_local = 3
    dim = 2

    def __init__(self, model, data, obs, views, masks, per_view, n_warp, covs, sigma_px=None):
        self.model = model
        self._m = model.copy()
        self.n_model = nm = model.n_params
        self.views_idx = list(views)
        scaled = [n for n in obs.targets if covs.get(n, (None, None))[1] is not None]
        self.scale_col = {n: nm + n_warp + k for k, n in enumerate(scaled)}
        self.scale_sigma = {n: covs[n][1] for n in scaled}
        self.pose_col = {v: nm + n_warp + len(scaled) + 6 * k for k, v in enumerate(self.views_idx)}
        self.n_global = nm + n_warp + len(scaled) + 6 * len(self.views_idx)
        self.n_warp = n_warp
        # blocks: (target, point index) observed by an inlier
        key_of, blocks = {}, []
        rows = []                                   # (block, view, k)
        for v in self.views_idx:
            t = obs.targets[obs.views[v].target]
            index = {int(i): k for k, i in enumerate(t.ids)}
            for k in np.flatnonzero(masks[v]):
                key = (t.name, index[int(obs.views[v].ids[k])])
                if key not in key_of:
                    key_of[key] = len(blocks)
                    blocks.append(key)
                rows.append((key_of[key], v, int(k)))
        if not blocks:
            raise DegenerateError("no inlier points to adjust the target points with")
        self.blocks = blocks
        self.key_of = key_of
        self.n_blocks = len(blocks)
        rows.sort(key=lambda r: r[0])
        self.o_block = np.array([r[0] for r in rows], np.int64)
        self.o_view = np.array([r[1] for r in rows], np.int64)
        self.o_k = np.array([r[2] for r in rows], np.int64)
        n_o = len(rows)
        self.X = np.stack([data[v][0][k] for _, v, k in rows])
        self.q = np.stack([data[v][1][k] for _, v, k in rows])
        self.n_per = k = n_per(per_view)
        self.B = np.zeros((n_o, 3, k))
        self.wcol = np.full(n_o, -1, np.int64)
        for j, (_, v, k) in enumerate(rows):
            pv = per_view[v] if per_view is not None else None
            if pv is not None and n_warp:
                self.B[j] = pv[0][k]
                self.wcol[j] = nm + pv[1]
        self.tname = [b[0] for b in blocks]
        self.scol = np.array([self.scale_col.get(obs.views[v].target, -1) for v in self.o_view])
        self.pcol = np.array([self.pose_col[v] for v in self.o_view])
        # prior whitening Λ = L⁻¹ (Σ_X = L Lᵀ) per block
        lam = []
        for name, p in blocks:
            cov = covs.get(name, (None, None))[0]
            C = FIXED_SIGMA_M ** 2 * np.eye(3) if cov is None else np.asarray(cov[p], float)
            C = C + 1e-30 * np.eye(3)
            lam.append(np.linalg.inv(np.linalg.cholesky(C)))
        self.Lam = np.array(lam)
        self.first_of = {}
        for b, (name, _) in enumerate(blocks):
            self.first_of.setdefault(name, b)
        self.n_obs_block = np.bincount(self.o_block, minlength=self.n_blocks)
        self.n_extra = np.full(self.n_blocks, 2)
        for name, b in self.first_of.items():
            if name in self.scale_col:
                self.n_extra[b] += 1
        self.n_pad = int(self.n_blocks + len(self.scale_col))
        self.covW = [data[v][2] for v in range(len(data))]
        self.set_sigma_px(sigma_px)
        # row layout: block b's observation rows, then its prior rows
        sizes = self.n_obs_block + self.n_extra
        self.sizes = sizes
        self.start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        ob_start = np.concatenate([[0], np.cumsum(self.n_obs_block)[:-1]])
        self.obs_row = self.start[self.o_block] + (np.arange(n_o) - ob_start[self.o_block])
        self.n_rows = int(sizes.sum())

    def set_sigma_px(self, sigma_px):
        """Whitening of the pixel observations: the views' ``cov_px``, or ``1/σ_px``."""
        Wo = np.broadcast_to(np.eye(2) / float(sigma_px), (len(self.o_k), 2, 2)).copy()
        for v in np.unique(self.o_view):
            c = self.covW[v]
            if c is not None:
                rows = self.o_view == v
                Wo[rows] = sqrt_info_from_cov(np.asarray(c)[self.o_k[rows]])
        self.Wo = Wo
        self._Wblocks = None

    def _with(self, g):
        m = self._m
        p = np.asarray(g[:self.n_model], dtype=np.float64)
        if not np.array_equal(m.params, p):
            m.params = p.copy()
            m._params_changed()
        return m

    def corrected_points(self, g, L):
        """Object points of every observation row: ``(1 + s) X + B w + δ``."""
        g = np.asarray(g, float)
        s = np.where(self.scol >= 0, g[np.maximum(self.scol, 0)], 0.0)
        ws = np.zeros((len(self.X), self.n_per))
        has = self.wcol >= 0
        if has.any():
            ws[has] = g[self.wcol[has][:, None] + np.arange(self.n_per)]
        return (1.0 + s)[:, None] * self.X + np.einsum("kij,kj->ki", self.B, ws) + \
            np.asarray(L, float)[self.o_block]

    def evaluate_stacked(self, g, L, jac, blocks=None):
        g = np.asarray(g, dtype=np.float64)
        L = np.asarray(L, dtype=np.float64)
        ng, nm = self.n_global, self.n_model
        m = self._with(g)
        Xe = self.corrected_points(g, L)
        P = g[self.pcol[:, None] + np.arange(6)]                # (n_o, 6) pose per row
        n = self.n_rows
        r = np.zeros((n, 2))
        Jg = np.zeros((n, 2, ng)) if jac else None
        Jl = np.zeros((n, 2, 3)) if jac else None
        ro = self.obs_row
        if jac:
            R, Jb = _exp_and_left_jacobian(P[:, :3])
        else:
            R = so3.exp(P[:, :3])
        Y0 = np.einsum("kij,kj->ki", R, Xe)
        if jac:
            uv, JP, Jt = m.project(Y0 + P[:, 3:], jacobians=True)
            JPR = JP @ R
            r[ro] = self.q - uv
            Jg[ro, :, :nm] = -Jt
            Jl[ro] = -JPR
            JRr = -so3.skew(Y0) @ Jb
            Jpose = -np.concatenate([JP @ JRr, JP], axis=2)      # (n_o, 2, 6)
            cols = self.pcol[:, None] + np.arange(6)
            Jg[ro[:, None], :, cols] = np.swapaxes(Jpose, 1, 2)
            has = self.wcol >= 0
            if has.any():
                Jw = -JPR[has] @ self.B[has]
                cw = self.wcol[has][:, None] + np.arange(self.n_per)
                Jg[ro[has][:, None], :, cw] = np.swapaxes(Jw, 1, 2)
            hs = self.scol >= 0
            if hs.any():
                Jg[ro[hs], :, self.scol[hs]] = -np.einsum("kij,kj->ki", JPR[hs], self.X[hs])
        else:
            r[ro] = self.q - m.project(Y0 + P[:, 3:])
        # priors
        a = -np.einsum("bij,bj->bi", self.Lam, L)                 # (B, 3)
        p0 = self.start + self.n_obs_block
        r[p0, :] = a[:, :2]
        r[p0 + 1, 0] = a[:, 2]
        if jac:
            Jl[p0, :, :] = -self.Lam[:, :2, :]
            Jl[p0 + 1, 0, :] = -self.Lam[:, 2, :]
        for name, b in self.first_of.items():
            if name in self.scale_col:
                c = self.scale_col[name]
                row = p0[b] + 2
                r[row, 0] = -g[c] / self.scale_sigma[name]
                if jac:
                    Jg[row, 0, c] = -1.0 / self.scale_sigma[name]
        sizes = self.sizes
        if blocks is not None and list(blocks) != list(range(self.n_blocks)):
            keep = np.zeros(self.n_blocks, bool)
            keep[list(blocks)] = True
            rows = np.repeat(keep, sizes)
            sizes = sizes[keep]
            r = r[rows]
            if jac:
                Jg, Jl = Jg[rows], Jl[rows]
        return r, Jg, Jl, sizes

    def evaluate(self, g, L, jac, blocks=None):
        blocks = list(range(self.n_blocks)) if blocks is None else list(blocks)
        r, Jg, Jl, sizes = self.evaluate_stacked(g, L, jac, blocks)
        out, s = [], 0
        for k in sizes:
            sl = slice(s, s + k)
            s += k
            out.append((r[sl], Jg[sl], Jl[sl]) if jac else (r[sl], None, None))
        return out

    def sqrt_info(self, b):
        if self._Wblocks is None:
            W = np.broadcast_to(np.eye(2), (self.n_rows, 2, 2)).copy()
            W[self.obs_row] = self.Wo
            self._Wblocks = W
        s = self.start[b]
        return self._Wblocks[s:s + self.sizes[b]]

    def normalize_global(self, g):
        g = g.copy()
        for c in self.pose_col.values():
            g[c:c + 3] = _wrap(g[c:c + 3])
        return g


def _wrap(r):
    from .problem import wrap_rotvec
    return wrap_rotvec(r)


def target_point_setup(model, data, obs, sol, g_full, free, per_view, offsets, kept, covs,
                       sigma_px):
    """The :class:`TargetPointProblem` on the inliers of the solution ``sol`` (``g_full``: its
    intrinsics and warp) and its start: ``(problem, g0, L0, free, (lo, hi))`` — the warps not
    kept fixed at zero, the point corrections at zero."""
    nm = model.n_params
    k = n_per(per_view)
    n_warp = k * len(offsets)
    views = [int(v) for v in np.flatnonzero(sol.active)]
    masks = [sol.inliers[v] & np.all(np.isfinite(sol.residuals[v]), axis=1)
             if sol.active[v] else None for v in range(len(data))]
    prob = TargetPointProblem(model, data, obs, views, masks, per_view if n_warp else None,
                              n_warp, covs, sigma_px=sigma_px)
    g0 = np.zeros(prob.n_global)
    g0[:nm + n_warp] = g_full[:nm + n_warp]
    for v in views:
        g0[prob.pose_col[v]:prob.pose_col[v] + 6] = sol.L[v]
    fr = np.ones(prob.n_global, bool)
    fr[:nm] = free
    for t, off in offsets.items():
        if t not in kept:
            fr[nm + off:nm + off + k] = False
            g0[nm + off:nm + off + k] = 0.0
    lo = np.full(prob.n_global, -np.inf)
    hi = np.full(prob.n_global, np.inf)
    lo[:nm], hi[:nm] = model.bounds()
    return prob, g0, np.zeros((prob.n_blocks, 3)), fr, (lo, hi)


@dataclass
class TargetAdjustment:
    """The target-point adjustment a calibration solved, at its solution: the problem (its
    observations, point priors ``Λ`` and pixel whitening exactly as solved), the globals
    ``g = [θ | w | s | poses]``, the point corrections ``delta`` (``(n_blocks, 3)`` m, object
    frame, row ``b`` of ``problem.blocks[b] = (target, point index)``) and the free globals.
    What a test of the same estimation problem linearises at (the model-error test): the
    corrections are unknowns with their priors as pseudo-observations, so their degrees of
    freedom are counted."""
    problem: TargetPointProblem
    g: np.ndarray
    delta: np.ndarray
    free: np.ndarray

    def corrections(self) -> dict:
        """``{target name: {point index: δ (3,) m}}`` of every adjusted point."""
        out = {}
        for (name, p), d in zip(self.problem.blocks, self.delta):
            out.setdefault(name, {})[int(p)] = np.asarray(d, float).copy()
        return out


def _adjust_targets(model, data, obs, sol, free, per_view, offsets, kept, covs, max_iter):
    """The target-point adjustment from the solution ``sol`` (its inliers, poses, warp in
    ``sol.g[nm:]``); returns ``(full g, L, solution in per-view form, report)``."""
    nm = model.n_params
    kp = n_per(per_view)
    n_warp = kp * len(offsets)
    views = [int(v) for v in np.flatnonzero(sol.active)]
    masks = [sol.inliers[v] & np.all(np.isfinite(sol.residuals[v]), axis=1)
             if sol.active[v] else None for v in range(len(data))]
    sigma_known = all(data[v][2] is not None for v in views)
    s_px = None if sigma_known else max(float(sol.sigma0), 1e-6)
    prob, g0, L0, fr, (lo, hi) = target_point_setup(model, data, obs, sol, sol.g_full, free,
                                                   per_view, offsets, kept, covs,
                                                   s_px if s_px else 1.0)
    n_px = 2 * len(prob.o_k)
    n_prior = 3 * prob.n_blocks + len(prob.scale_col)
    vce = []
    for it in range(8):
        s_solved = s_px
        s2 = solve(prob, g0, L0, free=fr, bounds=(lo, hi), loss="linear", reject=False,
                   max_iter=max_iter, sigma_known=True)
        scale = 1.0 if not s2.message else s2.sigma0 ** 2
        g0, L0 = s2.g, np.nan_to_num(s2.L)
        u = int(fr.sum()) + 3 * prob.n_blocks
        dof = max(n_px + n_prior - u, 1)
        prob.sqrt_info(0)
        Wr = prob._Wblocks
        r_all, _, _, _ = prob.evaluate_stacked(s2.g, s2.L, False)
        rw = np.einsum("kij,kj->ki", Wr, r_all)
        ssq_px = float(np.sum(rw[prob.obs_row] ** 2))
        ssq_prior = float(np.sum(rw ** 2)) - ssq_px
        Cd = s2.cov_local / scale                                   # unit-scale posterior of δ
        info = np.swapaxes(prob.Lam, 1, 2) @ prob.Lam               # Σ_X⁻¹ per point
        red_prior = float(np.sum(3.0 - np.einsum("bij,bji->b", info, Cd)))
        for name, c in prob.scale_col.items():
            red_prior += 1.0 - s2.cov_global[c, c] / scale / prob.scale_sigma[name] ** 2
        red_px = max(dof - red_prior, 1.0)
        vce.append({"sigma_px": s_px, "redundancy_px": red_px, "redundancy_targets": red_prior,
                    "sigma0_px_group": math.sqrt(ssq_px / red_px),
                    "sigma0_target_group": math.sqrt(ssq_prior / max(red_prior, 1e-9))})
        if sigma_known:
            break
        f = math.sqrt(ssq_px / red_px)
        s_new = s_px * f
        done = abs(f - 1.0) < 1e-3
        s_px = s_new
        if done:
            break
        prob.set_sigma_px(s_px)
    sigma0 = math.sqrt((ssq_px + ssq_prior) / dof)
    C = s2.cov_global / scale
    message = ""
    if sigma_known and abs(sigma0 ** 2 - 1.0) > 4.0 * math.sqrt(2.0 / dof):
        C = C * sigma0 ** 2
        message = (f"the given point and target covariances disagree with the residuals "
                   f"(sigma0 = {sigma0:.3g}); covariance scaled by sigma0²")
    # back to the per-view form calibrate() works with
    V = len(data)
    g = s2.g
    poses = np.full((V, 6), np.nan)
    pcov = np.full((V, 6, 6), np.nan)
    for v in views:
        c = prob.pose_col[v]
        poses[v] = g[c:c + 6]
        pcov[v] = C[c:c + 6, c:c + 6]
    delta = {b: s2.L[k] for k, b in enumerate(prob.blocks)}
    if not sigma_known and s_solved != s_px:
        prob.set_sigma_px(s_solved)          # the weights of the solution kept
    adjustment = TargetAdjustment(prob, np.asarray(s2.g, float).copy(),
                                  np.asarray(s2.L, float).copy(), fr.copy())
    residuals, wn = [None] * V, [None] * V
    m = model.with_params(g[:nm])
    for v in views:
        X, q, cov = data[v]
        t = obs.targets[obs.views[v].target]
        index = {int(i): k for k, i in enumerate(t.ids)}
        Xe = X.copy()
        sc = prob.scale_col.get(t.name)
        if sc is not None:
            Xe = (1.0 + g[sc]) * Xe
        if per_view is not None and per_view[v] is not None and n_warp:
            Bv, off = per_view[v]
            Xe = Xe + Bv @ g[nm + off:nm + off + kp]
        for k, i in enumerate(obs.views[v].ids):
            d = delta.get((t.name, index[int(i)]))
            if d is not None:
                Xe[k] = Xe[k] + d
        Y = Xe @ so3.exp(poses[v][:3]).T + poses[v][3:]
        r = q - m.project(Y)
        residuals[v] = r
        if cov is None:
            wn[v] = np.linalg.norm(r, axis=1)
        else:
            Wv = sqrt_info_from_cov(cov)
            wn[v] = np.linalg.norm(np.einsum("kij,kj->ki", Wv, r), axis=1)
    und = [i for i in s2.undetermined if i < nm]
    out = Solution(g=g[:nm].copy(), L=poses, converged=s2.converged,
                   iterations=sol.iterations + s2.iterations, cost=s2.cost, residuals=residuals,
                   whitened_norm=wn, inliers=[masks[v] if sol.active[v] else sol.inliers[v]
                                             for v in range(V)],
                   active=sol.active.copy(), sigma0=(s_px if not sigma_known else sigma0),
                   sigma_known=sigma_known, n_obs=n_px + n_prior, n_free=u,
                   cov_global=C[:nm, :nm].copy(), cov_local=pcov, message=message,
                   history=list(sol.history) + [{"round": "target-points", "iterations": s2.iterations,
                                                 "variance_components": vce}],
                   undetermined=und)
    out.target_adjustment = adjustment
    corr = np.array([np.linalg.norm(d) for d in delta.values()])
    report = {"modelled": True, "points": int(prob.n_blocks),
              "sigma0": sigma0, "redundancy": dof, "variance_components": vce[-1],
              "correction_rms_mm": 1e3 * float(np.sqrt(np.mean(corr ** 2) / 3.0)),
              "targets": {n: {"point_sigma_mm": (None if covs[n][0] is None else
                                                 1e3 * float(np.sqrt(np.mean(np.trace(covs[n][0], axis1=1, axis2=2) / 3.0)))),
                              "scale_sigma": covs[n][1]}
                          for n in sorted({b[0] for b in prob.blocks})}}
    for name, c in prob.scale_col.items():
        report["targets"][name]["scale"] = float(g[c])
        report["targets"][name]["scale_sigma_estimated"] = float(np.sqrt(C[c, c]))
    return g, C, out, report


# -- the stage calibrate() runs ---------------------------------------------------------------
def refine_targets(obs, data, sol, m0, free, *, warp="auto", target_sigma=None, loss="huber",
                   loss_scale=2.0, outlier_p=1e-4, reject=True, max_iter=200,
                   estimate_sigma=None, after_warp=None, flex="none", flex_stage=None):
    """The imperfect-target stage after the flat refinement ``sol`` (see module). Returns
    ``(solution, report)``: the solution in the form of the flat one (model parameters,
    per-view poses, residuals, inliers, covariances) and ``report`` with ``"warp"`` (per target
    ``{"sag_mm", "sigma_mm", "estimated", "determined", "p_value"}``; empty when no target's warp
    was estimated), ``"target_points"`` (``None`` unless modelled), ``"target_sigma"`` (with
    ``estimate_sigma``, :func:`.target_variance.estimate_target_sigma`, when no point accuracy
    is stated or given and ``warp`` is not ``"none"``: its test and estimate) and
    ``"extra_params"`` (the kept warp parameters, for the redundancy).

    ``after_warp(problem, solution, free, bounds) → solution``: run on the final model's
    reprojection problem (:class:`WarpProblem` with the kept warps free, or the flat
    :class:`ReprojectionProblem`) and its solution before the warp is reported and before the
    target-point adjustment — the data snooping, so that its tests use the final model's
    redundancy. ``flex``: the per-view flex stage after it (``flex_stage``,
    :func:`.flex.flex_stage`; ``report["flex"]``).
    """
    if warp not in WARP_MODES:
        raise InputError(f"warp={warp!r}: choose one of {', '.join(WARP_MODES)}")
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS, so that its thread pool is limited too)
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=STAGE_BLAS_THREADS, user_api="blas"):
        return _refine_targets(obs, data, sol, m0, free, warp, target_sigma, loss, loss_scale,
                               outlier_p, reject, max_iter, estimate_sigma, after_warp, flex,
                               flex_stage)


def _declined(sw, flat, n_added):
    """Why the robust fit with the warp is not a refinement of the flat fit ``flat`` (``None``
    when it is): the flat model is the warp's special case, so on the flat fit's inliers the
    warped fit can only lower the whitened sum of squares, up to the fluctuation of the
    ``n_added`` parameters (one unit of σ̂0² each). More means the robust re-solve went to
    another compromise (a model that does not fit, whose error the sag absorbs while it takes
    in points the flat fit rejected): the flat fit is kept, and the reason reported."""
    ssq_w = ssq_f = 0.0
    n = 0
    for v in np.flatnonzero(flat.active & sw.active):
        m = flat.inliers[v] & np.isfinite(flat.whitened_norm[v]) & np.isfinite(sw.whitened_norm[v])
        ssq_f += float(np.sum(flat.whitened_norm[v][m] ** 2))
        ssq_w += float(np.sum(sw.whitened_norm[v][m] ** 2))
        n += int(m.sum())
    if n == 0:
        return None
    s2 = 1.0 if flat.sigma_known else max(ssq_f / max(flat.n_obs - flat.n_free, 1), 1e-300)
    if ssq_w - ssq_f <= n_added * s2:
        return None
    return (f"the fit with the warp is worse on the flat fit's inliers (RMS "
            f"{np.sqrt(ssq_w / n):.3g} against {np.sqrt(ssq_f / n):.3g} whitened): not a "
            f"refinement of it (a model that does not fit?); the board is taken as flat")


def _refine_targets(obs, data, sol, m0, free, warp, target_sigma, loss, loss_scale, outlier_p,
                    reject, max_iter, estimate_sigma=None, after_warp=None, flex="none",
                    flex_stage=None):
    nm = m0.n_params
    covs = target_point_covariances(obs, target_sigma)
    used_t = {obs.views[v].target for v in np.flatnonzero(sol.active)}
    model_points = any(covs[t][0] is not None or covs[t][1] is not None for t in used_t)
    # extra_params: unknowns the stage adds beyond the intrinsics and poses without priors of
    # their own (the kept warps; point corrections and scales come with as many priors)
    report = {"warp": {}, "target_points": None, "extra_params": 0}
    offsets, per_view = ({}, None) if warp == "none" else warp_layout(obs, sol.active)
    cur = sol
    cur.g_full = np.asarray(sol.g, float)
    kept = set()
    if offsets:
        n_warp = N_PARAMS * len(offsets)
        prob = WarpProblem(m0, data, per_view, n_warp)
        lo, hi = m0.bounds()
        lo = np.concatenate([lo, np.full(n_warp, -np.inf)])
        hi = np.concatenate([hi, np.full(n_warp, np.inf)])
        fr = np.concatenate([free, np.ones(n_warp, bool)])
        g0 = np.concatenate([sol.g, np.zeros(n_warp)])
        L0 = np.where(np.isfinite(sol.L), sol.L, 0.0)

        def run(fr_):
            return solve(prob, g0, L0, free=fr_, bounds=(lo, hi), active=sol.active.copy(),
                         loss=loss, loss_scale=loss_scale, outlier_p=outlier_p, reject=reject,
                         max_iter=max_iter, min_block_inliers=MIN_VIEW_POINTS)
        if warp == "auto":
            # the test on the flat fit's inliers by plain least squares from its solution (a few
            # iterations from a converged point); the robust re-solve only where a warp is kept
            data_in, pv_in = [], []
            for v, (X, q, c) in enumerate(data):
                mk = (sol.inliers[v] & np.all(np.isfinite(sol.residuals[v]), axis=1)
                      if sol.active[v] else np.ones(len(X), bool))
                data_in.append((X[mk], q[mk], None if c is None else np.asarray(c)[mk]))
                pv_in.append(None if per_view[v] is None else (per_view[v][0][mk], per_view[v][1]))
            sw = solve(WarpProblem(m0, data_in, pv_in, n_warp), g0, L0, free=fr, bounds=(lo, hi),
                       active=sol.active.copy(), loss="linear", reject=False, max_iter=max_iter,
                       sigma_known=sol.sigma_known)
        else:
            sw = run(fr)
        tested = {}
        for t, off in offsets.items():
            sl = slice(nm + off, nm + off + N_PARAMS)
            C = sw.cov_global[sl, sl] if sw.cov_global is not None else None
            tested[t] = (sw.g[sl].copy(), C, _warp_test(sw.g[sl], C if C is not None
                                                        else np.full((N_PARAMS, N_PARAMS), np.nan))[1])
        kept = set(offsets) if warp == "paraboloid" else {t for t in offsets if tested[t][2] < AUTO_ALPHA}
        if warp == "auto" and kept == set(offsets):
            sw = run(fr)
        fr_kept = fr
        if kept and kept != set(offsets):
            fr_kept = fr.copy()
            for t, off in offsets.items():
                if t not in kept:
                    fr_kept[nm + off:nm + off + N_PARAMS] = False
            sw = run(fr_kept)
        declined = None
        if kept and warp == "auto":
            declined = _declined(sw, sol, N_PARAMS * len(kept))
            if declined:
                kept = set()
        if kept and after_warp is not None:
            sw = after_warp(prob, sw, fr_kept, (lo, hi))
        for t, off in offsets.items():
            sl = slice(nm + off, nm + off + N_PARAMS)
            if t in kept:
                C = sw.cov_global[sl, sl] if sw.cov_global is not None else None
                report["warp"][t] = _warp_entry(sw.g[sl], C, True, tested[t][2])
            else:
                report["warp"][t] = _warp_entry(tested[t][0], tested[t][1], False, tested[t][2])
                if declined:
                    report["warp"][t]["declined"] = declined
        if kept:
            cur = _strip(sw, nm)
            cur.g_full = sw.g
        report["warp_alpha"] = AUTO_ALPHA
        report["extra_params"] = N_PARAMS * len(kept)
    if not kept and after_warp is not None:
        cur = after_warp(ReprojectionProblem(m0, data), cur, free, m0.bounds())
        cur.g_full = np.asarray(cur.g, float)
    if offsets and not kept:
        cur.g_full = np.concatenate([cur.g, np.zeros(N_PARAMS * len(offsets))])
    flexed = None
    if flex != "none" and flex_stage is None:
        raise InputError(f"flex={flex!r}: no flex stage given (raycal.calibrate.flex.flex_stage)")
    if flex != "none":
        # the per-view flex (.flex) on the warped board: from here on the stage's
        # layout is the flex's (one column block per view), the warp's sag baked into the points
        data_w = warped_data(data, per_view, cur.g_full[nm:] if kept else None)
        flexed = flex_stage(obs, data_w, cur, m0, free, flex, loss=loss, loss_scale=loss_scale,
                            outlier_p=outlier_p, reject=reject, max_iter=max_iter)
        report["flex"] = flexed.report
        if flexed.kept:
            data, per_view, offsets = flexed.data, flexed.per_view, flexed.offsets
            kept = set(offsets)
            cur = flexed.sol
            report["extra_params"] += flexed.n_params
        else:
            flexed = None
    if not model_points and target_sigma is None and warp != "none" and estimate_sigma:
        # no stated point accuracy: estimated from the data where they determine it (after the
        # warp, whose smooth shape the per-point test would otherwise take for point errors,
        # and after the snooping; "none" takes the nominal board as exact)
        s_est, report["target_sigma"] = estimate_sigma(m0, data, obs, cur, free, per_view,
                                                       offsets, kept, max_iter)
        if s_est is not None:
            covs = target_point_covariances(obs, s_est)
            model_points = True
    if model_points:
        g, C, cur2, tp = _adjust_targets(m0, data, obs, cur, free, per_view, offsets, kept, covs,
                                         max_iter)
        if flexed is not None:
            flexed.update(obs, g, C, nm)
        for t in (kept if flexed is None else ()):
            off = offsets[t]
            sl = slice(nm + off, nm + off + N_PARAMS)
            report["warp"][t].update(sag_mm=[1e3 * float(x) for x in g[sl]],
                                     sigma_mm=[1e3 * float(np.sqrt(max(C[i, i], 0.0)))
                                               for i in range(sl.start, sl.stop)])
        report["target_points"] = tp
        if report.get("target_sigma", {}).get("estimated"):
            report["target_sigma"].update(sigma0=tp["sigma0"], sigma0_px_group=tp[
                "variance_components"]["sigma0_px_group"])
        cur = cur2
    return cur, report
