"""An image-fixed error as a variance component of a covariance-weighted calibration (issue 11).

An error fixed in the *image* — a mirror's surface ripple, a lens or sensor defect — moves every
corner that falls at the same pixel by the same amount in every view; the detector's covariances
cannot show it, and it is neither a board-point error (that one repeats by point id) nor a
smooth model error (the camera model and its free-function layer are for that). Its model is a
random field in image coordinates shared by all views: ``Cov(e_i, e_j) = s² k(|x_i − x_j| / ℓ) I₂``
with the compactly supported Wendland kernel ``k(r) = (1 − r)⁴₊ (4 r + 1)`` (positive definite
in the plane), support radius ``ℓ``.

What is estimated, and how (:func:`image_fixed_component`): the calibration's solution is
linearised on the *nominal* board — the observations ``y`` (pixel residuals), the Jacobian ``J``
of the free intrinsics and the poses — and the covariance of ``y`` is decomposed by restricted
maximum likelihood (REML, Fisher scoring = iterated MINQUE; Koch 1999, Förstner 1979) into

* the detector's covariances ``C_det`` *as given* (coefficient 1: their honesty stays visible),
* a remaining per-corner excess ``σ_e² I`` (white: what second differences along the board show),
* the board-point error ``σ_X² J_X J_Xᵀ`` (the same target point in every view, through ``∂q/∂X``),
* smooth components over more than a corner spacing ``h`` (support 2 or 4 ``h``, the better),
  kept where the likelihood-ratio test does (3 dof, :data:`ALPHA`): a field shared by the views
  (what a camera model that does not fit leaves — the model-error test's concern) and one of
  its own per view (board warp, corner errors correlated between neighbours),
* the image-fixed field within one corner spacing, ``s² K(ℓ)``, ``ℓ`` profiled over
  :data:`LENGTH_FRACTIONS` × ``h`` (``h`` the median nearest-neighbour distance in a view),

all non-negative. The field is switched on only where the data determine it: the
likelihood-ratio test against ``s = 0`` beside the other components (χ² with 2 dof for ``s``
and ``ℓ``, conservative for the boundary) at :data:`ALPHA`; corners of different views that do
not come within ``ℓ`` of each other give it no information and it stays off, with the reason
reported. Smooth structure is reported, never absorbed into the field.

Exact and cheap: the estimation uses the exact dense generalised least squares of the linearised
problem (one Cholesky factor of ``C`` per iteration; a few thousand observations take seconds).
The calibration's solver keeps its block-diagonal (per-corner 2×2) weights — its estimate is
unbiased whatever the field — and the field enters its *stochastic model* here: ``sigma0`` is
``√(yᵀ P y / (n − u))`` with ``C = C_det + σ_X² J_X J_Xᵀ + s² K`` (the per-corner excess and the
smooth components left out: they are what σ̂0 is to show — a detector question and a model
error that no component can honestly absorb), and the intrinsics' covariance is the generalised
one ``(Jᵀ C⁻¹ J)⁻¹``. Why not a block-diagonal cluster GLS in the solver: the board component
links every view of a point, so the clusters of the exact covariance are not small; at these
sizes the dense factor is exact and takes seconds. A free-function (``X+ff``) field is taken
as known (its parameters are not among the unknowns).
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..geometry import so3

#: significance level of the likelihood-ratio test that switches the field on (that of the
#: target-point σ, :mod:`.target_variance`)
ALPHA = 1e-3
#: the image-fixed field's support radii profiled, as fractions of the corner spacing
LENGTH_FRACTIONS = (0.125, 0.25, 0.5, 1.0)
#: the smooth nuisance components' support radii (fractions of the corner spacing)
SMOOTH_FRACTIONS = (2.0, 4.0)
#: the dense estimator's size limit (observations = 2 × corners)
MAX_OBSERVATIONS = 9000
#: … and intrinsics (a generic surface model's control points are left out)
MAX_PARAMS = 200
ITERATIONS = 30
TOL = 1e-4


def wendland(r):
    """Wendland φ₃,₁: ``(1 − r)⁴ (4 r + 1)`` for ``0 ≤ r < 1``, else 0 (``k(0) = 1``)."""
    r = np.asarray(r, float)
    return np.where(r < 1.0, (1.0 - np.minimum(r, 1.0)) ** 4 * (4.0 * r + 1.0), 0.0)


class Linearised:
    """The nominal-board calibration problem linearised at a result's solution: ``y`` (n,),
    ``J`` (n, u), detector covariance blocks ``cdet`` (K, 2, 2), pixels ``q`` (K, 2), the view
    of each corner ``view`` (K,), its target-point key ``key`` (K,) and ``∂q/∂X`` in px/mm
    ``JX`` (K, 2, 3); ``names`` of the intrinsics' columns."""

    def __init__(self, result, free=None):
        obs, model = result.observations, result.model
        if obs is None:
            raise InputError("image_fixed_component: the result holds no observations")
        names = list(model.names())
        if free is None:
            cov = model.covariance
            free = (np.ones(len(names), bool) if cov is None
                    else np.diag(np.asarray(cov, float)) > 0)
        free = np.asarray(free, bool)
        views = [v for v in range(len(obs.views))
                 if np.all(np.isfinite(result.poses[v])) and result.inliers[v].any()]
        nf, V = int(free.sum()), len(views)
        rows_y, rows_J, cd, qq, vw, keys, jx = [], [], [], [], [], [], []
        index = {}
        for a, v in enumerate(views):
            view = obs.views[v]
            if view.cov_px is None:
                raise InputError(f"image_fixed_component: view {view.image} states no cov_px; "
                                 "the image-fixed error is estimated beside known pixel "
                                 "covariances only")
            X = obs.object_points(view)
            q = np.asarray(view.pixels, float)
            L = np.asarray(result.poses[v], float)
            R = so3.exp(L[:3])
            qh, JP, Jt = model.project(X @ R.T + L[3:], jacobians=True)
            ok = np.asarray(result.inliers[v], bool) & np.all(np.isfinite(qh), 1)
            # rotation columns by central differences of the rotation vector (6 projections)
            Jw = np.zeros((len(q), 2, 3))
            for c in range(3):
                d = np.zeros(3)
                d[c] = 1e-6
                qp = model.project(X @ so3.exp(L[:3] + d).T + L[3:])
                qm = model.project(X @ so3.exp(L[:3] - d).T + L[3:])
                Jw[:, :, c] = (qp - qm) / 2e-6
            K = int(ok.sum())
            Jrow = np.zeros((K, 2, nf + 6 * V))
            Jrow[:, :, :nf] = Jt[ok][:, :, free]
            Jrow[:, :, nf + 6 * a:nf + 6 * a + 3] = Jw[ok]
            Jrow[:, :, nf + 6 * a + 3:nf + 6 * a + 6] = JP[ok]
            rows_y.append((q - qh)[ok])
            rows_J.append(Jrow)
            cd.append(np.asarray(view.cov_px, float)[ok])
            qq.append(q[ok])
            vw.append(np.full(K, a))
            keys.append([index.setdefault((view.target, int(i)), len(index))
                         for i in np.asarray(view.ids)[ok]])
            jx.append(1e-3 * (JP @ R)[ok])
        self.y = np.concatenate(rows_y).ravel()
        self.J = np.concatenate(rows_J).reshape(-1, nf + 6 * V)
        self.cdet = np.concatenate(cd)
        self.q = np.concatenate(qq)
        self.view = np.concatenate(vw)
        self.key = np.concatenate([np.asarray(k, np.int64) for k in keys])
        self.JX = np.concatenate(jx)
        self.names = [n for n, f in zip(names, free) if f]
        # columns the data do not determine (a gauge, a parameter the fit held by pinv) are
        # dropped: pivoted QR of the column-scaled Jacobian, relative tolerance 1e-9
        from scipy.linalg import qr
        sc = np.linalg.norm(self.J, axis=0)
        sc[sc == 0] = 1.0
        _, Rq, piv = qr(self.J / sc, mode="economic", pivoting=True)
        d = np.abs(np.diag(Rq))
        keep = np.sort(piv[:int(np.sum(d > 1e-9 * d[0]))])
        self.dropped = [self.names[j] if j < nf else f"pose{(j - nf) // 6}[{(j - nf) % 6}]"
                        for j in sorted(set(range(self.J.shape[1])) - set(keep.tolist()))]
        self.names = [self.names[j] for j in keep if j < nf]
        self.J = self.J[:, keep]
        self.spacing = corner_spacing(self.q, self.view)


