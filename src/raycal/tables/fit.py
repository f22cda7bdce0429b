"""Fitting separable tables (:mod:`.separable`) to a field: the rank-n fit of node values
(``chebyshev`` or ``svd``, 001 Eq 4.16–4.17), the D2U inverse of U2D tables (Eq 4.9–4.13), their
errors, and the degree and step of least memory within an accuracy threshold (001 L1455)."""
from __future__ import annotations

import math

import numpy as np

from .separable import (BASES, SeparableTables, chebyshev_rows, n_nodes, node_coords,
                        table7_2_bytes)

def node_grid(width, height, step):
    xs, ys = node_coords(width, step), node_coords(height, step)
    X, Y = np.meshgrid(xs, ys)
    return xs, ys, np.stack([X, Y], -1)


def fill_missing(F, ok):
    """Fill invalid node values smoothly (row/column-wise linear inter-/extrapolation to the
    nearest valid values) so a fit is not pulled by arbitrary numbers; the mask is kept."""
    F = np.where(ok, F, np.nan)
    out = F.copy()
    for A in (out, out.T):
        for r in range(A.shape[0]):
            v = np.isfinite(A[r])
            if v.any() and not v.all():
                idx = np.arange(A.shape[1])
                A[r, ~v] = np.interp(idx[~v], idx[v], A[r, v])
    out[~np.isfinite(out)] = 0.0 if not np.isfinite(F).any() else np.nanmean(F)
    return out


def top_svd(F, k=None):
    """Leading singular triplets of ``F`` (m × N, m ≤ N typical) via the m × m Gram matrix
    (``eigh``; exact to ~√ε·σ_max, ample for tables whose accuracy target is ≥ 1e-6 of the
    field's amplitude), much cheaper than a full SVD for the wide node matrices."""
    F = np.asarray(F, dtype=np.float64)
    if F.shape[0] > F.shape[1]:
        V, S, Ut = top_svd(F.T, k)
        return Ut.T, S, V.T
    lam, U = np.linalg.eigh(F @ F.T)
    order = np.argsort(lam)[::-1]
    lam, U = np.clip(lam[order], 0, None), U[:, order]
    S = np.sqrt(lam)
    keep = S > S[0] * 1e-7 if S.size and S[0] > 0 else np.zeros(S.size, bool)
    if k is not None:
        keep[k:] = False
    U, S = U[:, keep], S[keep]
    Wt = (U.T @ F) / S[:, None] if S.size else np.zeros((0, F.shape[1]))
    return U, S, Wt


def fit_separable(Fx, Fy, width, height, step, n, basis="svd", valid=None, iters=25,
                  svd=None) -> SeparableTables:
    """Fit tables of rank ``n`` to node values ``Fx``, ``Fy`` ``(nrow, ncol)`` (the field at
    :func:`node_grid`). ``valid`` (bool, same shape) marks nodes that count; invalid ones are
    filled smoothly and, for ``svd``, re-imputed from the current approximation (EM low-rank
    completion, ``iters`` rounds) so they do not bias the fit. ``svd``: a precomputed
    :func:`top_svd` of ``[Fx | Fy]`` (reused across ranks when all nodes are valid)."""
    Fx = np.asarray(Fx, dtype=np.float64)
    Fy = np.asarray(Fy, dtype=np.float64)
    nr, nc = Fx.shape
    if valid is None:
        valid = np.isfinite(Fx) & np.isfinite(Fy)
    if not valid.any():
        raise ValueError("no valid nodes to fit")
    Fx, Fy = fill_missing(Fx, valid), fill_missing(Fy, valid)
    ys = node_coords(height, step)
    if basis == "chebyshev":
        B = chebyshev_rows(ys, height, n)                       # (nr, n)
        if valid.all():
            coef, *_ = np.linalg.lstsq(B, np.hstack([Fx, Fy]), rcond=None)
        else:                                                   # per-column weighted LS
            coef = np.empty((n, 2 * nc))
            F = np.hstack([Fx, Fy])
            V = np.hstack([valid, valid])
            for c in range(2 * nc):
                m = V[:, c]
                if m.sum() < n:
                    m = np.ones(nr, bool)
                coef[:, c] = np.linalg.lstsq(B[m], F[m, c], rcond=None)[0]
        return SeparableTables(width, height, step, coef[:, :nc].T, coef[:, nc:].T, B, "chebyshev")
    if basis != "svd":
        raise ValueError(f"basis must be one of {BASES}, got {basis!r}")
    F = np.hstack([Fx, Fy])
    V = np.hstack([valid, valid])
    k = min(n, min(F.shape))
    if V.all():
        U, S, Wt = svd if svd is not None else top_svd(F)
    else:
        for it in range(iters):
            U, S, Wt = top_svd(F, k)
            F = np.where(V, F, (U[:, :k] * S[:k]) @ Wt[:k])
        U, S, Wt = top_svd(F, k)
    k = min(k, len(S))
    LV = np.zeros((nr, n)); LH = np.zeros((2 * nc, n))
    # scale the shared row functions to unit RMS so float32 tables keep their precision
    LV[:, :k] = U[:, :k] * math.sqrt(nr)
    LH[:, :k] = (Wt[:k].T * S[:k]) / math.sqrt(nr)
    return SeparableTables(width, height, step, LH[:nc], LH[nc:], LV, "svd")


