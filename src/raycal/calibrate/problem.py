"""Reprojection residuals of a camera model and per-view target poses (the calibration problem).

Global parameters: the model's parameter vector ``θ``. Local parameters per view: the pose
``[r | t]`` (rotation vector, translation; ``X_cam = R(r) X_obj + t``, derivatives with respect
to the rotation vector itself, :mod:`raycal.geometry.so3`). Residual of point k of view v:
``e = q_obs − π(R X + t; θ)``; ``∂e/∂θ = −J_θ``, ``∂e/∂r = −J_X ∂(R X)/∂r``, ``∂e/∂t = −J_X``.
Whitening: ``W = L⁻¹`` with ``cov_px = L Lᵀ`` (Cholesky), so ``W e`` has unit covariance.
"""
from __future__ import annotations

import numpy as np

from ..geometry import so3
from ..solver.problem import ResidualProblem


def wrap_rotvec(r):
    """Rotation vectors with angle in [0, π] (same rotation)."""
    r = np.array(r, dtype=np.float64)
    th = np.linalg.norm(r, axis=-1, keepdims=True)
    big = th[..., 0] > np.pi
    if np.any(big):
        t = th[big]
        tw = np.mod(t + np.pi, 2 * np.pi) - np.pi          # wrapped angle in [-π, π)
        r[big] = r[big] * (tw / t)
    return r


def _exp_and_left_jacobian(r):
    """``(so3.exp(r), so3.left_jacobian(r))`` from one angle, one set of coefficients and one
    ``[r]×²`` (the same formulas and operations, so the same bits)."""
    r = np.asarray(r, dtype=np.float64)
    a, b, c = so3._coeffs(np.linalg.norm(r, axis=-1))
    K = so3.skew(r)
    K2 = K @ K
    eye = np.eye(3)
    return (eye + a[..., None, None] * K + b[..., None, None] * K2,
            eye + b[..., None, None] * K + c[..., None, None] * K2)


def sqrt_info_from_cov(cov):
    """``(K, 2, 2)`` covariances → whitening ``W = L⁻¹`` (``cov = L Lᵀ``)."""
    if cov is None:
        return None
    Lc = np.linalg.cholesky(np.asarray(cov, dtype=np.float64))
    return np.linalg.inv(Lc)


class ReprojectionProblem(ResidualProblem):
    """``views``: list of ``(X_obj (K,3), pixels (K,2), cov (K,2,2) | None)``; ``model``: a
    template whose parameters are replaced by ``g`` at every evaluation."""

    n_local = 6
    dim = 2

    def __init__(self, model, views):
        self.model = model
        self.n_global = model.n_params
        self.views = [(np.asarray(X, float), np.asarray(q, float)) for X, q, _ in views]
        self.W = [sqrt_info_from_cov(c) for _, _, c in views]
        self.n_blocks = len(views)
        self._m = model.copy()

    def _with(self, g):
        m = self._m
        if not np.array_equal(m.params, g):
            m.params = np.array(g, dtype=np.float64)
            m._params_changed()
        return m

    def sqrt_info(self, b):
        return self.W[b]

    def normalize_local(self, L):
        L = L.copy()
        L[:, :3] = wrap_rotvec(L[:, :3])
        return L

    def _stack(self, blocks):
        key = tuple(blocks)
        if getattr(self, "_stack_key", None) != key:
            sizes = np.array([len(self.views[b][0]) for b in blocks], dtype=np.int64)
            self._stack_key = key
            self._stack_val = (np.concatenate([self.views[b][0] for b in blocks]),
                               np.concatenate([self.views[b][1] for b in blocks]), sizes,
                               np.repeat(np.arange(len(blocks)), sizes))
        return self._stack_val

    def evaluate_stacked(self, g, L, jac, blocks=None):
        """All ``blocks`` at once: ``(r (N, 2), Jg (N, 2, n), Jl (N, 2, 6), sizes)``.

        The rotation (and its left Jacobian) is computed once per view, not per point."""
        blocks = list(range(self.n_blocks)) if blocks is None else list(blocks)
        if not blocks:
            return np.zeros((0, 2)), np.zeros((0, 2, self.n_global)), np.zeros((0, 2, 6)), \
                np.zeros(0, np.int64)
        m = self._with(g)
        X, obs, sizes, rep = self._stack(blocks)
        Lb = np.asarray(L, dtype=np.float64)[blocks]
        # the compiled pass (pose chain + projection + Jacobians) where the model has one
        fused = getattr(m, "reproject_posed", None)
        out = fused(Lb, X, rep, obs, jacobians=jac) if fused is not None else None
        if out is not None:
            return (out + (sizes,)) if jac else (out, None, None, sizes)
        if jac:
            Rb, Jb = _exp_and_left_jacobian(Lb[:, :3])
        else:
            Rb = so3.exp(Lb[:, :3])
        Y = np.einsum("...ij,...j->...i", Rb[rep], X)
        if jac:
            JR = -so3.skew(Y) @ Jb[rep]
            Y = Y + Lb[rep, 3:]
            uv, JP, Jt = m.project(Y, jacobians=True)
            Jl = -np.concatenate([JP @ JR, JP], axis=2)
            return obs - uv, -Jt, Jl, sizes
        Y = Y + Lb[rep, 3:]
        return obs - m.project(Y), None, None, sizes

    def native_spec(self, blocks):
        """What the compiled LM run (:mod:`raycal.solver.lm_native`) needs to evaluate this
        problem on ``blocks``: the model's compiled kernel and the stacked points; ``None``
        where it cannot (a subclass with other residuals, point covariances, a model without
        a compiled reprojection kernel)."""
        if type(self).evaluate_stacked is not ReprojectionProblem.evaluate_stacked and \
                not hasattr(self, "native_warp"):
            return None
        if type(self).normalize_global is not ResidualProblem.normalize_global or \
                type(self).normalize_local is not ReprojectionProblem.normalize_local or \
                type(self).sqrt_info is not ReprojectionProblem.sqrt_info:
            return None
        if any(self.W[b] is not None for b in blocks) or not blocks:
            return None
        kern = getattr(self._m, "reprojection_kernel", None)
        kk = kern() if kern is not None else None
        if kk is None:
            return None
        X, q, sizes, _ = self._stack(list(blocks))
        out = {"kind": kk[0], "unrestricted": kk[1], "n_params": self._m.n_params,
               "field": np.array(self._m.field(), dtype=np.float64), "X": X, "q": q,
               "sizes": sizes}
        if hasattr(self, "native_warp"):
            out["Bw"], out["wcol"] = self.native_warp(list(blocks))
        return out

    def evaluate(self, g, L, jac, blocks=None):
        blocks = list(range(self.n_blocks)) if blocks is None else list(blocks)
        r, Jg, Jl, sizes = self.evaluate_stacked(g, L, jac, blocks)
        out = []
        s = 0
        for n in sizes:
            sl = slice(s, s + n)
            s += n
            out.append((r[sl], Jg[sl], Jl[sl]) if jac else (r[sl], None, None))
        return out