def corner_spacing(q, view):
    """Median distance from a corner to its nearest neighbour in the same view (px)."""
    from scipy.spatial import cKDTree
    d = []
    for a in np.unique(view):
        p = q[view == a]
        if len(p) > 1:
            d.append(cKDTree(p).query(p, k=2)[0][:, 1])
    return float(np.median(np.concatenate(d))) if d else float("nan")


def _blocks_to_sparse(n_pts, I, J, B):
    """Sparse (2K, 2K) matrix from 2×2 blocks ``B[k]`` at block position ``(I[k], J[k])``."""
    from scipy import sparse
    r = (2 * np.asarray(I)[:, None, None] + np.arange(2)[None, :, None]).repeat(2, 2)
    c = (2 * np.asarray(J)[:, None, None] + np.arange(2)[None, None, :]).repeat(2, 1)
    return sparse.csr_matrix((np.asarray(B).ravel(), (r.ravel(), c.ravel())),
                             shape=(2 * n_pts, 2 * n_pts))


def board_matrix(lin):
    """``J_X J_Xᵀ`` between corners of the same target point (px²/mm²)."""
    order = np.argsort(lin.key, kind="stable")
    I, J = [], []
    ks = lin.key[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    ends = np.r_[starts[1:], len(ks)]
    for s0, s1 in zip(starts, ends):
        g = order[s0:s1]
        I.append(np.repeat(g, len(g)))
        J.append(np.tile(g, len(g)))
    I, J = np.concatenate(I), np.concatenate(J)
    return _blocks_to_sparse(len(lin.key), I, J, lin.JX[I] @ np.swapaxes(lin.JX[J], 1, 2))


def field_matrix(q, length, view=None):
    """``k(|x_i − x_j| / ℓ) I₂`` over all corner pairs within ``ℓ`` (diagonal included), and the
    number of pairs of corners within ``ℓ`` (each counted once, i ≠ j); with ``view`` (the view
    of each corner) only pairs of the same view: a field of its own in every view."""
    from scipy.spatial import cKDTree
    pairs = cKDTree(q).query_pairs(length, output_type="ndarray")
    if view is not None:
        pairs = pairs[view[pairs[:, 0]] == view[pairs[:, 1]]]
    n = len(q)
    I = np.r_[np.arange(n), pairs[:, 0], pairs[:, 1]]
    J = np.r_[np.arange(n), pairs[:, 1], pairs[:, 0]]
    k = wendland(np.linalg.norm(q[I] - q[J], axis=1) / length)
    return _blocks_to_sparse(n, I, J, k[:, None, None] * np.eye(2)), len(pairs)


def _det_matrix(lin):
    n = len(lin.q)
    return _blocks_to_sparse(n, np.arange(n), np.arange(n), lin.cdet)


def _reml_terms(C, J, y):
    """``(P, Py, ℓ)`` for the dense covariance ``C``: ``P = C⁻¹ − C⁻¹J (JᵀC⁻¹J)⁻¹ JᵀC⁻¹`` and the
    REML log-likelihood ``−½ (log|C| + log|JᵀC⁻¹J| + yᵀPy)`` (constants dropped)."""
    from scipy.linalg import cho_factor, cho_solve
    cf = cho_factor(C, lower=True, check_finite=False)
    Ci = cho_solve(cf, np.eye(len(C)), check_finite=False)
    CiJ = Ci @ J
    M = J.T @ CiJ
    mf = cho_factor(M, lower=True, check_finite=False)
    P = Ci - CiJ @ cho_solve(mf, CiJ.T, check_finite=False)
    Py = P @ y
    ll = -0.5 * (2 * np.sum(np.log(np.diag(cf[0]))) + 2 * np.sum(np.log(np.diag(mf[0])))
                 + float(y @ Py))
    return P, Py, ll, M


def reml(y, J, V0, comps, theta0=None, iterations=ITERATIONS):
    """REML of ``Cov(y) = V0 + Σ θ_k V_k`` (``V0`` known, ``θ ≥ 0``) by Fisher scoring (the
    iterated MINQUE ``F θ = q − f₀``, ``F_kl = tr(P V_k P V_l)``, ``q_k = yᵀPV_kPy``,
    ``f₀_k = tr(P V_k P V0)``); a component whose solution goes negative is fixed at 0.
    Returns ``(θ, cov θ = 2 F⁻¹ (free ones), log-likelihood, iterations)``."""
    K = len(comps)
    V0d = V0.toarray()
    Vd = [c.toarray() for c in comps]
    th = np.array(theta0 if theta0 is not None else [1e-3] * K, float)
    act = np.ones(K, bool)
    F = np.eye(K)
    for it in range(1, iterations + 1):
        C = V0d + sum(t * v for t, v in zip(th, Vd))
        P, Py, ll, _ = _reml_terms(C, J, y)
        PV = [np.asarray((c @ P).T) for c in comps]         # P V_k (P, V_k symmetric)
        PV0 = np.asarray((V0 @ P).T)
        F = np.array([[np.sum(PV[k] * PV[l].T) for l in range(K)] for k in range(K)])
        qk = np.array([float(Py @ (c @ Py)) for c in comps])
        f0 = np.array([np.sum(PV[k] * PV0.T) for k in range(K)])
        new = np.zeros(K)
        act_n = act.copy()
        while True:
            a = np.flatnonzero(act_n)
            if not len(a):
                break
            sol = np.linalg.solve(F[np.ix_(a, a)], (qk - f0)[a])
            if np.all(sol >= 0):
                new[a] = sol
                break
            act_n[a[np.argmin(sol)]] = False
        scale = max(np.max(np.abs(th)), 1e-12)
        done = np.max(np.abs(new - th)) <= TOL * scale + 1e-12 and np.array_equal(act_n, act)
        th, act = new, act_n
        if done:
            break
    C = V0d + sum(t * v for t, v in zip(th, Vd))
    _, _, ll, _ = _reml_terms(C, J, y)
    cov = np.zeros((K, K))
    a = np.flatnonzero(act)
    if len(a):
        cov[np.ix_(a, a)] = 2.0 * np.linalg.inv(F[np.ix_(a, a)])
    return th, cov, ll, it


def image_fixed_component(result, free=None, lengths=None, alpha=ALPHA):
    """:func:`estimate_image_fixed` with one BLAS thread (its dense products are small; the
    machine's other threads are better used by the caller)."""
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1, user_api="blas"):
        return estimate_image_fixed(result, free, lengths, alpha)


