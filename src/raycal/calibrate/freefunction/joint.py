"""Joint estimation of the local distortion field and every view's pose (001 §4.4 with the
poses freed): a damped Gauss–Newton loop whose normal equations are solved by their structure.

Not :func:`raycal.solver.solve`: the field's prior weight (noise/amplitude) is re-estimated between
steps and the field block, shared by x and y, is the one eliminated (one Cholesky per step)."""
from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_limits

from ...errors import DegenerateError
from .field import LocalField, noise_variance, sqexp_1d

#: BLAS threads while :func:`joint_field` runs (``None``: leave the BLAS library as it is). Its
#: linear algebra is hundreds of medium-sized (≤ ~2000) factorisations and products: on a busy
#: machine a multi-threaded OpenBLAS waits for its descheduled threads at every synchronisation
#: (2 cores shared with other processes: Cholesky of 1180 × 1180 in 0.12–0.7 s threaded against
#: 0.02 s on one thread), while one thread loses at most the core count on an idle machine.
JOINT_BLAS_THREADS = 1


def pose_jacobians_stacked(model, poses, X, own):
    """Projection ``u (N, 2)`` and ``∂u/∂pose (N, 2, 6)`` (additive on the rotation vector and
    the translation) for the points ``X (N, 3)`` of many views at
    once, ``own (N,)`` indexing ``poses (V, 6)``: analytic, by the chain rule
    ``∂u/∂r = ∂u/∂Y · ∂(R(r)X)/∂r``, ``∂u/∂t = ∂u/∂Y`` with the model's point Jacobian, one
    projection call for all views."""
    from ...geometry import so3
    Pv = poses[own]
    Y, Jr, _ = so3.transform(Pv[:, :3], Pv[:, 3:], X, jacobian=True)
    u, JY, _ = model.project(Y, jacobians=True)
    return u, np.concatenate([JY @ Jr, JY], -1)


def _sqexp_factors(U, cx, cy, length):
    """1-D squared-exponential factors of the grid basis at ``U (N, 2)``: ``(N, len(cx))``,
    ``(N, len(cy))``; the basis function of centre ``(cx[i], cy[j])`` (index ``j·len(cx) + i``,
    the order of ``np.meshgrid(cx, cy)``) is their product."""
    return sqexp_1d(U[:, 0][:, None] - cx[None, :], length), sqexp_1d(U[:, 1][:, None] - cy[None, :], length)


def _grid_field_values(ex, ey, coef, ncx, ncy):
    """``Σ_k Φ_k(u) c_k`` for the grid basis from its 1-D factors, without forming ``Φ``:
    ``Σ_j ey_j Σ_i ex_i c_{j,i}`` (``O(N · K)``)."""
    out = np.empty((len(ex), 2))
    for d in range(2):
        out[:, d] = np.einsum("ni,ni->n", ey @ coef[:, d].reshape(ncy, ncx), ex)
    return out


