"""The surface as a correction of its parametric start: a prior toward the start whose strength
is estimated from the data (empirical Bayes, issue 12).

Prior: every control point's deviation from the start, ``δ = P − P_start``, is Gaussian,
``δ ~ N(0, τ² I)`` per coordinate group (the directions; for a non-central surface also the
moments). ``τ`` — the size of the start model's error — is what the data can tell: the adjusted
surface without the prior gives ``δ̂`` with covariance ``C`` (the adjustment's control-point
covariance, poses eliminated), and under the prior ``δ̂ ~ N(0, C + τ² I)``; ``τ²`` maximises this
marginal likelihood (type-II maximum likelihood, the evidence). The adjustment is then repeated
with the prior, weight ``s²/τ²`` in the adjustment's cost units (``s²`` its noise variance).

Effect: in the eigen-directions of ``C`` that the data determine (variance ≪ τ²) the data
dominate; in those they cannot (few views, a region seen by one or two boards, a direction the
poses absorb) the surface stays at the start. So with few views the surface degenerates to its
start and with many the data decide — a weight from the coverage and redundancy of the data,
with no tuned constant. The directions the parameterisation fixes (each control point's norm)
and the control points the hard prior of :mod:`.ba` holds (no data in their support) are left
out of the estimate: there ``δ̂`` is 0 by construction, not by agreement with the start.

The covariance reported is neither the posterior's (given the start, it would omit the start's
own scatter and, where the prior holds the surface at the start, claim a certainty nothing
measured) nor the data's alone (the unregularised adjustment's: far too large where the
estimate sits at a start that ~10 parameters determine): for the central surface it is the
frequentist covariance of the shrunk estimate, the start's scatter included
(:func:`.ba.start_aware_covariance`, the span from :mod:`.start_span`).
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar


def _tangent_basis(d):
    """(m, 3, 2) orthonormal bases of the planes orthogonal to the directions ``d (m, 3)``."""
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    a = np.where(np.abs(d[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    e1 = np.cross(d, a)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(d, e1)
    return np.stack([e1, e2], 2)


def tangent_covariance(C3, B):
    """``Bdᵀ C3 Bd`` for the block-diagonal ``Bd = diag(B_1 … B_m)`` (``C3 (3m, 3m)``,
    ``B (m, 3, 2)``) without forming ``Bd``: block ``(k, l)`` is ``B_kᵀ C_kl B_l`` (a dense
    product with ``Bd`` costs ``(3m)²·2m`` operations, this ``(3m)²·2``)."""
    m = len(B)
    T = np.einsum("kia,kilj->kalj", B, C3.reshape(m, 3, m, 3), optimize=True)
    return np.einsum("kalj,ljb->kalb", T, B, optimize=True).reshape(2 * m, 2 * m)


def evidence_tau2(delta, C):
    """``τ²`` maximising ``log N(δ; 0, C + τ² I)`` (``δ (n,)``, ``C (n, n)``). Returns
    ``(tau2, info)``; ``tau2 = inf`` when no finite τ is preferred (the data determine every
    direction), ``0`` when the data ask for no deviation from the start at all."""
    c, U = np.linalg.eigh(0.5 * (C + C.T))
    c = np.maximum(c, 0.0)
    z2 = (U.T @ delta) ** 2

    def nll(log_t2):
        v = c + np.exp(log_t2)
        return 0.5 * float(np.sum(z2 / v + np.log(v)))

    # the search range spans the data variances and the squared deviations (and beyond)
    pos = np.concatenate([c[c > 0], z2[z2 > 0]])
    if pos.size == 0:
        return 0.0, {"tau": 0.0, "dims": int(len(delta)), "data_dims": 0.0, "min_var": 0.0}
    lo, hi = np.log(pos.min()) - 10.0, np.log(pos.max()) + 10.0
    r = minimize_scalar(nll, bounds=(lo, hi), method="bounded",
                        options={"xatol": 1e-4})
    t2 = float(np.exp(r.x))
    if r.x <= lo + 1e-3 or t2 < 1e-2 * c[c > 0].min(initial=np.inf):
        # a deviation scale ten times below the best-determined direction's σ: none
        t2 = 0.0
    elif r.x >= hi - 1e-3:
        t2 = float("inf")
    info = {"tau": float(np.sqrt(t2)), "dims": int(len(delta)),
            # the share of each eigen-direction the data decide: τ² / (c + τ²)
            "data_dims": float(np.sum(t2 / (c + t2))) if 0 < t2 < np.inf else
            float(len(delta) if t2 else 0.0),
            "min_var": float(c[c > 0].min()) if np.any(c > 0) else 0.0}
    return t2, info


def prior_weights(prob, out, target, s2, groups=("directions",)):
    """Per-coordinate prior weights ``(nv·nu·6,)`` (cost units) of the correction toward
    ``target (nv, nu, 6)`` from the unregularised adjustment ``out`` of ``prob`` (see the module
    docstring), and a report per group. ``groups``: "directions" and/or "moments". BLAS on
    :data:`.ba.ADJUST_BLAS_THREADS` threads, as the adjustment (its one eigen-decomposition of
    ≈ 1400 columns: 0.7 s CPU on one thread, 7 s CPU and 58 s wall on two busy cores)."""
    from threadpoolctl import threadpool_limits
    from .ba import ADJUST_BLAS_THREADS
    with threadpool_limits(limits=ADJUST_BLAS_THREADS, user_api="blas"):
        return _prior_weights(prob, out, target, s2, groups)


def _prior_weights(prob, out, target, s2, groups):
    nc = prob.nv * prob.nu
    w = np.zeros(nc * 6)
    rep = {}
    if out.ctrl_cov is None:
        return w, {"note": "no covariance: no prior"}
    P = out.ctrl.reshape(nc, 6)
    T0 = np.asarray(target, float).reshape(nc, 6)
    held = prob.regularised.ravel()
    pts = np.flatnonzero(~held)
    if len(pts) == 0:
        return w, {"note": "every control point held by the prior of unsupported points"}
    for g in groups:
        off = 0 if g == "directions" else 3
        flat = (pts[:, None] * 6 + off + np.arange(3)).ravel()
        if np.any(prob.col_of_flat[flat] < 0):
            continue
        # the plane orthogonal to each direction: the norm constraint fixes the directions'
        # component along themselves, the Plücker constraint d·m = 0 the moments'
        B = _tangent_basis(P[pts, :3])                       # (m, 3, 2)
        dl = np.einsum("mij,mi->mj", B, P[pts, off:off + 3] - T0[pts, off:off + 3]).ravel()
        C = tangent_covariance(out.ctrl_cov[np.ix_(flat, flat)], B)
        t2, info = evidence_tau2(dl, C)
        rep[g] = info
        if np.isfinite(t2):
            # τ = 0 (no deviation asked for): held ten times (in σ) tighter than the data
            # determine their best direction, i.e. at the start
            t2h = t2 if t2 > 0 else 1e-2 * info["min_var"]
            w[flat] = s2 / max(t2h, 1e-300)
            info["weight"] = float(s2 / max(t2h, 1e-300))
        else:
            info["weight"] = 0.0
    return w, rep


__all__ = ["evidence_tau2", "prior_weights", "tangent_covariance"]