def apply_image_fixed(result):
    """Carry the image-fixed field into the calibration ``result`` where the data determine it:
    ``metadata["image_fixed"]`` always holds the report (with the reason when the field is off;
    only ``cov_px`` data can show it); when on, ``result.sigma0`` and ``metadata["sigma0"]`` are
    the σ̂0 with the field in the stochastic model (the fit's own kept as
    ``metadata["sigma0_without_image_fixed"]``) and the model's covariance of the determined
    intrinsics is the generalised one (the fit's estimate itself is unchanged: module)."""
    obs = result.observations
    if obs is None or not obs.views or any(v.cov_px is None for v in obs.views):
        rep = {"determined": False, "reason": "the views state no pixel covariances (cov_px): "
               "an image-fixed error is estimated beside known pixel covariances only"}
    elif result.model.n_params > MAX_PARAMS:
        rep = {"determined": False, "reason": f"a model of {result.model.n_params} parameters: "
               f"the dense estimator takes at most {MAX_PARAMS} intrinsics"}
    else:
        rep = image_fixed_component(result)
    m = result.model
    cov = rep.pop("intrinsics_covariance", None)
    if rep["determined"]:
        m.metadata["sigma0_without_image_fixed"] = result.sigma0
        result.sigma0 = m.metadata["sigma0"] = rep["sigma0"]
        if m.covariance is not None and cov is not None:
            names = list(m.names())
            idx = [names.index(n) for n in cov["names"]]
            C = np.zeros_like(m.covariance)
            rest = [j for j in range(len(names)) if j not in idx]
            C[np.ix_(rest, rest)] = m.covariance[np.ix_(rest, rest)]
            C[np.ix_(idx, idx)] = np.asarray(cov["matrix"])
            m.covariance = C
    m.metadata["image_fixed"] = rep
    return result