def normal_solve(A, own, V, B, r, reg_f, damp):
    """One Gauss–Newton step of the joint problem by its structure (the maths of the dense
    normal equations ``(MᵀM + diag(reg)) x = Mᵀ b`` of :func:`joint_field`, solved exactly):

    unknowns ``[δpose_v (6 each) | field_x (F) | field_y (F)]`` with the field basis ``B (N, F)``
    (RBFs and polynomial terms) shared by both coordinates. The normal matrix is

        [ H_pp     H_px   H_py ]      H_pp = blockdiag_v Σ_{k∈v} A_kᵀ A_k  (+ damping)
        [ H_pxᵀ    G      0    ]      H_pc = Σ_{k∈v} A_k[c]ᵀ B_k   (c = x, y; row c of A_k)
        [ H_pyᵀ    0      G    ]      G = BᵀB + diag(reg_f)        (one matrix for x and y)

    G is factorised once (Cholesky, G = LLᵀ) and the field eliminated: the pose Schur complement
    ``S = H_pp − Σ_c H_pc G⁻¹ H_pcᵀ`` (6V × 6V) gives δpose, then ``field_c = G⁻¹(Bᵀr_c − H_pcᵀ δpose)``.
    ``damp (V, 6)`` is added to the diagonal of ``H_pp`` (the Levenberg term, plus 1e-12);
    ``A (N, 2, 6)`` are the pose Jacobians of the points, ``own (N,)`` their views in ascending
    order (each view's points contiguous), ``r (N, 2)`` their residuals. Returns ``(δpose (V, 6), field (F, 2))``; ``None`` when G is not positive definite."""
    import scipy.linalg as sla
    N, F = B.shape
    own = np.asarray(own)
    present, starts = np.unique(own, return_index=True)
    Hpp = np.zeros((V, 6, 6))
    Hpp[present] = np.add.reduceat(np.einsum("nki,nkj->nij", A, A), starts, axis=0)
    bp = np.zeros((V, 6))
    bp[present] = np.add.reduceat(np.einsum("nki,nk->ni", A, r), starts, axis=0)
    Hpc = np.zeros((2, V, 6, F))
    ends = np.append(starts[1:], N)
    for v, a, b in zip(present, starts, ends):
        for c in range(2):
            Hpc[c, v] = A[a:b, c, :].T @ B[a:b]
    idx = np.arange(6)
    Hpp[:, idx, idx] += damp
    # G = BᵀB, lower triangle only (BLAS syrk; B in C order is Bᵀ in Fortran order)
    G = sla.blas.dsyrk(1.0, B.T, lower=1)
    G[np.diag_indices_from(G)] += reg_f
    L, info = sla.lapack.dpotrf(G, lower=1, clean=1, overwrite_a=1)
    if info != 0:
        return None
    # one triangular solve for [H_pxᵀ | H_pyᵀ | Bᵀr_x | Bᵀr_y]
    R = np.concatenate([Hpc[0].reshape(6 * V, F).T, Hpc[1].reshape(6 * V, F).T, B.T @ r], 1)
    Y = sla.solve_triangular(L, R, lower=True, check_finite=False)
    Z = (Y[:, :6 * V], Y[:, 6 * V:12 * V])
    z = (Y[:, 12 * V], Y[:, 12 * V + 1])
    S = -(Z[0].T @ Z[0] + Z[1].T @ Z[1])
    for v in range(V):
        S[6 * v:6 * v + 6, 6 * v:6 * v + 6] += Hpp[v]
    dp = np.linalg.solve(S, bp.reshape(-1) - Z[0].T @ z[0] - Z[1].T @ z[1])
    rhs = np.stack([z[0] - Z[0] @ dp, z[1] - Z[1] @ dp], 1)
    field = sla.solve_triangular(L, rhs, lower=True, trans="T", check_finite=False)
    return dp.reshape(V, 6), field


def normal_solve_dense(A, own, V, B, r, reg_f, damp):
    """The same step from the dense normal equations (reference for :func:`normal_solve`
    and its fallback)."""
    N, F = B.shape
    M = np.zeros((2 * N, 6 * V + 2 * F))
    rows = np.arange(N)
    for j in range(6):
        M[2 * rows, 6 * own + j] = A[:, 0, j]
        M[2 * rows + 1, 6 * own + j] = A[:, 1, j]
    M[0::2, 6 * V:6 * V + F] = B
    M[1::2, 6 * V + F:] = B
    NtN = M.T @ M
    NtN[np.diag_indices_from(NtN)] += np.concatenate([damp.reshape(-1), reg_f, reg_f])
    x = np.linalg.solve(NtN, M.T @ r.reshape(-1))
    return x[:6 * V].reshape(V, 6), np.stack([x[6 * V:6 * V + F], x[6 * V + F:]], 1)


