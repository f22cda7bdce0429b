"""The residual-problem interface the solver works on.

A problem has *global* parameters ``g`` (``n_global``; e.g. intrinsics, surface control points,
a test-stand pose) shared by all residuals and ``n_blocks`` blocks of *local* parameters
``L[b]`` (``n_local`` each; e.g. one board pose per view, 6 = rotation vector | translation).
Every residual group (one observed point) belongs to exactly one block and depends on ``g`` and
that block's ``L[b]`` only, so the normal matrix is an arrow matrix and the solver eliminates the
local blocks with the Schur complement.

:meth:`ResidualProblem.evaluate` returns, per block, residuals ``r (K, d)`` (observed − predicted
is the convention of the calibration problems; any sign works as long as the Jacobians are of
``r``) and, with ``jac``, ``Jg (K, d, n_global)`` and ``Jl (K, d, n_local)``. Invalid groups
(NaN residuals, e.g. a point the model cannot project) are excluded from the cost by the solver.
``sqrt_info`` gives per-group whitening matrices ``W (K, d, d)`` with ``Wᵀ W = Σ⁻¹`` (or ``None``:
identity, unknown common σ).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class ResidualProblem:
    n_global: int = 0
    n_local: int = 0
    n_blocks: int = 0
    dim: int = 2            # residual group dimension

    def evaluate(self, g: np.ndarray, L: np.ndarray, jac: bool, blocks=None):
        """List over ``blocks`` (default all) of ``(r, Jg, Jl)``; ``Jg``/``Jl`` ``None`` without ``jac``."""
        raise NotImplementedError

    def sqrt_info(self, b: int):
        """``(K, d, d)`` whitening of block ``b`` or ``None``."""
        return None

    def normalize_local(self, L: np.ndarray) -> np.ndarray:
        """Hook to re-normalise local parameters after a step (e.g. wrap rotation vectors)."""
        return L

    def normalize_global(self, g: np.ndarray) -> np.ndarray:
        return g


@dataclass
class Solution:
    g: np.ndarray                       # global parameters
    L: np.ndarray                       # (B, n_local) local parameters (NaN rows for inactive blocks)
    converged: bool
    iterations: int
    cost: float                         # final (robust) cost
    residuals: list                     # per block (K, d) raw residuals (None for inactive blocks)
    whitened_norm: list                 # per block (K,) |W r|
    inliers: list                       # per block (K,) bool
    active: np.ndarray                  # (B,) bool: blocks kept
    sigma0: float                       # a-posteriori σ of unit weight (1 ⇔ covariances right)
    sigma_known: bool
    n_obs: int                          # number of scalar residuals used (inliers × d)
    n_free: int                         # number of free parameters
    cov_global: np.ndarray | None       # (n_global, n_global), zeros on fixed parameters
    cov_local: np.ndarray | None        # (B, n_local, n_local)
    message: str = ""
    history: list = field(default_factory=list)
    undetermined: list = field(default_factory=list)   # global indices the data cannot determine (σ = inf)