def estimate_image_fixed(result, free=None, lengths=None, alpha=ALPHA):
    """Decompose the weighted calibration's residual covariance and estimate the image-fixed
    field (see module). ``result``: a :class:`~.CalibrationResult` with ``cov_px`` on every
    view; ``lengths``: support radii (px) to profile (default :data:`LENGTH_FRACTIONS` × the
    corner spacing). Returns the report (the ``image_fixed`` entry of the metadata):
    ``determined`` (switched on), ``sigma_px`` / ``sigma_sd_px`` (``s`` and its standard
    deviation), ``length_px``, ``pairs`` (corner pairs of the field within ``ℓ``, of different
    views), ``p_value`` (likelihood ratio against no field), ``sigma0`` (with the component in
    the stochastic model) and ``sigma0_without`` (detector and board only, the same
    linearisation), ``decomposition`` (per component its value and its share of the expected
    weighted square sum), ``intrinsics_sigma_ratio`` (σ with / without the field, per free
    intrinsic), or ``reason`` when the field is off."""
    from scipy.special import chdtrc
    lin = Linearised(result, free)
    n, u = lin.J.shape
    if n > MAX_OBSERVATIONS:
        return {"determined": False, "reason": f"{n} observations exceed the dense estimator's "
                f"{MAX_OBSERVATIONS}", "observations": n}
    V0 = _det_matrix(lin)
    from scipy import sparse
    VE = sparse.identity(n, format="csr")
    VX = board_matrix(lin)
    h = lin.spacing
    lengths = [f * h for f in LENGTH_FRACTIONS] if lengths is None else list(lengths)
    rep = {"determined": False, "spacing_px": h, "lengths_px": lengths, "observations": n,
           "unknowns": u, "undetermined_columns": lin.dropped, "alpha": alpha}
    # detector (given) + per-corner excess + board
    th00, cov00, ll00, _ = reml(lin.y, lin.J, V0, [VE, VX])
    # smooth structure over more than a corner spacing: shared by the views (a model error of
    # the camera model) and per view (board warp, corner errors correlated between neighbours)
    best = None
    for ell in [f * h for f in SMOOTH_FRACTIONS]:
        VS, _ = field_matrix(lin.q, ell)
        VW, _ = field_matrix(lin.q, ell, lin.view)
        th, cov, ll, _ = reml(lin.y, lin.J, V0, [VE, VX, VS, VW], theta0=list(th00) + [1e-3] * 2)
        if best is None or ll > best[3]:
            best = (ell, th, cov, ll, VS, VW)
    ell_s, th_s, cov_s, ll_s, VS, VW = best
    lr_s = max(2.0 * (ll_s - ll00), 0.0)
    p_s = float(chdtrc(3, lr_s))
    smooth = p_s < alpha and (th_s[2] > 0 or th_s[3] > 0)
    rep["smooth"] = {"length_px": ell_s, "shared_sigma_px": math.sqrt(th_s[2]),
                     "per_view_sigma_px": math.sqrt(th_s[3]), "p_value": p_s, "lr": lr_s,
                     "in_decomposition": bool(smooth)}
    if smooth:
        nuis, names, th_n, cov_n, ll_n = ([VE, VX, VS, VW], ["excess", "board", "smooth_shared",
                                          "smooth_per_view"], th_s, cov_s, ll_s)
    else:
        nuis, names, th_n, cov_n, ll_n = [VE, VX], ["excess", "board"], th00, cov00, ll00
    # the image-fixed field within a corner spacing, beside the nuisance components
    best, profile = None, []
    for ell in [x for x in lengths if x <= h * (1 + 1e-9)]:
        cross = _cross_pairs(lin, ell)
        if cross == 0:
            continue
        VI, _ = field_matrix(lin.q, ell)
        th, cov, ll, it = reml(lin.y, lin.J, V0, nuis + [VI], theta0=list(th_n) + [1e-3])
        profile.append({"length_px": ell, "loglik_gain": ll - ll_n, "sigma_px": math.sqrt(th[-1]),
                        "excess_px": math.sqrt(th[0]), "cross_pairs": cross, "iterations": it})
        if best is None or ll > best[3]:
            best = (ell, th, cov, ll, VI, cross, it)
    rep["profile"] = profile

    def sigma0(C):
        _, Py, _, M = _reml_terms(C, lin.J, lin.y)
        return math.sqrt(float(lin.y @ Py) / (n - u)), M

    # σ̂0 of the calibration's stochastic model: the detector's covariances and the board's σ
    # (the smooth components and the excess are not in it: they are what σ̂0 is to show)
    s0_without, M_w = sigma0((V0 + th_n[1] * VX).toarray())
    rep.update(sigma0=s0_without, sigma0_without=s0_without,
               decomposition=_decomp(lin, V0, nuis, th_n, cov_n, names))
    if best is None:
        rep["reason"] = ("no corners of different views come within a corner spacing "
                         f"({h:.3g} px) of each other: the views do not overlap in the image")
        return rep
    ell, th, cov, ll, VI, cross, it = best
    lr = max(2.0 * (ll - ll_n), 0.0)
    p = float(chdtrc(2, lr))
    s2 = th[-1]
    rep.update(length_px=ell, pairs=cross, p_value=p, lr=lr, iterations=it,
               sigma_px=math.sqrt(s2),
               sigma_sd_px=(math.sqrt(cov[-1, -1]) / (2 * math.sqrt(s2)) if s2 > 0 else None))
    if p < alpha and s2 > 0:
        s0, M = sigma0((V0 + th[1] * VX + s2 * VI).toarray())
        nf = len(lin.names)
        sd_w = np.sqrt(np.diag(np.linalg.inv(M_w))[:nf])
        sd = np.sqrt(np.diag(np.linalg.inv(M))[:nf])
        rep.update(determined=True, sigma0=s0,
                   decomposition=_decomp(lin, V0, nuis + [VI], th, cov, names + ["image"]),
                   intrinsics_sigma_ratio=dict(zip(lin.names, (sd / sd_w).tolist())),
                   intrinsics_covariance={"names": lin.names,
                                          "matrix": np.linalg.inv(M)[:nf, :nf].tolist()})
    else:
        rep["reason"] = (f"the field is not determined by the data (likelihood ratio "
                         f"{lr:.3g}, p = {p:.2g} ≥ {alpha:g}, {cross} corner pairs of "
                         f"different views within {ell:.3g} px)")
    return rep


