"""Access to the compiled central-model kernels (``raycal.core._models``, built from
``cpp/include/raycal/central_models.hpp``).

The Brown family, Kannala–Brandt and Mei models use them for projection and back projection
when the module is importable, and the untilted Brown family and Kannala–Brandt also for
projection with Jacobians (the calibration's inner loop; ``cpp/include/raycal/
central_jacobians.hpp``); the NumPy code in those model files stays the reference implementation
(the tests assert both agree to round-off, NaN pattern included, and the compiled Jacobians match
finite differences) and is used for the other Jacobians, when the module is not built, when
``RAYCAL_NATIVE=0`` is set in the environment, or inside :func:`python_only`. The kernels get the model's field disc
(:meth:`~raycal.models.base.CameraModel.field`) and give NaN outside it, as the NumPy code does.
"""
from __future__ import annotations

import contextlib
import os

import numpy as np

try:  # pragma: no cover - depends on the build
    from ..core import _models as _core
except ImportError:  # pragma: no cover
    _core = None

_enabled = os.environ.get("RAYCAL_NATIVE", "1") != "0"
#: worker threads of the compiled kernels: 0 = automatic (all cores for batches of at least
#: 65536 points, one thread below), n = at most n
threads = int(os.environ.get("RAYCAL_THREADS", "0"))


def get():
    """The compiled module, or ``None`` (not built, or disabled)."""
    return _core if _enabled else None


def available() -> bool:
    return _core is not None


@contextlib.contextmanager
def python_only():
    """Run the enclosed code with the NumPy reference implementation."""
    global _enabled
    old = _enabled
    _enabled = False
    try:
        yield
    finally:
        _enabled = old


def field(model) -> np.ndarray:
    """The model's field disc ``(centre x, centre y, radius)`` as the kernels take it."""
    return np.array(model.field(), dtype=np.float64)


def as_rows(a, k: int) -> tuple[np.ndarray, tuple[int, ...]]:
    """``(..., k)`` array → contiguous float64 ``(N, k)`` and the leading shape."""
    a = np.asarray(a, dtype=np.float64)
    if a.shape[-1] != k:
        what = "points" if k == 3 else "pixels"
        raise ValueError(f"{what} must have shape (..., {k}), got {a.shape}")
    return np.ascontiguousarray(a.reshape(-1, k)), a.shape[:-1]


class NativeCentral:
    """Mixin for a :class:`~raycal.models.base.CentralModel` with compiled kernels: projection and
    back projection without Jacobians go to ``_native_project(nat, P)`` /
    ``_native_backproject(nat, q)`` (``(N, 3)``/``(N, 2)`` contiguous rows → ``(N, 2)``/``(N, 6)``);
    with Jacobians to ``_native_project_jac(nat, P)`` where the class defines it and it does not
    return ``None`` (→ ``(uv, J_P, J_theta)``); everything else falls through to the NumPy
    reference of the model class."""

    def project(self, points, jacobians: bool = False):
        nat = get()
        # the compiled kernels apply the valid domain; an unrestricted copy (estimation,
        # CameraModel.unrestricted) takes the kernels' unrestricted mode where the class has one
        # (``_native_unrestricted``), else the NumPy formula
        dom = self.domain_enforced or self._native_unrestricted()
        if jacobians and dom and nat is not None and hasattr(self, "_native_project_jac"):
            P, shape = as_rows(points, 3)
            out = self._native_project_jac(nat, P)
            if out is not None:
                uv, JP, Jt = out
                return (uv.reshape(shape + (2,)), JP.reshape(shape + (2, 3)),
                        Jt.reshape(shape + (2, self.n_params)))
        if jacobians or nat is None or not dom:
            return super().project(points, jacobians)
        P, shape = as_rows(points, 3)
        return self._native_project(nat, P).reshape(shape + (2,))

    def _native_unrestricted(self) -> bool:
        """Whether the compiled kernels evaluate this (unrestricted) copy's formula too."""
        return False

    def _native_reproject_kind(self):
        """``(kind, coef)`` of the fused reprojection kernel (``_models.reproject``), or
        ``None`` where the class has none."""
        return None

    def reprojection_kernel(self):
        """``(kind, unrestricted)`` of the compiled reprojection kernel that evaluates this
        model (the same one :meth:`reproject_posed` calls; the compiled LM run of
        :mod:`raycal.solver.lm_native` takes it), or ``None``."""
        nat = get()
        spec = self._native_reproject_kind() if nat is not None else None
        if spec is None or not hasattr(nat, "reproject"):
            return None
        return int(spec[0]), not self.domain_enforced

    def reproject_posed(self, L, X, rep, q, jacobians=False, warp=None):
        """Residuals ``q − π(R(r_b) X' + t_b)`` of object points ``X (N, 3)`` in the poses
        ``L (B, 6)`` (``rep (N,)``: each point's pose row), ``X' = X + B w`` with
        ``warp = (B (N, 3, k), col (N,) (−1: none), w, n_global)``; with ``jacobians``
        ``(r, J_global (N, 2, n_global), J_pose (N, 2, 6))`` — derivatives of the residual,
        global = model parameters then warp parameters. One compiled pass (the calibration
        problem's evaluation, ``cpp/include/raycal/reprojection.hpp``); ``None`` where the
        kernels do not cover this model (the caller evaluates it in NumPy)."""
        nat = get()
        spec = self._native_reproject_kind() if nat is not None else None
        if spec is None or not hasattr(nat, "reproject"):
            return None
        kind, coef = spec
        if warp is None:
            Bw, col, w, ng = np.zeros((0, 0)), np.zeros(0, np.int64), np.zeros(0), self.n_params
        else:
            Bw, col, w, ng = warp
            Bw = np.ascontiguousarray(Bw, dtype=np.float64)
            col = np.ascontiguousarray(col, dtype=np.int64)
            w = np.ascontiguousarray(w, dtype=np.float64)
        out = nat.reproject(kind, coef, self.n_params, field(self), not self.domain_enforced,
                            np.ascontiguousarray(L, dtype=np.float64),
                            np.ascontiguousarray(X, dtype=np.float64),
                            np.ascontiguousarray(rep, dtype=np.int64),
                            np.ascontiguousarray(q, dtype=np.float64), Bw, col, w, int(ng),
                            bool(jacobians))
        return out if jacobians else out[0]

    def backproject(self, pixels, jacobians: bool = False):
        nat = get()
        if jacobians or nat is None:
            return super().backproject(pixels, jacobians)
        q, shape = as_rows(pixels, 2)
        return self._native_backproject(nat, q).reshape(shape + (6,))

    def unproject(self, pixels):
        if get() is None:
            return super().unproject(pixels)
        return self.backproject(pixels)[..., :3]
