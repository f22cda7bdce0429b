"""The ``X+ff`` fit's own a-posteriori σ̂0: its residuals weighted by the detections' covariances
over its effective redundancy (the field's effective parameters subtracted).

The refined fit estimates, from the same corners, the base model's intrinsics ``θ``, every
view's pose and the joint field (:mod:`.joint`: squared-exponential RBFs ``c`` under the ridge
prior ``noise²/amplitude²`` plus an unpenalised polynomial part). Linearised at the result,
with whitened Jacobian ``J = W ∂q/∂[θ | poses | field]`` (``W = L⁻¹``, ``cov_px = L Lᵀ``) and
the RBF prior ``P`` in the same whitened units, the fit is the linear smoother
``H = J (JᵀJ + P)⁺ Jᵀ``; under the null hypothesis (whitened errors of unit variance) the
whitened residuals ``(I − H) ε`` have ``E|·|² = tr((I − H)²) = n − 2 tr H + tr H²``: that is
the redundancy. Without the prior ``H`` is a projection and it is ``n − rank J`` (the
parametric count); with it each RBF counts between 0 (held by the prior) and 1 (free), so a
field that follows the noise does not make σ̂0 look better than the detections are. An
estimated board warp adds its parameters to the count.
"""
from __future__ import annotations

import numpy as np

from ...geometry import so3
from ..problem import sqrt_info_from_cov

#: the field's derivative for the chain rule ``∂q/∂u = I + ∂Δ/∂u`` by central differences (px)
_STEP = 0.5


def _field_basis(field, U):
    """The joint field's basis at ``U (N, 2)``: ``(Φ (N, K) RBFs, B (N, T) polynomial terms)``."""
    L = float(field.params["length"])
    d2 = np.sum((U[:, None, :] - field.points[None, :, :]) ** 2, -1)
    Phi = np.exp(-d2 / (2 * L * L))
    if "poly_coef" not in field.params:
        return Phi, np.zeros((len(U), 0))
    px, py = field._poly(U[:, 0], U[:, 1])
    B = np.stack([px[:, i] * py[:, j] for i, j in field._poly_terms()], 1)
    return Phi, B


def effective_sigma0(base, field, data, poses, inliers, residuals, *, warp_params=0):
    """σ̂0 of the ``X+ff`` fit (module docstring). ``base``: the base model (its free
    intrinsics: nonzero variance in its covariance, all when it has none); ``field``: the
    :class:`~.field.LocalField` of the joint estimate (``method`` "joint"/"gp" with the grid
    RBFs) or a zero field, ``None`` when the field is of another estimator (not linearised
    here: the result is ``None``); ``data``: per view ``(X, q, cov_px | None)``; ``poses``,
    ``inliers``, ``residuals``: the refined result's. Returns ``{"sigma0", "redundancy",
    "observations", "effective_params", "field_effective_params", "sigma_known"}`` or ``None``."""
    if field is None:
        return None
    zero = field.method == "zero" or len(field.points) == 0
    cov = base.covariance
    free = (np.ones(base.n_params, bool) if cov is None
            else np.diag(np.asarray(cov, float)) != 0.0)
    act = [i for i in range(len(data)) if np.all(np.isfinite(poses[i])) and np.any(inliers[i])]
    if not act:
        return None
    known = all(data[i][2] is not None for i in act)
    rows_t, rows_p, rows_f, rw, s2px = [], [], [], [], []
    nf = 0 if zero else len(field.points) + (len(field._poly_terms()) if "poly_coef" in field.params else 0)
    for k, i in enumerate(act):
        X, q, c = data[i]
        m = np.asarray(inliers[i], bool) & np.all(np.isfinite(residuals[i]), 1)
        if not m.any():
            continue
        Y, Jr, _ = so3.transform(poses[i, :3], poses[i, 3:], np.asarray(X, float)[m], jacobian=True)
        u, JY, Jt = base.project(Y, jacobians=True)
        Jpose = np.concatenate([JY @ Jr, JY], -1)                       # (n, 2, 6)
        if zero:
            D = np.broadcast_to(np.eye(2), (len(u), 2, 2))
        else:
            e = _STEP
            D = np.eye(2) + np.stack([(field(u + [e, 0]) - field(u - [e, 0])) / (2 * e),
                                      (field(u + [0, e]) - field(u - [0, e])) / (2 * e)], -1)
        W = (np.broadcast_to(np.eye(2), (len(u), 2, 2)) if c is None
             else sqrt_info_from_cov(np.asarray(c, float)[m]))
        WD = W @ D
        rows_t.append((WD @ Jt[:, :, free]).reshape(-1, int(free.sum())))
        P6 = np.zeros((len(u), 2, 6 * len(act)))
        P6[:, :, 6 * k:6 * k + 6] = WD @ Jpose
        rows_p.append(P6.reshape(-1, 6 * len(act)))
        if nf:
            Phi, B = _field_basis(field, u)
            G = np.hstack([Phi, B])                                    # (n, F), x and y alike
            F = np.zeros((len(u), 2, 2 * nf))
            F[:, :, :nf] = W[:, :, 0:1] * G[:, None, :]                # the x field's columns
            F[:, :, nf:] = W[:, :, 1:2] * G[:, None, :]                # the y field's columns
            rows_f.append(F.reshape(-1, 2 * nf))
        rw.append(np.einsum("kij,kj->ki", W, np.asarray(residuals[i], float)[m]).reshape(-1))
        s2px.append(np.full(len(u), 1.0) if c is None
                    else np.trace(np.asarray(c, float)[m], axis1=1, axis2=2) / 2.0)
    J0 = np.hstack([np.vstack(rows_t), np.vstack(rows_p)])
    J = np.hstack([J0, np.vstack(rows_f)]) if nf else J0
    rw = np.concatenate(rw)
    n = len(rw)
    prior = np.zeros(J.shape[1])
    if nf:
        # the fit's ridge noise²/amplitude² (unweighted px) in whitened units: ÷ the mean σ²
        # per coordinate of the detections (the two agree when the covariances are constant)
        K = len(field.points)
        lam = float(field.params["noise2"]) / float(field.params["amplitude2"]) / float(np.mean(np.concatenate(s2px)))
        off = J0.shape[1]
        prior[off:off + K] = lam
        prior[off + nf:off + nf + K] = lam

    def traces(Jm, pr):
        A = Jm.T @ Jm
        N = A + np.diag(pr)
        d = np.diag(N)
        s = np.sqrt(np.where(d > 0, d, 1.0))                             # column scaling
        w, V = np.linalg.eigh(N / np.outer(s, s))
        keep = w > 1e-10 * w.max()
        Minv = (V[:, keep] / w[keep]) @ V[:, keep].T                    # (A + P)⁺, scaled
        MA = Minv @ (A / np.outer(s, s))
        return float(np.trace(MA)), float(np.sum(MA * MA.T))
    t1, t2 = traces(J, prior)
    p_eff = 2 * t1 - t2 + int(warp_params)
    b1, b2 = traces(J0, np.zeros(J0.shape[1]))
    red = n - p_eff
    ssq = float(rw @ rw)
    return {"sigma0": float(np.sqrt(ssq / red)) if red > 0 else float("nan"),
            "redundancy": float(red), "observations": int(n), "effective_params": float(p_eff),
            "field_effective_params": float(p_eff - (2 * b1 - b2) - int(warp_params)),
            "sigma_known": bool(known)}