def _cross_pairs(lin, ell):
    from scipy.spatial import cKDTree
    pairs = cKDTree(lin.q).query_pairs(ell, output_type="ndarray")
    return int(np.sum(lin.view[pairs[:, 0]] != lin.view[pairs[:, 1]])) if len(pairs) else 0


def _decomp(lin, V0, comps, th, cov, names):
    """Per component its estimate (σ, px or mm) ± its standard deviation and its share of the
    expected weighted (``C_det⁻¹``) square sum of the weighted fit's residuals,
    ``θ_k tr(W R V_k Rᵀ)`` with ``R = I − J (JᵀWJ)⁻¹ JᵀW``."""
    from scipy.linalg import cho_factor, cho_solve
    Wb = np.linalg.inv(lin.cdet)
    W = _blocks_to_sparse(len(lin.q), np.arange(len(lin.q)), np.arange(len(lin.q)), Wb)
    WJ = W @ lin.J
    mf = cho_factor(lin.J.T @ WJ)
    # R = I − J G with G = N⁻¹ JᵀW; tr(W R V Rᵀ) = tr(WV) − 2 tr(G V W J) + tr(JᵀWJ G V Gᵀ)
    G = cho_solve(mf, WJ.T)
    N = lin.J.T @ WJ

    def expected(V):
        VWJ = V @ WJ                                     # V W J (n, u)
        GV = np.asarray((V @ G.T).T)                     # G V (u, n)
        return float((W.multiply(V)).sum() - 2 * np.sum(G * VWJ.T) + np.sum(N * (GV @ G.T)))

    parts = {"detector": {"share": expected(V0)}}
    for k, (nm, V) in enumerate(zip(names, comps)):
        val, sd = th[k], math.sqrt(max(cov[k, k], 0.0))
        sig = math.sqrt(val) if val > 0 else 0.0
        parts[nm] = {"sigma": sig, "sigma_sd": (sd / (2 * sig)) if sig > 0 else None,
                     "share": val * expected(V)}
    tot = sum(p["share"] for p in parts.values())
    for p in parts.values():
        p["share"] = p["share"] / tot
    rw = lin.y - lin.J @ (G @ lin.y)
    parts["observed_wss_over_expected"] = float(rw @ (W @ rw)) / tot
    return parts
