"""The compiled Levenberg–Marquardt run (``raycal.core._lm``, ``cpp/include/raycal/
lm_reprojection.hpp``): :func:`~raycal.solver.lm.levenberg_marquardt`'s loop without a return to
Python per iteration, for problems that describe themselves to the kernel (``native_spec``:
the calibration, board-warp, initial ray-fit and fixed-intrinsics pose problems with a model
that has a compiled reprojection kernel and no point covariances) and the linear and Huber
losses. The same arithmetic as the Python loop, so the same iterate (``tests/test_native_lm.py``);
``RAYCAL_NATIVE=0`` or an unbuilt module leaves the Python loop (the reference) in charge.
"""
from __future__ import annotations

import os

import numpy as np

try:  # pragma: no cover - depends on the build
    from ..core import _lm
except ImportError:  # pragma: no cover
    _lm = None
if os.environ.get("RAYCAL_NATIVE", "1") == "0":
    _lm = None

_LOSSES = {"linear": 0, "huber": 1}


def run(problem, g, L, *, free, lo, hi, active, masks, loss, loss_scale, sigma, max_iter, tol,
        lam, step=None):
    """``(g, L, iterations, converged, lam, fallback, pieces)`` of the compiled run, or
    ``None`` where it does not apply (the caller runs the Python loop). ``step(A, bg, Bb, Db,
    lb, lam) → (dg, dl, pred) | None``: the step where a damped system fails to factorise
    (the Python loop's fallbacks; the run goes on in compiled code). Without it, ``fallback``:
    a damped system failed to factorise at iteration ``iterations``; the caller continues from
    there in Python. ``pieces``: the state at the final point, for :func:`as_state`."""
    if _lm is None or loss not in _LOSSES or problem.n_local not in (0, 6):
        return None
    spec_f = getattr(problem, "native_spec", None)
    if spec_f is None:
        return None
    blocks = [b for b in range(problem.n_blocks) if active[b]]
    spec = spec_f(blocks)
    if spec is None:
        return None
    X, q, sizes = spec["X"], spec["q"], spec["sizes"]
    mask = (np.concatenate([np.asarray(masks[b], bool) for b in blocks]) if blocks
            else np.zeros(0, bool))
    if len(mask) != len(X):
        return None
    starts = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
    g2, L2, it, conv, lam, status, state = _lm.run(
        int(spec["kind"]), int(spec["n_params"]), np.ascontiguousarray(spec["field"], np.float64),
        bool(spec["unrestricted"]), np.ascontiguousarray(g, np.float64),
        np.ascontiguousarray(lo, np.float64), np.ascontiguousarray(hi, np.float64),
        np.flatnonzero(free).astype(np.int64), np.ascontiguousarray(L, np.float64),
        np.ascontiguousarray(X, np.float64), np.ascontiguousarray(q, np.float64),
        mask.astype(np.uint8), np.asarray(blocks, np.int64), starts,
        np.asarray(active, bool).astype(np.uint8), _LOSSES[loss], float(loss_scale),
        float(sigma), int(max_iter), float(tol), float(lam), 1, int(problem.n_global),
        np.ascontiguousarray(spec.get("Bw", np.zeros((0, 0))), np.float64),
        np.ascontiguousarray(spec.get("wcol", np.zeros(0, np.int64)), np.int64),
        np.ascontiguousarray(spec.get("model_params", np.zeros(0)), np.float64), step)
    return g2, L2, int(it), bool(conv), float(lam), status == 1, (blocks, sizes, state)


def as_state(problem, pieces, raw_cls, state_cls):
    """The solver's state objects (``lm._Raw``, ``lm._State``) at the compiled run's final
    point, from the arrays the run returns (what ``lm._evaluate`` would compute there)."""
    blocks, sizes, s = pieces
    raw = _raw(pieces, raw_cls)
    st = state_cls()
    st.raw = raw
    B = problem.n_blocks
    st.r = [None] * B
    st.wn = [None] * B
    ends = np.cumsum(raw.sizes)
    for b, s0, s1 in zip(raw.blocks, (ends - raw.sizes).tolist(), ends.tolist()):
        st.r[b] = raw.r[s0:s1]
        st.wn[b] = raw.wn[s0:s1]
    st.cost = float(s["cost"])
    st.n = int(s["n"])
    st.A, st.bg, st.Bb, st.Db, st.lb = s["A"], s["bg"], s["Bb"], s["Db"], s["lb"]
    st.pb = np.asarray(blocks, np.int64)[s["pb"].astype(np.int64)]
    return st


def raw_at(problem, g, L, blocks, raw_cls):
    """``lm._Raw`` of ``blocks`` at ``(g, L)`` from the compiled evaluation (a run of no
    iteration), or ``None`` where the compiled run does not apply."""
    if _lm is None or not blocks:
        return None
    active = np.zeros(problem.n_blocks, bool)
    active[list(blocks)] = True
    if sorted(blocks) != list(blocks) or len(set(blocks)) != len(blocks):
        return None
    masks = [np.ones(0, bool)] * problem.n_blocks
    spec_f = getattr(problem, "native_spec", None)
    spec = spec_f(list(blocks)) if spec_f is not None else None
    if spec is None:
        return None
    for b, k in zip(blocks, spec["sizes"]):
        masks[b] = np.ones(int(k), bool)
    lo = np.full(problem.n_global, -np.inf)
    out = run(problem, g, np.asarray(L, np.float64).reshape(problem.n_blocks, problem.n_local),
              free=np.ones(problem.n_global, bool), lo=lo, hi=-lo, active=active, masks=masks,
              loss="linear", loss_scale=1.0, sigma=1.0, max_iter=0, tol=0.0, lam=1e-3)
    if out is None:
        return None
    return _raw(out[6], raw_cls)


def _raw(pieces, raw_cls):
    blocks, sizes, s = pieces
    raw = raw_cls.__new__(raw_cls)
    raw.blocks = list(blocks)
    raw.r, raw.Jg, raw.Jl, raw.sizes = s["r"], s["Jg"], s["Jl"], np.asarray(sizes, np.int64)
    raw.W = None
    raw.rw = raw.r
    raw.wn = s["wn"]
    return raw