def fit_field(field, width, height, n, step, basis="svd") -> SeparableTables:
    """Tables for a field given as a callable ``field(xy (N, 2)) -> (N, 2)`` (NaN = invalid)."""
    _, _, G = node_grid(width, height, step)
    F = np.asarray(field(G.reshape(-1, 2)), dtype=np.float64).reshape(G.shape)
    return fit_separable(F[..., 0], F[..., 1], width, height, step, n, basis)


def check_grid(width, height, spacing=1.0, offset=0.0):
    xs = np.arange(-0.5 + offset, width - 0.5 + 1e-9, spacing)
    ys = np.arange(-0.5 + offset, height - 0.5 + 1e-9, spacing)
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X.ravel(), Y.ravel()], -1)


def fit_errors(tables, field, pts) -> dict:
    """Per-coordinate RMSE and max |error| of the tables against ``field`` at ``pts``."""
    ref = np.asarray(field(pts))
    e = tables(pts) - ref
    ok = np.all(np.isfinite(e), -1)
    e = e[ok]
    return {"rmse_x": float(np.sqrt(np.mean(e[:, 0] ** 2))), "rmse_y": float(np.sqrt(np.mean(e[:, 1] ** 2))),
            "max_x": float(np.max(np.abs(e[:, 0]))), "max_y": float(np.max(np.abs(e[:, 1]))),
            "max": float(np.max(np.linalg.norm(e, axis=-1)))}


# -- inversion: U2D → D2U ------------------------------------------------------------------------
def invert_points(u2d: SeparableTables, d, iters=8, start=None):
    """Solve ``u + Δ_U2D(u) = d`` for ``u`` by Newton's method (start ``d − Δ(d)``)."""
    d = np.asarray(d, dtype=np.float64)
    u = d - u2d(d) if start is None else np.array(start, dtype=np.float64)
    I = np.eye(2)
    for _ in range(iters):
        D, J = u2d(u, jacobian=True)
        r = u + D - d
        step = np.linalg.solve(I + J, r[..., None])[..., 0]
        u = u - step
        if np.nanmax(np.abs(step)) < 1e-12:
            break
    return u


def d2u_tables(u2d: SeparableTables, n=None, step=None, basis=None) -> SeparableTables:
    """Undistortion tables (Eq 4.9–4.13): ``Δ_D2U(d) = u(d) − d`` with ``u(d)`` the exact
    inverse of the U2D tables at each node, fitted separably (001 brief D5: offline dense
    inversion)."""
    n = n or u2d.n
    step = step or u2d.step
    basis = basis or u2d.basis
    _, _, G = node_grid(u2d.width, u2d.height, step)
    d = G.reshape(-1, 2)
    u = invert_points(u2d, d)
    F = (u - d).reshape(G.shape)
    return fit_separable(F[..., 0], F[..., 1], u2d.width, u2d.height, step, n, basis)


def closed_loop_error(u2d: SeparableTables, d2u: SeparableTables, pts) -> dict:
    """U2D → D2U closed loop (001 L2183–2189): ``u → d = u + Δ_U2D(u) → u' = d + Δ_D2U(d)``,
    over the points ``u`` whose distorted image ``d`` lies inside the image (the D2U domain)."""
    d = pts + u2d(pts)
    inside = ((d[:, 0] >= -0.5) & (d[:, 0] <= u2d.width - 0.5)
              & (d[:, 1] >= -0.5) & (d[:, 1] <= u2d.height - 0.5))
    u2 = d + d2u(d)
    e = (u2 - pts)[inside]
    return {"rmse_x": float(np.sqrt(np.mean(e[:, 0] ** 2))), "rmse_y": float(np.sqrt(np.mean(e[:, 1] ** 2))),
            "max_x": float(np.max(np.abs(e[:, 0]))), "max_y": float(np.max(np.abs(e[:, 1]))),
            "max": float(np.max(np.linalg.norm(e, axis=-1)))}