def joint_field(base, data, poses, image_size, sigma2=None, spacing=None, iters=40, use=None, tol=1e-3):
    """The local field and every view's pose estimated together (Gauss–Newton on
    ``r_k = q_k − X(P_k; pose_v) − Φ(u_k) c``): the field is an expansion in Gaussian radial basis
    functions on a square grid (``spacing`` px, width = spacing) with a zero-mean Gaussian prior
    on ``c`` (ridge; the GP view of the field, amplitude from the residuals, noise from
    nearest-neighbour differences or the given σ²). Estimating poses and field jointly removes
    the part of the local distortion each view's pose would otherwise absorb (which makes the
    residuals of a plain calibration disagree between views). Iterated until the mean squared
    residual falls by less than ``tol`` (relative) per step, at most ``iters`` steps; the noise
    σ² (when not given) is re-estimated each step from nearest-neighbour differences of the
    current residuals. ``use`` (per view, boolean per point) restricts the fit to those points.
    Returns ``(LocalField, poses)``.

    Each step solves the damped normal equations by their structure (:func:`normal_solve`:
    the field basis is shared by x and y, the poses are block-diagonal, so the field block is
    factorised once and the poses solved from their Schur complement) and evaluates the pose
    Jacobians of all views in one projection call (:func:`pose_jacobians_stacked`), with at most
    ``JOINT_BLAS_THREADS`` BLAS threads."""
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS, so that its thread pool is limited too)
    with threadpool_limits(limits=JOINT_BLAS_THREADS, user_api="blas"):
        return _joint_field(base, data, poses, image_size, sigma2, spacing, iters, use, tol)


