"""Joint adjustment of a surface model's control points and every board pose (issue 12).

Residual (the thesis's ray–plane residual, 000 (5.1.34)-(5.1.40), but weighted like a
reprojection error): the ray ``L = N(S(u, v))`` of an observed corner's pixel (fixed ``(u, v)``, so
the spline basis weights are computed once) is moved into the board frame by the pose
(``X_cam = R X_b + t``) and intersected with the board plane ``z = 0``; the 2-D miss ``e = X̂ − X``
is mapped back to pixels by the local derivative ``J_q = ∂X̂/∂q`` (held fixed within a
linearisation), ``r = J_q⁻¹ e`` — to first order the reprojection residual ``q_obs − q_pred``,
without forward projection. ``r`` is whitened by ``cov_px`` when given.

Unknowns: the free control-point coordinates (central: the directions only, moments held at 0,
so every ray passes through the origin; non-central: all six) and the poses (left rotation
increment ``R ← exp(δ) R``, additive ``t``). Gauge: the rotation (central) or the full pose
(non-central) of a reference view and one control coordinate (the overall scale of the 6-vectors,
which normalisation removes) are held fixed.

Normal equations are sparse (``scipy.sparse``; a corner touches 16 control points and one pose)
and are solved by a Schur complement over the pose blocks: ``S = H_cc − H_cp H_pp⁻¹ H_pc`` (sparse,
the banded spline coupling plus each view's footprint), factorised by SuperLU. Robust loss and
outlier rejection follow :mod:`raycal.solver.lm` (Huber in units of the robust σ, rejection beyond
``√χ²₂(1−p)`` σ until the inlier set is stable, views below ``min_view`` inliers dropped, a final
plain least-squares polish). Control points whose support holds fewer than ``min_support``
corners, or corners of one view only, get a prior ``P = P_init`` with σ ``prior_sigma``
(reported, never silent). Covariances: the control points' (dense over the free coordinates)
and the pose blocks of ``σ0² H⁻¹ (H − Λ) H⁻¹`` (``Λ`` the prior: the scatter over noise draws
with the prior's centre given; :data:`SANDWICH`), by the Schur complement ``S``; when the
prior's centre is a start fitted to the same data (``set_start_span``), the control block is
that of the shrunk estimate with the start's scatter (:func:`start_aware_covariance`; the pose
blocks stay the sandwich's), in this gauge; the pipeline carries it into the start's frame, the
model's (:mod:`.frame_gauge`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ...errors import DegenerateError
from ...geometry import plucker, so3
from ...solver import loss as _loss


@dataclass
class BAResult:
    ctrl: np.ndarray                 # (nv, nu, 6)
    R: np.ndarray                    # (V, 3, 3) plane-frame poses
    t: np.ndarray                    # (V, 3)
    active: np.ndarray               # (V,) bool
    residuals: list                  # per view (K, 2) pixel-equivalent residuals (NaN if invalid)
    inliers: list                    # per view (K,) bool
    sigma0: float
    sigma_known: bool
    converged: bool
    iterations: int
    ctrl_cov: np.ndarray | None      # (n_params, n_params) over all control coordinates
    pose_cov: np.ndarray | None      # (V, 6, 6) [δrot | t]
    regularised: np.ndarray = None   # (nv, nu) bool: control points held by the prior
    history: list = field(default_factory=list)
    n_eff: float = float("nan")      # free parameters, a prior-held share removed (tr W H⁻¹)
    message: str = ""
    #: with a start span (``set_start_span``): the span over every control coordinate (zero
    #: off the free ones; tangent to the parameterisation constraints) and the start's
    #: covariance ``Σ_β`` in its coordinates (× σ0²; ``Cov(θ̂, β) = F Σ_β``,
    #: :func:`start_aware_covariance`), for :mod:`.frame_gauge`; else ``None``
    start_span: np.ndarray | None = None
    start_cov: np.ndarray | None = None
    #: per view (K,) bool: the corners left out by design (inside a cone's tip mask,
    #: :func:`.tip.expand`; residuals NaN there), else ``None``
    left_out: list | None = None


#: weight of the parameterisation constraints (:meth:`SurfaceBA.norm_rows`), in units of
#: the whitened residual squared: stiff against the data (≈ 10⁴ per corner)
NORM_WEIGHT = 1e6


def _skew(v):
    return so3.skew(v)


class SurfaceBA:
    """The problem data and its residual/Jacobian evaluation (see the module docstring).

    ``surf``: a :class:`~raycal.models.surface.SurfaceModel` giving grid, knots, region and start
    control points; ``views``: list of ``(X_plane (K, 2), pixels (K, 2), cov (K, 2, 2) | None)``
    in plane coordinates; ``R0, t0``: start poses of the plane frames."""

    def __init__(self, surf, views, R0, t0, central: bool, ref_view: int, min_support: int = 3,
                 prior_sigma: float = 0.01):
        self.surf = surf
        nv, nu = (int(c) for c in surf.config["control"])
        self.nv, self.nu = nv, nu
        self.rho = float(surf.config["rho"])
        self.central = bool(central)
        self.V = len(views)
        sizes = np.array([len(v[1]) for v in views])
        self.sizes = sizes
        self.view_of = np.repeat(np.arange(self.V), sizes)
        self.Xb = np.concatenate([v[0] for v in views]).astype(float)
        self.q = np.concatenate([v[1] for v in views]).astype(float)
        covs = [v[2] for v in views]
        self.sigma_known = all(c is not None for c in covs)
        if self.sigma_known:
            C = np.concatenate(covs)
            self.Wpx = np.linalg.inv(np.linalg.cholesky(C))
        else:
            self.Wpx = None
        uv = surf.to_uv(self.q)
        S = surf.surface()
        self.idx, self.w = S.weights(uv[:, 0], uv[:, 1])
        _, self.wu = S.weights(uv[:, 0], uv[:, 1], 1, 0)
        _, self.wv = S.weights(uv[:, 0], uv[:, 1], 0, 1)
        x0, y0, x1, y1 = surf.region
        self.scale_uv = np.array([1.0 / (x1 - x0), 1.0 / (y1 - y0)])
        # free control coordinates
        ncoord = 3 if self.central else 6
        flat = np.arange(nv * nu * 6).reshape(nv * nu, 6)
        self.free_flat = flat[:, :ncoord].ravel().copy()
        ctrl0 = np.array(surf.ctrl, float).reshape(-1, 6)
        if self.central:
            ctrl0[:, 3:] = 0.0
        self.ctrl0 = ctrl0.reshape(nv, nu, 6)
        self.norm0 = np.sum(ctrl0[:, :3] ** 2, 1)
        # scale gauge: the largest direction coordinate of the best-supported control point
        strong = self.w > 0.05
        support = np.bincount(self.idx[strong], minlength=nv * nu)
        self.support = support
        cv = np.unique(np.stack([self.idx[strong], np.broadcast_to(self.view_of[:, None],
                                                                   self.idx.shape)[strong]], 1), axis=0)
        self.support_views = np.bincount(cv[:, 0], minlength=nv * nu)
        # no coordinate is fixed: the scale of every control 6-vector is held by norm_rows()
        self.fixed_flat = np.zeros(0, int)
        keep = ~np.isin(self.free_flat, self.fixed_flat)
        self.free_flat = self.free_flat[keep]
        self.ncf = len(self.free_flat)
        self.col_of_flat = np.full(nv * nu * 6, -1)
        self.col_of_flat[self.free_flat] = np.arange(self.ncf)
        self.ref = int(ref_view)
        self.ncoord = ncoord
        # prior on unsupported control points
        # a control point seen by one board only can trade itself against that board's pose
        self.regularised = ((support < min_support) | (self.support_views < 2)).reshape(nv, nu)
        pr = np.flatnonzero(self.regularised.ravel())
        pf = (pr[:, None] * 6 + np.arange(ncoord)).ravel()
        pf = pf[self.col_of_flat[pf] >= 0]
        self.prior_cols = self.col_of_flat[pf]
        self.prior_flat = pf
        self.prior_w = 1.0 / prior_sigma ** 2
        self.prior_target = self.ctrl0
        self.R0 = np.array(R0, float)
        self.t0 = np.array(t0, float)
        # pose columns: 6 per view, minus the gauge
        pose_free = np.ones((self.V, 6), bool)
        pose_free[self.ref, :3] = False
        if not self.central:
            pose_free[self.ref, 3:] = False
        self.pose_free = pose_free
        self.pose_col = np.full((self.V, 6), -1)
        self.pose_col[pose_free] = self.ncf + np.arange(int(pose_free.sum()))
        self.n = self.ncf + int(pose_free.sum())
        self.start_span = None

    # -- evaluation ------------------------------------------------------------------------
    def evaluate(self, ctrl, R, t, jac=False, whiten=True, Jqi=None):
        """Pixel-equivalent residuals ``r (N, 2)`` (whitened if ``cov_px``), validity, and with
        ``jac`` the per-point Jacobians ``(Jl (N, 2, 6) wrt the line S, Jp (N, 2, 6) wrt
        [δrot | t])`` of the whitened residual. ``Jqi``: the pixel map ``J_q⁻¹`` to use (that of
        the linearisation point, so that a trial step is measured by the same cost whose
        gradient it follows); the one computed here is returned last."""
        P = ctrl.reshape(-1, 6)
        Sv = np.einsum("nk,nkc->nc", self.w, P[self.idx])
        L, Jc = plucker.nearest_valid(Sv, self.rho, jacobian=True)
        d, m = L[:, :3], L[:, 3:]
        p = np.cross(d, m)
        Rv = R[self.view_of]
        tv = t[self.view_of]
        RT = np.swapaxes(Rv, 1, 2)
        db = np.einsum("nij,nj->ni", RT, d)
        pb = np.einsum("nij,nj->ni", RT, p - tv)
        dz = db[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = pb[:, 2] / dz
            X2 = pb[:, :2] - s[:, None] * db[:, :2]
            ok = np.isfinite(s) & (-s > 0) & (np.abs(dz) > 1e-9)
            Pi2 = np.zeros((len(d), 2, 3))
            Pi2[:, 0, 0] = 1.0
            Pi2[:, 1, 1] = 1.0
            Pi2[:, :, 2] = -db[:, :2] / dz[:, None]
        PR = Pi2 @ RT                                                   # (N, 2, 3)
        sI = s[:, None, None] * np.eye(3)
        dXdL = np.concatenate([PR @ (-sI - _skew(m)), PR @ _skew(d)], -1)   # (N, 2, 6)
        dXdS = dXdL @ Jc
        Su = np.einsum("nk,nkc->nc", self.wu, P[self.idx]) * self.scale_uv[0]
        Svv = np.einsum("nk,nkc->nc", self.wv, P[self.idx]) * self.scale_uv[1]
        Jq = dXdS @ np.stack([Su, Svv], -1)                             # (N, 2, 2)
        if Jqi is None:
            det = Jq[:, 0, 0] * Jq[:, 1, 1] - Jq[:, 0, 1] * Jq[:, 1, 0]
            ok &= np.isfinite(det) & (np.abs(det) > 1e-300)
            Jqi = np.zeros_like(Jq)
            Jqi[ok] = np.linalg.inv(Jq[ok])
        else:
            ok &= np.all(np.isfinite(Jqi), axis=(1, 2)) & np.any(Jqi != 0, axis=(1, 2))
        Jq_raw = Jqi
        e = X2 - self.Xb
        r = np.einsum("nij,nj->ni", Jqi, e)
        if self.Wpx is not None and whiten:
            Jqi = self.Wpx @ Jqi
            r = np.einsum("nij,nj->ni", self.Wpx, r)
        r[~ok] = np.nan
        if not jac:
            return r, ok, Jq_raw
        Jl = Jqi @ dXdS
        Jrot = PR @ _skew(p - tv - s[:, None] * d)
        Jt = -PR
        Jp = Jqi @ np.concatenate([Jrot, Jt], -1)
        return r, ok, Jl, Jp, Jq_raw

    def jacobian(self, Jl, Jp, rows_ok):
        """Sparse ``J (2N, n)`` from the per-point blocks (rows of invalid points are zero)."""
        N = len(Jl)
        nc = self.ncoord
        # control part: (N, 2, 16, nc)
        blk = self.w[:, None, :, None] * Jl[:, :, None, :nc]
        flat = (self.idx[:, :, None] * 6 + np.arange(nc)).reshape(N, -1)      # (N, 16*nc)
        cols = self.col_of_flat[flat]
        vals = blk.reshape(N, 2, -1)
        rows = (2 * np.arange(N))[:, None, None] + np.arange(2)[None, :, None]
        rows = np.broadcast_to(rows, vals.shape)
        colsb = np.broadcast_to(cols[:, None, :], vals.shape)
        m1 = (colsb >= 0) & rows_ok[:, None, None]
        pc = self.pose_col[self.view_of]                                     # (N, 6)
        prow = np.broadcast_to((2 * np.arange(N))[:, None, None] + np.arange(2)[None, :, None],
                               Jp.shape)
        pcb = np.broadcast_to(pc[:, None, :], Jp.shape)
        m2 = (pcb >= 0) & rows_ok[:, None, None]
        r_all = np.concatenate([rows[m1], prow[m2]])
        c_all = np.concatenate([colsb[m1], pcb[m2]])
        v_all = np.concatenate([vals[m1], Jp[m2]])
        return sp.csr_matrix((v_all, (r_all, c_all)), shape=(2 * N, self.n))

    def _ne_structure(self):
        """The sparsity pattern of the normal matrix, computed once (it depends only on the
        corners' knot spans and views): the points sorted by span and by (span, view), the
        column of every entry of the per-span / per-(span, view) / per-view blocks, and the
        map from those entries to the CSR data (duplicates summed by one ``bincount``)."""
        if getattr(self, "_ne", None) is not None:
            return self._ne
        nc = self.ncoord
        N = len(self.q)
        n = self.n
        fcol = self.col_of_flat[(self.idx[:, :, None] * 6 + np.arange(nc)).reshape(N, -1)]
        D = fcol.shape[1]
        cell = self.idx[:, 0]
        oc = np.argsort(cell, kind="stable")
        cs = cell[oc]
        sc = np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])
        ec = np.r_[sc[1:], N]
        fc = fcol[oc[sc]]                                                 # (spans, D)
        rows = [np.repeat(fc, D, axis=1).ravel()]
        cols = [np.tile(fc, (1, D)).ravel()]
        key = cell * (self.V + 1) + self.view_of
        ok_ = np.argsort(key, kind="stable")
        ks = key[ok_]
        sk = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        first = ok_[sk]
        rr = np.broadcast_to(fcol[first][:, :, None], (len(sk), D, 6)).ravel()
        cc = np.broadcast_to(self.pose_col[self.view_of[first]][:, None, :], (len(sk), D, 6)).ravel()
        rows += [rr, cc]
        cols += [cc, rr]
        pc = self.pose_col
        rows.append(np.broadcast_to(pc[:, :, None], (self.V, 6, 6)).ravel())
        cols.append(np.broadcast_to(pc[:, None, :], (self.V, 6, 6)).ravel())
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        keep = (rows >= 0) & (cols >= 0)
        lin = rows[keep].astype(np.int64) * n + cols[keep]
        uniq, inv = np.unique(lin, return_inverse=True)
        indptr = np.r_[0, np.cumsum(np.bincount(uniq // n, minlength=n))]
        vstart = np.r_[0, np.cumsum(self.sizes)[:-1]]
        has = self.sizes > 0
        self._ne = dict(fcol=fcol, D=D, oc=oc, sc=sc, ec=ec, ok=ok_, sk=sk, keep=keep, inv=inv,
                        nnz=len(uniq), indices=(uniq % n).astype(np.int32),
                        indptr=indptr.astype(np.int32), vstart=vstart[has], vhas=has)
        return self._ne

    def normal_equations(self, Jl, Jp, r, wt):
        """``(H, g) = (Jᵀ Ω J, Jᵀ Ω r)`` (``Ω`` = robust weights ``wt`` per point) assembled per
        knot span: the points of one span share their 16 control points, so the control block is
        one dense product per span, the control–pose blocks one per (span, view) and the pose
        blocks one per view — the same matrix as ``J.T @ Ω J`` (tested) at a fraction of the
        cost of a general sparse product. The pattern is computed once (:meth:`_ne_structure`);
        points of weight 0 contribute zeros."""
        st = self._ne_structure()
        nc = self.ncoord
        N = len(Jl)
        use = wt > 0
        sw = np.where(use, np.sqrt(np.where(use, wt, 0.0)), 0.0)
        Jc = np.where(use[:, None, None], Jl[:, :, :nc], 0.0) * sw[:, None, None]   # (N, 2, nc)
        Jpw = np.where(use[:, None, None], Jp, 0.0) * sw[:, None, None]            # (N, 2, 6)
        rw = np.where(use[:, None], np.nan_to_num(r), 0.0) * sw[:, None]            # (N, 2)
        D = st["D"]
        A = (self.w[:, None, :, None] * Jc[:, :, None, :]).reshape(N, 2, D)        # (N, 2, D)
        # control–control, per span (points sorted by span: contiguous slices)
        As = A[st["oc"]]
        vals = [np.stack([As[a:b].reshape(-1, D).T @ As[a:b].reshape(-1, D)
                          for a, b in zip(st["sc"], st["ec"])]).ravel()]
        # control–pose, per (span, view)
        At = np.swapaxes(A, 1, 2)
        Scp = np.add.reduceat((At @ Jpw)[st["ok"]], st["sk"], axis=0)             # (G, D, 6)
        vals += [Scp.ravel(), Scp.ravel()]
        # pose–pose, per view (points are stored view by view)
        P = np.zeros((self.V, 6, 6))
        P[st["vhas"]] = np.add.reduceat(np.swapaxes(Jpw, 1, 2) @ Jpw, st["vstart"], axis=0)
        vals.append(P.ravel())
        vals = np.concatenate(vals)[st["keep"]]
        data = np.bincount(st["inv"], weights=vals, minlength=st["nnz"])
        H = sp.csr_matrix((data, st["indices"], st["indptr"]), shape=(self.n, self.n))
        H.has_sorted_indices = True
        # gradient
        gc = (At @ rw[:, :, None])[..., 0]                                        # (N, D)
        gp = (np.swapaxes(Jpw, 1, 2) @ rw[:, :, None])[..., 0]                    # (N, 6)
        fcol = st["fcol"]
        m = fcol >= 0
        g = np.bincount(fcol[m], weights=gc[m], minlength=self.n)
        pcol = self.pose_col[self.view_of]
        m = pcol >= 0
        g += np.bincount(pcol[m], weights=gp[m], minlength=self.n)
        return H, g

    def apply(self, ctrl, R, t, delta):
        c = ctrl.reshape(-1).copy()
        c[self.free_flat] += delta[:self.ncf]
        R2 = R.copy()
        t2 = t.copy()
        dp = np.zeros((self.V, 6))
        dp[self.pose_free] = delta[self.ncf:]
        R2 = so3.exp(dp[:, :3]) @ R
        t2 = t + dp[:, 3:]
        return c.reshape(ctrl.shape), R2, t2

    def norm_rows(self, ctrl):
        """Soft constraints on the parameterisation (not on the rays): every control point's
        direction part keeps its start norm (a spline fit of unit vectors has control points
        slightly outside the sphere) and (non-central) satisfies the Plücker constraint,
        ``c = [(|d|² − |d₀|²)/2, d·m/ρ] · √NORM_WEIGHT``. Normalisation makes both (nearly) free
        directions — the overall scale is an exact gauge — which slow Gauss–Newton down and make
        the normal matrix singular. Returns ``(c (M,), J (M, n) sparse)``."""
        P = ctrl.reshape(-1, 6)
        nc = len(P)
        sw = np.sqrt(NORM_WEIGHT)
        d, m = P[:, :3], P[:, 3:]
        res = [0.5 * (np.sum(d * d, 1) - self.norm0) * sw]
        rows = [np.repeat(np.arange(nc), 3)]
        flat = [(np.arange(nc)[:, None] * 6 + np.arange(3)).ravel()]
        vals = [(d * sw).ravel()]
        if not self.central:
            res.append(np.sum(d * m, 1) / self.rho * sw)
            rows.append(np.repeat(nc + np.arange(nc), 6))
            flat.append((np.arange(nc)[:, None] * 6 + np.arange(6)).ravel())
            vals.append((np.concatenate([m, d], 1) / self.rho * sw).ravel())
        rows, flat, vals = np.concatenate(rows), np.concatenate(flat), np.concatenate(vals)
        cols = self.col_of_flat[flat]
        k = cols >= 0
        r = np.concatenate(res)
        J = sp.csr_matrix((vals[k], (rows[k], cols[k])), shape=(len(r), self.n))
        return r, J

    def prior_residual(self, ctrl):
        c = ctrl.reshape(-1)
        return c[self.prior_flat] - self.prior_target.reshape(-1)[self.prior_flat]

    def set_prior(self, target, weight_flat):
        """Hook: a Gaussian prior ``Σ w (c − c_target)²`` (cost units) on the control
        coordinates, ``weight_flat (nv·nu·6,)`` per coordinate (0: none), added to the prior
        of the unsupported control points (:mod:`.shrinkage` sets it)."""
        w = np.zeros(self.nv * self.nu * 6)
        w[self.prior_flat] = self.prior_w
        w = np.maximum(w, np.asarray(weight_flat, float))
        pf = np.flatnonzero((w > 0) & (self.col_of_flat >= 0))
        self.prior_flat, self.prior_cols = pf, self.col_of_flat[pf]
        self.prior_w = w[pf]
        self.prior_target = np.asarray(target, float).reshape(self.ctrl0.shape)

    def set_start_span(self, F):
        """Hook: the prior's centre is the start model's surface, itself fitted to these data;
        ``F (nv·nu·6, k)`` spans its scatter (:func:`.start_span.start_span`). The control
        covariance is then :func:`start_aware_covariance` (``None``: the sandwich, the prior's
        centre taken as given)."""
        self.start_span = None if F is None else np.asarray(F, float)


def _robust(norm2, kind, c, sigma):
    s = norm2 / sigma ** 2
    return sigma ** 2 * _loss.rho(s, kind, c), _loss.weight(s, kind, c)


#: above this many free control coordinates the reduced system is factorised sparse (SuperLU);
#: below, densely (Cholesky): every view's footprint couples its control points, so the Schur
#: complement of a fisheye's boards is far from sparse and a dense factorisation is faster
DENSE_SCHUR_MAX = 12000


def _pose_block_inverse(prob, Hpp):
    """The per-view 6×6 blocks of the block-diagonal ``Hpp`` inverted (a pose's fixed gauge
    coordinates are left out): ``(local (V, 6) column in Hpp or −1, inverse blocks (V, 6, 6))``."""
    ncf = prob.ncf
    loc = np.where(prob.pose_col >= 0, prob.pose_col - ncf, -1)
    owner = np.full(Hpp.shape[0], -1)
    slot = np.full(Hpp.shape[0], -1)
    vv, kk = np.nonzero(loc >= 0)
    owner[loc[vv, kk]] = vv
    slot[loc[vv, kk]] = kk
    C = Hpp.tocoo()
    same = owner[C.row] == owner[C.col]
    B = np.zeros((prob.V, 6, 6))
    np.add.at(B, (owner[C.row[same]], slot[C.row[same]], slot[C.col[same]]), C.data[same])
    fixed = loc < 0
    B[fixed[:, :, None] & np.eye(6, dtype=bool)] = 1.0
    try:
        inv = np.linalg.inv(B)
    except np.linalg.LinAlgError:
        inv = np.stack([np.linalg.pinv(b) for b in B])
    inv[fixed[:, :, None] | fixed[:, None, :]] = 0.0
    return loc, inv


class _Factor:
    """A factorisation of the (symmetric) reduced system: dense Cholesky when it is small enough
    and positive definite, else SuperLU (raises ``RuntimeError`` when singular, as ``splu``)."""

    def __init__(self, S):
        import scipy.linalg as sla
        self.chol = None
        if S.shape[0] <= DENSE_SCHUR_MAX:
            Sd = S.toarray() if sp.issparse(S) else np.asarray(S)
            try:
                self.chol = sla.cho_factor(Sd, lower=True, check_finite=False)
                if not np.all(np.isfinite(self.chol[0].diagonal())):
                    self.chol = None
            except np.linalg.LinAlgError:
                self.chol = None
        if self.chol is None:
            self.lu = spla.splu(sp.csc_matrix(S), permc_spec="MMD_AT_PLUS_A")

    def solve(self, b):
        import scipy.linalg as sla
        if self.chol is not None:
            return sla.cho_solve(self.chol, b, check_finite=False)
        return self.lu.solve(b)

    def inverse(self):
        import scipy.linalg as sla
        n = self.chol[0].shape[0] if self.chol is not None else self.lu.shape[0]
        if self.chol is not None:
            Linv, info = sla.lapack.dpotri(self.chol[0], lower=1)
            if info == 0:
                X = np.tril(Linv) + np.tril(Linv, -1).T
                return X
        X = self.solve(np.eye(n))
        return 0.5 * (X + X.T)


def start_aware_covariance(S, Sinv, prior_cols, prior_w, F, return_start=False):
    """Control block of the covariance (cost units; × σ0²) of the estimate shrunk toward a
    start that was fitted to the same data. ``S``: the reduced normal matrix with the prior
    (poses eliminated), ``Sinv`` its inverse, the prior ``W`` diagonal on ``prior_cols``
    (weights ``prior_w``), ``F (ncf, k)`` the span of the start's scatter (its parameters and the
    frame rotation, free columns, tangent to the parameterisation constraints).

    Linearised, ``θ̂ = H⁻¹ (Jᵀε + W δ_s)`` (``H = A + W``, ``A`` the data's normal matrix);
    the start is the least-squares fit of the same data within the span, ``δ_s = F (FᵀAF)⁻¹ FᵀJᵀε``,
    so ``Cov(δ_s) = Σ_s = F (FᵀAF)⁻¹ Fᵀ`` and ``Cov(Jᵀε, δ_s) = A Σ_s`` (the start model nested
    in the surface: Hausman's ``Cov(θ_d − θ_s, θ_s) = 0``), and
    ``Cov(θ̂) = Σ_s + H⁻¹ (A − A Σ_s A) H⁻¹ = Σ_s + K (Σ_d − Σ_s) Kᵀ`` (``K = H⁻¹A``). Every
    pose column lies in the span (a start moves the boards as freely), so in the control block
    ``FᵀAF → Fᵀ S_A F`` with ``S_A = S − W`` (the poses' Schur complement of ``A``) and
    ``H⁻¹ A F → S⁻¹ S_A F = F − S⁻¹ W F``: no pose block is formed. Undeterminable
    combinations of ``F`` (eigenvalues of ``Fᵀ S_A F`` below 1e-12 of the largest) are left
    out of ``Σ_s``. ``return_start``: also the start's covariance in the span's coordinates,
    ``Σ_β = (Fᵀ S_A F)⁺`` (``δ_s = F β``), whose cross-covariance with the estimate is
    ``Cov(θ̂, β) = H⁻¹ (A + W) F Σ_β = F Σ_β`` (:mod:`.frame_gauge` needs both)."""
    pc = np.asarray(prior_cols, int)
    pw = np.broadcast_to(np.asarray(prior_w, dtype=np.float64), (len(pc),))
    WF = np.zeros_like(F)
    WF[pc] = pw[:, None] * F[pc]
    SAF = np.asarray(S @ F) - WF
    M = F.T @ SAF
    w, U = np.linalg.eigh(0.5 * (M + M.T))
    keep = w > 1e-12 * max(w.max(), 0.0)
    Uk = U[:, keep] / np.sqrt(w[keep])                      # Minv = Uk Ukᵀ
    FU = F @ Uk
    YU = (F - Sinv @ WF) @ Uk
    C = Sinv - (Sinv[:, pc] * pw) @ Sinv[pc, :] + FU @ FU.T - YU @ YU.T
    C = 0.5 * (C + C.T)
    return (C, Uk @ Uk.T) if return_start else C


def _schur_solve(prob, H, b, want_cov=False, prior=None, sandwich=True, span=None):
    """Solve ``H x = b`` by eliminating the pose blocks (block-diagonal 6×6 after the gauge).
    With ``want_cov`` also returns ``S⁻¹`` (control block of ``H⁻¹``, dense) and the pose blocks
    of ``H⁻¹`` as a list of ``(columns in Hpp, block)`` per view (``None`` for a view without
    free pose coordinates). ``prior = (columns, weight)``: a diagonal prior included in ``H``;
    the blocks returned are then those of the sandwich ``H⁻¹ (H − Λ) H⁻¹`` (the prior's centre
    is given, not a random observation: see :func:`_adjust`; ``sandwich=False``: of ``H⁻¹``),
    and the prior's share of the free parameters ``tr(Λ H⁻¹)``; with ``span`` the control block
    is :func:`start_aware_covariance` and the start's ``Σ_β`` is returned last (else ``None``)."""
    ncf = prob.ncf
    H = H.tocsr()
    Hcc = H[:ncf, :ncf]
    Hcp = H[:ncf, ncf:]
    Hpp = H[ncf:, ncf:]
    npf = Hpp.shape[0]
    loc, inv = _pose_block_inverse(prob, Hpp)
    vv, ii, jj = np.nonzero((loc[:, :, None] >= 0) & (loc[:, None, :] >= 0))
    Dinv = sp.csr_matrix((inv[vv, ii, jj], (loc[vv, ii], loc[vv, jj])), shape=(npf, npf))
    HcpD = Hcp @ Dinv
    S = Hcc - HcpD @ Hcp.T
    bc = b[:ncf] - HcpD @ b[ncf:]
    fac = _Factor(S)
    xc = fac.solve(bc)
    xp = Dinv @ (b[ncf:] - Hcp.T @ xc)
    x = np.concatenate([xc, xp])
    if not want_cov:
        return x
    Sinv = fac.inverse()
    # pose blocks of H⁻¹: D⁻¹ + D⁻¹ Bᵀ S⁻¹ B D⁻¹
    M = (HcpD.T @ Sinv) if ncf else np.zeros((npf, 0))                  # (npf, ncf), dense
    pc_, pw = (np.zeros(0, int), 0.0) if prior is None else prior
    pw = np.broadcast_to(np.asarray(pw, dtype=np.float64), (len(pc_),))
    held = float(np.sum(pw * np.diag(Sinv)[pc_])) if len(pc_) else 0.0
    if not sandwich:
        pc_ = np.zeros(0, int)
    Sstart, Sbeta = None, None
    if span is not None and sandwich:
        Sstart, Sbeta = start_aware_covariance(S, Sinv, pc_, pw, span, return_start=True)
    if len(pc_):
        # H⁻¹ Λ H⁻¹ (Λ lives in the control block): control part S⁻¹ Λ S⁻¹, pose part M Λ Mᵀ
        Sinv = Sinv - (Sinv[:, pc_] * pw) @ Sinv[pc_, :]
        Sinv = 0.5 * (Sinv + Sinv.T)
    HcpD_d = HcpD.toarray() if sp.issparse(HcpD) else HcpD
    pose_blocks = []
    for v in range(prob.V):
        cols = loc[v][loc[v] >= 0]
        if len(cols) == 0:
            pose_blocks.append(None)
            continue
        fr = loc[v] >= 0
        blk = inv[v][np.ix_(fr, fr)] + M[cols] @ HcpD_d[:, cols]
        if len(pc_):
            Mp = M[cols][:, pc_]
            blk = blk - (Mp * pw) @ Mp.T
        pose_blocks.append((cols, blk))
    return x, (Sinv if Sstart is None else Sstart), pose_blocks, held, Sbeta


#: report the covariance of the estimate over noise draws with the prior's centre given,
#: ``σ0² H⁻¹ (H − Λ) H⁻¹`` (``Λ``: the prior on the regularised control points), instead of
#: ``σ0² H⁻¹``, which counts the prior as an observation of error ``σ0 / √w`` — an error the
#: prior's centre (the start model) does not have: ``H⁻¹`` overstated the ray covariance
#: wherever a regularised control point is in a ray's support (Monte Carlo test
#: ``test_predicted_ray_covariance_matches_monte_carlo``)
SANDWICH = True

GROSS_RMS_FACTOR = 3.0     # as raycal.solver.lm: sigma clipping at most 3 robust σ


#: relative cost decrease at which the final least-squares polish stops
TOL = 1e-8
#: the same for the robust rounds, which only need to settle the inlier set (as
#: :data:`raycal.solver.lm.ROUND_TOL`): the polish that follows converges to :data:`TOL`
ROUND_TOL = 1e-6


def _lm(prob, ctrl, R, t, use, kind, loss_scale, sigma, max_iter, progress, it0, tol=TOL):
    """Levenberg–Marquardt on the points ``use`` with a fixed loss scale ``sigma``, stopped
    when the relative cost decrease falls below ``tol``."""
    N = len(prob.q)

    def cost(c, r, ok):
        n2 = np.sum(r ** 2, 1)
        m = use & ok
        rh, _ = _robust(n2[m], kind, loss_scale, sigma)
        # a point whose ray stops meeting its board (grazing rays) costs as a 5σ outlier, so a
        # step that loses a few such points can still be taken
        lost = int(np.sum(use & ~ok))
        if lost:
            rh = np.append(rh, lost * _robust(np.array([25.0 * sigma ** 2]), kind, loss_scale,
                                              sigma)[0])
        pr = prob.prior_residual(c)
        cn, _ = prob.norm_rows(c)
        return float(np.sum(rh)) + float(np.sum(prob.prior_w * pr ** 2)) + float(np.sum(cn ** 2))

    lam = 1e-3
    converged = False
    it = 0
    from ...progress import track
    for it in track(range(1, max_iter + 1), desc=f"surface adjustment ({kind})"):
        r, ok, Jl, Jp, Jqi = prob.evaluate(ctrl, R, t, jac=True)
        F = cost(ctrl, r, ok)
        m = use & ok
        n2 = np.sum(r ** 2, 1)
        wt = np.zeros(N)
        wt[m] = _robust(n2[m], kind, loss_scale, sigma)[1]
        H, g = prob.normal_equations(Jl, Jp, r, wt)
        if len(prob.prior_cols):
            H = H + sp.csr_matrix((np.broadcast_to(prob.prior_w, (len(prob.prior_cols),)),
                                   (prob.prior_cols, prob.prior_cols)), shape=H.shape)
            gp = np.zeros(prob.n)
            gp[prob.prior_cols] = prob.prior_w * prob.prior_residual(ctrl)
            g = g + gp
        cn, Jn = prob.norm_rows(ctrl)
        H = H + (Jn.T @ Jn).tocsr()
        g = g + Jn.T @ cn
        dg = H.diagonal()
        improved, rel, step = False, 0.0, np.inf
        for _ in range(12):
            Hd = H + sp.diags(lam * dg + 1e-12 * max(dg.max(), 1.0))
            try:
                delta = -_schur_solve(prob, Hd, g)
            except RuntimeError:
                lam *= 10
                continue
            c2, R2, t2 = prob.apply(ctrl, R, t, delta)
            r2, ok2, _ = prob.evaluate(c2, R2, t2, Jqi=Jqi)
            F2 = cost(c2, r2, ok2)
            if np.isfinite(F2) and F2 <= F:
                improved = True
                rel = (F - F2) / max(F, 1e-300)
                step = float(np.max(np.abs(delta)))
                ctrl, R, t, F = c2, R2, t2, F2
                lam = max(lam / 3, 1e-9)
                break
            lam *= 4
        if progress:
            progress(it0 + it, f"{kind} iteration {it}, cost {F:.6g}")
        if not improved:
            converged = True        # no descent left at any damping: a (local) minimum
            break
        if rel < tol or step < 1e-10:
            converged = True
            break
    return ctrl, R, t, it, converged


#: BLAS threads while :func:`adjust` runs (``None``: leave the BLAS library as it is): its
#: linear algebra is one dense Cholesky of the reduced system (≈ 2000–4000 columns) per
#: iteration; on a shared machine a multi-threaded OpenBLAS waits for its descheduled threads
#: (1701 columns on 2 busy cores: 5.6 s threaded against 1.5 s on one thread), while one thread
#: loses at most the core count on an idle machine (as raycal.calibrate.freefunction.joint)
ADJUST_BLAS_THREADS = 1


def adjust(prob: SurfaceBA, **kw) -> BAResult:
    """Robust Levenberg–Marquardt with outlier rejection, then the covariance (see the module
    docstring and :func:`_adjust` for the settings), BLAS limited to
    :data:`ADJUST_BLAS_THREADS` threads."""
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=ADJUST_BLAS_THREADS, user_api="blas"):
        return _adjust(prob, **kw)


def _adjust(prob: SurfaceBA, *, loss="huber", loss_scale=2.0, reject=True, outlier_p=1e-4,
            max_iter=50, min_view=6, max_rounds=6, progress=None) -> BAResult:
    """Robust Levenberg–Marquardt with outlier rejection, then the covariance (see the module
    docstring). ``progress(k, text)`` is called once per iteration when given."""
    ctrl, R, t = prob.ctrl0.copy(), prob.R0.copy(), prob.t0.copy()
    N = len(prob.q)
    r, ok, _ = prob.evaluate(ctrl, R, t)
    inl = ok.copy()
    active = np.bincount(prob.view_of[inl], minlength=prob.V) >= min_view
    if not active[prob.ref]:
        raise DegenerateError("surface calibration: the start model cannot intersect the "
                              "reference view's rays with its board")
    history = []
    it_total = 0
    kthr = float(np.sqrt(_loss.chi2_quantile(1 - outlier_p, 2)))
    for rnd in range(max_rounds if reject else 1):
        use = inl & active[prob.view_of]
        r, ok, _ = prob.evaluate(ctrl, R, t)
        nrm = np.linalg.norm(r, axis=1)
        sig = max(_loss.robust_sigma(nrm[use & ok]), 1e-12)
        if prob.sigma_known:
            sig = max(sig, 1.0)
        ctrl, R, t, it, conv = _lm(prob, ctrl, R, t, use, loss, loss_scale, sig, max_iter,
                                   progress, it_total, tol=ROUND_TOL)
        it_total += it
        if not reject:
            break
        r, ok, _ = prob.evaluate(ctrl, R, t)
        nrm = np.linalg.norm(r, axis=1)
        cur = use & ok
        allw = nrm[cur]
        sig = float(np.sqrt(np.mean(allw ** 2) / 2)) if allw.size else 1.0
        if allw.size:
            sig = min(sig, GROSS_RMS_FACTOR * _loss.robust_sigma(allw))
        sig = max(sig, 1e-12)
        if prob.sigma_known:
            sig = max(sig, 1.0)
        new_inl = ok & (nrm <= kthr * sig)
        cnt = np.bincount(prob.view_of[new_inl], minlength=prob.V)
        new_active = active & (cnt >= min_view)
        if not new_active[prob.ref]:
            raise DegenerateError("surface calibration: the reference view lost its points in "
                                  "outlier rejection; the start model does not fit these data")
        history.append({"round": rnd, "sigma": sig, "iterations": it,
                        "inliers": int((new_inl & new_active[prob.view_of]).sum())})
        changed = not np.array_equal(new_inl & new_active[prob.view_of], cur)
        inl, active = new_inl, new_active
        if not changed:
            break
    use = inl & active[prob.view_of]
    ctrl, R, t, it, converged = _lm(prob, ctrl, R, t, use, "linear", loss_scale, 1.0, max_iter,
                                    progress, it_total)
    it_total += it
    inl = use
    # final: residuals, σ0, covariance on the inliers, plain LS weights
    r, ok, Jl, Jp, _ = prob.evaluate(ctrl, R, t, jac=True)
    use = inl & active[prob.view_of] & ok
    H, _ = prob.normal_equations(Jl, Jp, r, use.astype(float))
    if len(prob.prior_cols):
        H = H + sp.csr_matrix((np.broadcast_to(prob.prior_w, (len(prob.prior_cols),)),
                               (prob.prior_cols, prob.prior_cols)), shape=H.shape)
    _, Jn = prob.norm_rows(ctrl)
    H = H + (Jn.T @ Jn).tocsr()
    # inactive views: their pose columns are empty; pin them so the system stays regular
    dg = H.diagonal()
    pin = np.zeros(prob.n)
    for v in np.flatnonzero(~active):
        c = prob.pose_col[v][prob.pose_col[v] >= 0]
        pin[c] = 1.0
    H = H + sp.diags(pin)
    n_obs = 2 * int(use.sum())
    span = None
    if prob.start_span is not None:
        # the start's span in the free columns, tangent to the parameterisation constraints
        # (norm_rows), so that it carries no weight of theirs (start_aware_covariance)
        span = prob.start_span[prob.free_flat]
        Jc = Jn[:, :prob.ncf]
        span = span - Jc.T @ np.asarray(spla.spsolve((Jc @ Jc.T).tocsc(), Jc @ span)).reshape(
            -1, span.shape[1])
    # the prior's share of the free parameters: tr(W H⁻¹) over the control block (1 per
    # coordinate a stiff prior holds, 0 where the data dominate); minus the pinned views and the
    # parameterisation constraints (norm_rows: 1 per control point, 2 non-central) of the
    # control points no prior holds
    _, Sinv, pblocks, held, Sbeta = _schur_solve(prob, H, np.zeros(prob.n), want_cov=True,
                                          prior=(prob.prior_cols, prob.prior_w), sandwich=SANDWICH,
                                          span=span)
    n_eff = prob.n - int(pin.sum()) - held
    n_con = (1 if prob.central else 2) * int((~prob.regularised).sum())
    n_free = n_eff - n_con
    ssq = float(np.sum(r[use] ** 2))
    sigma0 = float(np.sqrt(ssq / max(n_obs - n_free, 1)))
    s2 = 1.0 if prob.sigma_known else sigma0 ** 2
    ncp = prob.nv * prob.nu * 6
    cc = np.zeros((ncp, ncp))
    ff = prob.free_flat
    cc[np.ix_(ff, ff)] = s2 * Sinv
    pose_cov = np.full((prob.V, 6, 6), np.nan)
    for v in range(prob.V):
        if not active[v]:
            continue
        cols = prob.pose_col[v]
        fr = cols >= 0
        C6 = np.zeros((6, 6))
        if pblocks[v] is not None:
            C6[np.ix_(fr, fr)] = s2 * pblocks[v][1]
        pose_cov[v] = C6
    residuals, inliers = [], []
    o = 0
    rw = prob.evaluate(ctrl, R, t, whiten=False)[0]
    for v in range(prob.V):
        sl = slice(o, o + prob.sizes[v])
        o += prob.sizes[v]
        if active[v]:
            residuals.append(rw[sl])
            inliers.append(use[sl])
        else:
            residuals.append(np.full((prob.sizes[v], 2), np.nan))
            inliers.append(np.zeros(prob.sizes[v], bool))
    return BAResult(ctrl=ctrl, R=R, t=t, active=active, residuals=residuals, inliers=inliers,
                    sigma0=sigma0, sigma_known=prob.sigma_known, converged=converged,
                    iterations=it_total, ctrl_cov=cc, pose_cov=pose_cov,
                    regularised=prob.regularised, history=history, n_eff=float(n_eff),
                    start_span=None if Sbeta is None else _full_rows(span, ff, ncp),
                    start_cov=None if Sbeta is None else s2 * Sbeta)


def _full_rows(X, rows, n):
    out = np.zeros((n,) + X.shape[1:])
    out[rows] = X
    return out


def transform_lines(ctrl, R, t):
    """Control points (or lines) ``(…, 6)`` moved by ``X' = R X + t``: ``d' = R d``,
    ``m' = R m + t × R d`` (linear, so a spline surface transforms exactly)."""
    c = np.asarray(ctrl, float)
    d = c[..., :3] @ np.asarray(R).T
    m = c[..., 3:] @ np.asarray(R).T + np.cross(np.asarray(t, float), d)
    return np.concatenate([d, m], -1)


def line_map(R, t):
    """The 6×6 matrix of :func:`transform_lines` (``[d; m] → [R d; R m + t × R d]``)."""
    T = np.zeros((6, 6))
    T[:3, :3] = R
    T[3:, 3:] = R
    T[3:, :3] = so3.skew(np.asarray(t, float)) @ R
    return T


def _congruence(C, T):
    """``K C Kᵀ`` with ``K = diag(T, T, …)`` (one 6×6 ``T`` per control point) as two batched
    matrix products (``C`` is dense over every control coordinate)."""
    m = C.shape[0]
    n = m // 6
    X = (T @ C.reshape(n, 6, m)).reshape(m, m)
    return (X.reshape(m, n, 6) @ T.T).reshape(m, m)


def move_frame(out: BAResult, R, t) -> BAResult:
    """Re-express an adjustment in the camera frame ``X' = R X + t`` (control points, poses and
    their covariances; a gauge change, the residuals are unchanged)."""
    T = line_map(R, t)
    ctrl = transform_lines(out.ctrl, R, t)
    cov = None
    if out.ctrl_cov is not None:
        cov = _congruence(out.ctrl_cov, T)
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    pc = None if out.pose_cov is None else A @ out.pose_cov @ A.T
    out.ctrl, out.ctrl_cov, out.pose_cov = ctrl, cov, pc
    out.R = R @ out.R
    out.t = out.t @ R.T + t
    return out


#: the reflection through the camera's x-y plane used by :func:`mirror_frame`
MIRROR = np.diag([1.0, 1.0, -1.0])


def mirror_frame(out: BAResult) -> BAResult:
    """The mirror image of an adjustment: rays and boards reflected through the camera's x-y plane
    (``X' = M X``, ``M = diag(1, 1, −1)``). Planar boards cannot tell the two apart — a board
    point ``R X + t`` (``X`` in the board plane, ``z = 0``) becomes ``R' X + t'`` with the proper
    rotation ``R' = M R M`` and ``t' = M t``, and it lies on the reflected ray exactly when the
    original lies on the original ray — so every residual is unchanged. Lines: ``d' = M d``,
    ``m' = det(M) M m = −M m``; rotation increments ``δ' = −M δ``."""
    M = MIRROR
    T = np.zeros((6, 6))
    T[:3, :3] = M
    T[3:, 3:] = -M
    ctrl = out.ctrl @ T.T
    cov = None
    if out.ctrl_cov is not None:
        cov = _congruence(out.ctrl_cov, T)
    A = np.zeros((6, 6))
    A[:3, :3] = -M
    A[3:, 3:] = M
    pc = None if out.pose_cov is None else A @ out.pose_cov @ A.T
    out.ctrl, out.ctrl_cov, out.pose_cov = ctrl, cov, pc
    out.R = M @ out.R @ M
    out.t = out.t @ M.T
    return out