# -- degree and step selection (001 L1455) --------------------------------------------------------
def node_values(field, width, height, step) -> np.ndarray:
    """The field at the nodes of step ``step``: ``(nrow, ncol, 2)``, from ``field.grid(xs, ys)``
    when the field has one (separable fields evaluate a grid much faster), else from
    ``field(xy (N, 2))``."""
    xs, ys = node_coords(width, step), node_coords(height, step)
    grid = getattr(field, "grid", None)
    if grid is not None:
        return np.asarray(grid(xs, ys), dtype=np.float64)
    X, Y = np.meshgrid(xs, ys)
    F = np.asarray(field(np.stack([X, Y], -1).reshape(-1, 2)), dtype=np.float64)
    return F.reshape(len(ys), len(xs), 2)


def choose_tables(field, width, height, threshold_px=0.01, degrees=(2, 4, 6, 8, 10, 12, 14, 16, 20, 24, 32),
                  steps=(32, 16, 8, 4, 2), basis="svd", check_spacing=None):
    """The tables of least device memory whose max error against ``field`` over a check grid
    (every pixel at ``check_spacing`` px, offset a third of that from the nodes) stays within
    ``threshold_px`` — "the minimum degree is selected based on the required accuracy threshold
    ... the minimum amount of memory" (001 L1455). Returns ``(tables, errors, tried)``; if no
    candidate meets the threshold the most accurate one is returned with ``errors['met'] = False``."""
    spacing = check_spacing or max(1.0, min(width, height) / 240)
    pts = check_grid(width, height, spacing, offset=spacing / 3)
    ref = np.asarray(field(pts))
    ok = np.all(np.isfinite(ref), -1)
    pts, ref = pts[ok], ref[ok]
    cand = sorted(((table7_2_bytes(width, n, s) + n_nodes(height, s) * n * 4, n, s)
                   for n in degrees for s in steps if n_nodes(min(width, height), s) > n))
    tried, best = [], None
    cache = {}
    for mem, n, s in cand:
        if s not in cache:                    # node values and their SVD, shared by all degrees
            F = node_values(field, width, height, s)
            sv = (top_svd(np.hstack([F[..., 0], F[..., 1]]))
                  if basis == "svd" and np.all(np.isfinite(F)) else None)
            cache[s] = (F, sv)
        F, sv = cache[s]
        t = fit_separable(F[..., 0], F[..., 1], width, height, s, n, basis, svd=sv)
        mx = float(np.max(np.linalg.norm(t(pts) - ref, axis=-1)))
        tried.append({"n": n, "step": s, "bytes": mem, "max_px": mx})
        if best is None or mx < best[1]:
            best = (t, mx)
        if mx <= threshold_px:
            return t, {"max_px": mx, "met": True, "n": n, "step": s}, tried
    t, mx = best
    return t, {"max_px": mx, "met": False, "n": t.n, "step": t.step}, tried


def build_tables(field, image_size, threshold_px=0.01, degrees=(2, 4, 6, 8, 10, 12, 14, 16, 20, 24, 32),
                 steps=(16, 8, 4, 2), basis="svd", n=None, step=None):
    """U2D tables of ``field`` (a callable on pixels, optionally with a ``grid(xs, ys)`` method):
    the given degree ``n`` and ``step``, or :func:`choose_tables`' least memory within
    ``threshold_px``; and their D2U inverse. Returns ``(u2d, d2u, info)``."""
    w, h = image_size
    if n is not None and step is not None:
        F = node_values(field, w, h, step)
        u2d = fit_separable(F[..., 0], F[..., 1], w, h, step, n, basis)
        info = {"n": n, "step": step, "met": None}
    else:
        u2d, err, _ = choose_tables(field, w, h, threshold_px, degrees, steps, basis,
                                    check_spacing=max(1.0, min(w, h) / 200))
        info = {"met": err["met"], "n": u2d.n, "step": u2d.step, "field_fit_max_px": err["max_px"]}
    d2u = d2u_tables(u2d)
    info.update(u2d.memory())
    return u2d, d2u, info
