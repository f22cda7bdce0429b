"""Honesty of a calibrated model's ray covariance against the true rays (issue 12).

The error of a calibrated ray is its true ray in the reduced 4-D line coordinates about it
(:func:`raycal.geometry.uncertain_lines.reduced`), its covariance the 4×4 reduced block
(:func:`~raycal.geometry.uncertain_lines.reduced_cov`). That block is not always of rank 4: a
central model's rays all pass through the origin, so a ray varies only in its direction (2-D)
and the block has rank 2. The squared Mahalanobis distance is therefore taken on the subspace
the covariance determines (a pseudo-inverse there), and its expectation under an honest
covariance is the block's rank, not 4. An error component in the null space (a direction the
covariance claims to know exactly) is not counted but reported (``outside``), so a claimed
certainty that the truth contradicts cannot hide.

Gauges: the calibration fixes its frame (the reference view's rotation); the truth must be put
in that frame (``R``, ``t``). ``gauge="free"`` in addition removes the frame rotation from the
errors by an S-transformation: with the gauge generators ``G`` (reduced coordinates of an
infinitesimal rotation of every ray, and of a translation for a non-central model) the errors
and their joint covariance are projected with ``I − G G⁺``; each ray's block keeps its
expectation (its rank). This needs the model's parameter Jacobian (a surface model).
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

from ..geometry import plucker, uncertain_lines
from ..geometry.so3 import skew

#: an eigenvalue of a covariance block below this fraction of its largest is in the null space
RANK_RTOL = 1e-9


def pinv_mahalanobis2(e, C, rtol: float = RANK_RTOL):
    """Squared Mahalanobis distances ``eᵀ C⁺ e`` (``e (n, k)``, ``C (n, k, k)``) on each
    block's determined subspace (eigenvalues above ``rtol`` × the largest). Returns
    ``(d2, rank, outside)``: ``rank`` the subspace's dimension (``E[d2]`` when ``C`` is the
    covariance of ``e``), ``outside`` the share ``|e_⊥|² / |e|²`` of the error in the null
    space."""
    e = np.asarray(e, float)
    C = np.asarray(C, float)
    w, V = np.linalg.eigh(0.5 * (C + np.swapaxes(C, -1, -2)))
    keep = w > rtol * np.maximum(w[..., -1:], 0.0)
    y2 = np.einsum("nki,nk->ni", V, e) ** 2
    d2 = np.sum(np.where(keep, y2 / np.where(keep, w, 1.0), 0.0), -1)
    tot = np.sum(y2, -1)
    outside = np.sum(np.where(keep, 0.0, y2), -1) / np.where(tot > 0, tot, 1.0)
    return d2, keep.sum(-1), outside


def _reduction(L):
    """``G (n, 4, 6)``: reduced coordinates of a perturbation of the (unnormalised) line ``L``
    (the map :func:`uncertain_lines.reduced_cov` applies)."""
    n = np.linalg.norm(L, axis=-1)[..., None, None]
    Ls = L / n[..., 0]
    Js = (np.eye(6) - Ls[..., :, None] * Ls[..., None, :]) / n
    return np.swapaxes(plucker.tangent_basis(Ls), -1, -2) @ Js


def move_lines(L, R, t):
    """Lines ``L (n, 6)`` moved by ``X' = R X + t``."""
    d, m = L[:, :3] @ R.T, L[:, 3:] @ R.T
    return np.concatenate([d, m + np.cross(t, d)], -1)


def ray_mahalanobis(truth, model, pixels, R=None, t=None, gauge: str = "reference",
                    central: bool | None = None, rtol: float = RANK_RTOL) -> dict:
    """Squared Mahalanobis distances of ``truth``'s rays (moved into the calibration's frame by
    ``X' = R X + t``) from ``model``'s at ``pixels``, with ``model.covariance`` (see the module
    docstring). ``central``: the model's rays all pass through the origin (default: the model's
    ``metadata["central"]``, else its ``is_central``), which removes the translation from the
    gauge. Returns ``{"d2", "rank", "outside", "pixels", "mean_d2", "expected", "ratio"}``
    (``expected`` = mean rank; pixels without a finite ray or covariance are left out and
    counted in ``"dropped"``). A model with the parameter Jacobian of its lines (a surface)
    is propagated sparsely (a ray depends on 16 control points); others by
    ``backproject_cov``."""
    q = np.asarray(pixels, float).reshape(-1, 2)
    R = np.eye(3) if R is None else np.asarray(R, float)
    t = np.zeros(3) if t is None else np.asarray(t, float)
    jac = None
    if model.covariance is not None and getattr(model, "data_cov", None) is None:
        try:
            jac = model.backproject(q, jacobians=True)
        except (TypeError, NotImplementedError):
            jac = None
        if not (isinstance(jac, tuple) and len(jac) == 3
                and np.shape(jac[2])[-1] == len(model.covariance)):
            jac = None
    if gauge == "free" and jac is None:
        raise ValueError("gauge='free' needs the model's parameter Jacobian of its lines and "
                         "its parameter covariance")
    if jac is not None:
        L, _, Jt = jac
        C = np.zeros((len(q), 6, 6))
        C[~np.all(np.isfinite(Jt), (1, 2))] = np.nan
    else:
        jac = None
        L, C = model.backproject_cov(q)
    Lt = move_lines(truth.backproject(q), R, t)
    ok = (np.all(np.isfinite(L), 1) & np.all(np.isfinite(C), (1, 2))
          & np.all(np.isfinite(Lt), 1))
    q, L, Lt = q[ok], L[ok], Lt[ok]
    e = uncertain_lines.reduced(Lt, L)
    n = len(q)
    if jac is None:
        Cr = uncertain_lines.reduced_cov(L, C[ok])
    else:
        # the joint covariance of the reduced lines, A Σ Aᵀ with the sparse A (a ray depends
        # on its 4×4 control points only)
        G = _reduction(L)
        A = sparse.csr_matrix(np.einsum("nij,njp->nip", G, Jt[ok]).reshape(n * 4, -1))
        Cj = A @ (A @ model.covariance).T
        Cj = 0.5 * (Cj + Cj.T)
        Cr = Cj.reshape(n, 4, n, 4)[np.arange(n), :, np.arange(n), :]
    if gauge == "free":
        if central is None:
            central = bool(getattr(model, "metadata", {}).get(
                "central", getattr(model, "is_central", False)))
        d, m = L[:, :3], L[:, 3:]
        gen = [np.concatenate([-skew(d), -skew(m)], 1)]             # rotation: δL = ω × L
        if not central:
            gen.append(np.concatenate([np.zeros_like(skew(d)), -skew(d)], 1))  # δm = τ × d
        Gg = (G @ np.concatenate(gen, 2)).reshape(n * 4, -1)
        IP = np.eye(n * 4) - Gg @ np.linalg.pinv(Gg)
        e = (IP @ e.ravel()).reshape(-1, 4)
        Cf = IP @ Cj @ IP.T
        Cr = Cf.reshape(n, 4, n, 4)[np.arange(n), :, np.arange(n), :]
    elif gauge != "reference":
        raise ValueError(f"gauge must be 'reference' or 'free', got {gauge!r}")
    d2, rank, outside = pinv_mahalanobis2(e, Cr, rtol)
    return {"d2": d2, "rank": rank, "outside": outside, "pixels": q,
            "dropped": int((~ok).sum()), "mean_d2": float(d2.mean()),
            "expected": float(rank.mean()), "ratio": float(d2.sum() / rank.sum())}


__all__ = ["pinv_mahalanobis2", "ray_mahalanobis", "move_lines", "RANK_RTOL"]