def _joint_field(base, data, poses, image_size, sigma2=None, spacing=None, iters=40, use=None, tol=1e-3):
    """The body of :func:`joint_field`."""
    w, h = image_size
    spacing = float(spacing or max(8.0, min(w, h) / 10.0))
    cx = np.arange(-spacing, w + spacing, spacing)
    cy = np.arange(-spacing, h + spacing, spacing)
    C = np.stack(np.meshgrid(cx, cy), -1).reshape(-1, 2)
    K = len(C)
    poses = np.array(poses, dtype=np.float64)
    act = [i for i in range(len(data)) if np.all(np.isfinite(poses[i]))]
    coef = np.zeros((K, 2))
    deg = 3
    pd = (float(w), float(h), deg)
    terms = [(i, j) for i in range(deg + 1) for j in range(deg + 1 - i)]
    T = len(terms)
    pcoef = np.zeros((T, 2))
    field = LocalField("gp", C, coef, np.zeros(K), {"length": spacing, "poly_domain": pd, "poly_coef": pcoef})
    # the points of all active views, stacked once (view k of act owns rows own == k)
    Xs, Qs, Ws, owns = [], [], [], []
    for k, v in enumerate(act):
        X, q, _ = data[v]
        Xs.append(np.asarray(X, float)); Qs.append(np.asarray(q, float))
        Ws.append(np.ones(len(q), bool) if use is None else np.asarray(use[v], bool))
        owns.append(np.full(len(q), k))
    V = len(act)
    if V:
        Xa, Qa, Wa, Oa = (np.concatenate(a) for a in (Xs, Qs, Ws, owns))
    else:
        Xa, Qa, Wa, Oa = np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0, int)
    prev_cost = None
    for it in range(iters):
        uall, Aall = pose_jacobians_stacked(base, poses[act], Xa, Oa)
        sel = (np.all(np.isfinite(uall), 1) & np.all(np.isfinite(Aall), (1, 2))
               & np.all(np.isfinite(Qa), 1) & Wa)
        if not sel.any():
            raise DegenerateError("joint field: no view has a projectable point")
        A, U, own = Aall[sel], uall[sel], Oa[sel]
        r = Qa[sel] - U
        N = len(U)
        ex, ey = _sqexp_factors(U, cx, cy, spacing)
        if it > 0:
            # the pixel is u + Δ(u): its pose Jacobian is (I + ∂Δ/∂u) ∂u/∂pose (without this
            # term the iteration settles where the field and the poses only seem consistent)
            e = 0.5
            exp_, exm = _sqexp_factors(U + [e, 0], cx, cy, spacing)[0], _sqexp_factors(U - [e, 0], cx, cy, spacing)[0]
            eyp, eym = _sqexp_factors(U + [0, e], cx, cy, spacing)[1], _sqexp_factors(U - [0, e], cx, cy, spacing)[1]
            fv = lambda a, b, d: (_grid_field_values(a, b, coef, len(cx), len(cy)) + field._poly_eval(U + d))
            Jd = np.stack([(fv(exp_, ey, [e, 0]) - fv(exm, ey, [-e, 0])) / (2 * e),
                           (fv(ex, eyp, [0, e]) - fv(ex, eym, [0, -e])) / (2 * e)], -1)
            A = (np.eye(2) + Jd) @ A
        Phi = (ey[:, :, None] * ex[:, None, :]).reshape(N, K)                # (N, K)
        px, py = field._poly(U[:, 0], U[:, 1])
        Pb = np.stack([px[:, i] * py[:, j] for i, j in terms], 1)       # (N, T)
        if it == 0:
            s2 = noise_variance(U, r) if sigma2 is None else float(np.mean(sigma2))
            a2 = max(float(np.mean(r ** 2)) - s2, 1e-6)
        elif sigma2 is None:
            # the nearest-neighbour estimate also holds the view-to-view (pose) disagreement the
            # joint fit removes: re-estimate the noise from the current fit's residuals
            e = r - Phi @ coef - Pb @ pcoef
            # nearest-neighbour differences of the CURRENT residuals: the smooth misfit left by
            # a not yet converged field is not counted as noise (the plain mean of e² is, and
            # an inflated σ² strengthens the prior, which keeps the misfit: a self-sustaining bias)
            s2 = max(noise_variance(U, e), 1e-8)
        if it > 0:
            # iterate to convergence: the field and a common pose change are strongly coupled,
            # so a fixed few Gauss–Newton steps stop far from the optimum (001 blob camera:
            # 6 steps leave 0.045 px y-RMSE on held-out points, converged 0.024 px)
            cost = float(np.mean((r - Phi @ coef - Pb @ pcoef) ** 2))
            if it >= 3 and prev_cost is not None and prev_cost - cost <= tol * prev_cost:
                break
            prev_cost = cost
        # unknowns: [δpose (6V) | c_x (K), poly_x (T) | c_y (K), poly_y (T)]; the polynomial
        # part (a global, Tschebycheff-like field) carries no prior, so a large smooth difference
        # between the base model and the camera is not shrunk away
        B = np.hstack([Phi, Pb])
        reg_f = np.zeros(K + T)
        reg_f[:K] = s2 / a2
        reg_f += 1e-12
        # Levenberg damping of the pose block: the field and a common change of all poses are
        # nearly interchangeable; damping keeps the Gauss–Newton steps in the linear range
        diag_pp = np.zeros((V, 6))
        np.add.at(diag_pp, own, np.sum(A ** 2, axis=1))
        damp = 0.1 / (1 + it) ** 2 * diag_pp + 1e-12
        sol = normal_solve(A, own, V, B, r, reg_f, damp)
        if sol is None:
            sol = normal_solve_dense(A, own, V, B, r, reg_f, damp)
        dp, fc = sol
        for k, v in enumerate(act):
            poses[v] = poses[v] + dp[k]
        coef = np.ascontiguousarray(fc[:K])
        pcoef = np.ascontiguousarray(fc[K:])
        field = LocalField("gp", C, coef, np.zeros(K), {"length": spacing, "noise2": s2, "amplitude2": a2,
                                                         "poly_domain": pd, "poly_coef": pcoef})
    field.method = "joint"
    return field, poses