class FixedModelPoseProblem(ResidualProblem):
    """The pose of one view with fixed intrinsics: global parameters = the pose (6), no blocks
    of local parameters (the same engine, used for resection and held-out evaluation)."""

    n_local = 0
    dim = 2
    n_blocks = 1

    def __init__(self, model, X, q, cov=None):
        self.model = model
        self.n_global = 6
        self.X = np.asarray(X, float)
        self.q = np.asarray(q, float)
        self.W = sqrt_info_from_cov(cov)

    def sqrt_info(self, b):
        return self.W

    def normalize_global(self, g):
        g = g.copy()
        g[:3] = wrap_rotvec(g[:3])
        return g

    def native_spec(self, blocks):
        """The fixed model and the points for the compiled LM run (:mod:`raycal.solver.lm_native`:
        the pose as its global parameters), where the model has a compiled kernel and the
        points no covariances."""
        kern = getattr(self.model, "reprojection_kernel", None)
        kk = kern() if kern is not None and self.W is None else None
        if kk is None or list(blocks) != [0] or \
                type(self).evaluate is not FixedModelPoseProblem.evaluate or \
                type(self).sqrt_info is not FixedModelPoseProblem.sqrt_info or \
                type(self).normalize_global is not FixedModelPoseProblem.normalize_global:
            return None
        return {"kind": kk[0], "unrestricted": kk[1], "n_params": self.model.n_params,
                "model_params": np.asarray(self.model.params, dtype=np.float64),
                "field": np.array(self.model.field(), dtype=np.float64), "X": self.X, "q": self.q,
                "sizes": np.array([len(self.X)], np.int64)}

    def evaluate(self, g, L, jac, blocks=None):
        # the rotation (and its left Jacobian) once, repeated per point: the same values as
        # so3.transform on the broadcast rotation vector, without K evaluations of exp
        K = len(self.X)
        # the compiled pass where the model has one (the pose Jacobian is this problem's global)
        fused = getattr(self.model, "reproject_posed", None)
        out = fused(np.asarray(g, dtype=np.float64)[None], self.X, np.zeros(K, np.int64), self.q,
                    jacobians=jac) if fused is not None else None
        if out is not None:
            return [(out[0], out[2], np.zeros((K, 2, 0)))] if jac else [(out, None, None)]
        r_, t_ = g[None, :3], g[3:]
        if jac:
            R1, J1 = _exp_and_left_jacobian(r_)
        else:
            R1 = so3.exp(r_)
        Y = np.einsum("...ij,...j->...i", np.repeat(R1, K, 0), self.X)
        if jac:
            JR = -so3.skew(Y) @ np.repeat(J1, K, 0)
            uv, JP, _ = self.model.project(Y + t_, jacobians=True)
            return [(self.q - uv, -np.concatenate([JP @ JR, JP], axis=2), np.zeros((K, 2, 0)))]
        return [(self.q - self.model.project(Y + t_), None, None)]
