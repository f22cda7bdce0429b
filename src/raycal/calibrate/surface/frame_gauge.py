"""The central surface's covariance in the frame it is reported in (issue 12).

The adjustment fixes its gauge by the reference view's rotation (:mod:`.ba`), but the surface
is then turned by the rotation that best maps its rays onto the start model's at the observed
pixels (Kabsch, ``_align_frame`` of :mod:`raycal.calibrate.surface`): the frame of the model
file is the start's, which is what ``raycal compare truth model`` (no alignment) measures. That
frame does not carry the reference board's orientation error (at 114 fisheye views several
times the rays' own error); it carries the start's. Linearised, with ``P`` the Kabsch
rotation of a control perturbation (``ω = P δθ``, ``P G = I`` for the rotation generators
``G``) and the start ``δ_s = F β = F_k β_k + G β_ω`` (:mod:`.start_span`), the reported
estimate's error in the start's frame is

    ``θ_c = (I − G P) θ̂ + G P F_k β_k``

(the surface's own rotation replaced by the rotation its start's intrinsic error implies; the
start's rotation coordinate ``β_ω`` cancels), so with ``Cov(θ̂) = Σ``,
``Cov(θ̂, β) = F Σ_β`` and ``Cov(β) = Σ_β`` (:func:`.ba.start_aware_covariance`)

    ``Cov(θ_c) = T Σ Tᵀ + T Y Gᵀ + G Yᵀ Tᵀ + G Z Gᵀ``,  ``T = I − G P``,
    ``Y = F_k Σ_β,kk (P F_k)ᵀ``, ``Z = (P F_k) Σ_β,kk (P F_k)ᵀ``.
"""
from __future__ import annotations

import numpy as np

from ...geometry.so3 import skew

#: pixels per chunk of the dense parameter Jacobian (6 × n_params each)
CHUNK = 256


def rotation_generators(ctrl):
    """``G (n, 3)``: the control coordinates' change under an infinitesimal rotation ``ω`` of
    the frame (``δd = ω × d``, ``δm = ω × m`` for every control point; ``ctrl (…, 6)``)."""
    c = np.asarray(ctrl, float).reshape(-1, 6)
    G = np.zeros((len(c), 6, 3))
    G[:, :3] = -skew(c[:, :3])
    G[:, 3:] = -skew(c[:, 3:])
    return G.reshape(-1, 3)


def kabsch_operator(surf, pixels):
    """``P (3, n_params)``: the linearised Kabsch rotation (over the unit ray directions at
    ``pixels``, equal weights) that a perturbation of ``surf``'s control coordinates induces,
    ``ω = P δθ``; pixels without a finite ray are left out."""
    q = np.asarray(pixels, float).reshape(-1, 2)
    N = np.zeros((3, 3))
    Bt = np.zeros((3, surf.n_params))
    for o in range(0, len(q), CHUNK):
        L, _, Jt = surf.backproject(q[o:o + CHUNK], jacobians=True)
        ok = np.all(np.isfinite(L), 1) & np.all(np.isfinite(Jt), (1, 2))
        L, Jt = L[ok], Jt[ok]
        n = np.linalg.norm(L[:, :3], axis=1)
        d = L[:, :3] / n[:, None]
        N += len(d) * np.eye(3) - d.T @ d
        # δd = ω × d = −[d]× ω, so Bᵀ δL_d / |L_d| = [d]× δL_d / |L_d| (tangent part only)
        Bt += np.einsum("nij,njp->ip", skew(d), Jt[:, :3, :] / n[:, None, None])
    return np.linalg.solve(N, Bt)


def aligned_covariance(S, P, G, Fk, Skk):
    """``Cov(θ_c)`` of the module docstring from ``S = Cov(θ̂)``, the Kabsch operator ``P
    (3, n)``, the rotation generators ``G (n, 3)`` (``P G = I``), the start's intrinsic span
    ``F_k (n, k)`` and its covariance ``Σ_β,kk (k, k)`` (the cross-covariance ``Cov(θ̂, β_k)``
    is ``F_k Σ_β,kk`` plus a component along ``G``, which ``T`` removes)."""
    S = np.asarray(S, float)
    PF = P @ Fk                                        # (3, k): the start's intrinsic rotation
    Y = Fk @ (Skk @ PF.T)                              # (n, 3)
    TY = Y - G @ (P @ Y)
    Z = PF @ Skk @ PF.T
    X = S @ P.T                                        # Σ Pᵀ
    D = X - TY
    # S − G Dᵀ − D Gᵀ + G (P X + Z) Gᵀ = S + U K Uᵀ with U = [G D]: one n × n temporary
    U = np.concatenate([G, D], 1)
    K = np.block([[P @ X + Z, -np.eye(3)], [-np.eye(3), np.zeros((3, 3))]])
    C = S + (U @ K) @ U.T
    C += C.T
    C *= 0.5
    return C


def start_aligned_covariance(surf, pixels, ctrl_cov, span, start_cov, n_rot=3):
    """The control covariance (over every control coordinate, as ``ctrl_cov``) of the central
    surface ``surf`` (the adjustment's estimate, in its reference-view gauge) once aligned to its
    start by the Kabsch rotation over ``pixels`` (see the module docstring). ``span
    (n_params, k)``: the start's span (:attr:`.ba.BAResult.start_span`), its last ``n_rot``
    columns the frame rotation; ``start_cov (k, k)``: ``Σ_β`` in the units of ``ctrl_cov``."""
    k = span.shape[1] - n_rot
    return aligned_covariance(ctrl_cov, kabsch_operator(surf, pixels),
                              rotation_generators(surf.ctrl), np.asarray(span, float)[:, :k],
                              np.asarray(start_cov, float)[:k, :k])


__all__ = ["rotation_generators", "kabsch_operator", "aligned_covariance",
           "start_aligned_covariance"]
