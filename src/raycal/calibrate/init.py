"""Initialisation at any field of view: a linear generic central back-projection, then conversion.

**Stage 0 — the back-projection model** (OCamCalib's linear method, Scaramuzza 2006, generalised
to 3-D targets). Centred, normalised pixel ``p = (q − c) / N`` (``N`` = half image diagonal) has
the ray ``d(p) ∝ (p_x, p_y, f(ρ))``, ``ρ = |p|``, ``f(ρ) = a0 + a2 ρ² + a3 ρ³ + a4 ρ⁴`` — valid at
any field of view (``f < 0`` beyond 90°).

**Stage 1 — radial constraint, per view.** ``[p_x, p_y, f] × (R X + t) = 0``; its third row
``p_y (r₁·X + t₁) − p_x (r₂·X + t₂) = 0`` does not involve ``f`` and is linear in the first two
rows of ``[R | t]``: 8 unknowns up to scale for a 3-D target, 6 for a planar one (in the plane's
own frame, ``X = (x, y, 0)``; the missing ``r₃₁, r₃₂`` follow from the orthonormality of the first
two columns of R, two solutions). The scale sign makes the points lie along the rays.

**Stage 2 — linear in the polynomial and the depths.** The other rows,
``f(ρ) (r₁·X + t₁) − p_x t₃ = p_x (r₃·X)`` and the same with ``r₂, p_y``, are linear in
``a0, a2, a3, a4`` and each view's ``t₃``; solved jointly over all views. The planar sign ambiguity
is resolved per view by the stage-2 residual of that view.

**Centre** ``c``: coarse-to-fine grid search minimising the angular residual of stages 1–2.

**Conversion**: the requested model is fitted to the initial rays at the observed pixels (its own
projection error in pixels, raycal's LM, several focal-length starts), and every pose is then
re-estimated with the converted model (:mod:`raycal.calibrate.pose`). Every parameter starts from
its role (:data:`raycal.models.base.ROLES`): focal lengths and the centre from stage 0, all other
parameters at their neutral values — never from a class's example values.
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import DegenerateError
from ..geometry import so3
from ..solver.problem import ResidualProblem

try:  # pragma: no cover - depends on the build
    from ..core import _initgrid as _native_grid
except ImportError:  # pragma: no cover
    _native_grid = None
try:  # pragma: no cover - depends on the build
    from ..core import _smalleig as _native_eig
except ImportError:  # pragma: no cover
    _native_eig = None
if os.environ.get("RAYCAL_NATIVE", "1") == "0":     # the NumPy sums below (the reference)
    _native_grid = None
    _native_eig = None

DEGREE = 4


def plane_frame(X):
    """For points on a plane: ``(o, Q, xy)`` with ``X = o + Q [x, y, 0]`` (``Q`` a rotation);
    ``None`` if not planar. (Computed once per point set within a calibration: the views of
    one board share it, and the pipeline asks for it at several stages.)"""
    from . import reuse
    X = np.asarray(X)
    return reuse.within("plane_frame", (X.dtype.str, X.shape, X.strides, X.tobytes()),
                        lambda: _plane_frame(X),
                        lambda pf: None if pf is None else tuple(a.copy() for a in pf))


def _plane_frame(X):
    o = X.mean(axis=0)
    U, s, Vt = np.linalg.svd(X - o, full_matrices=False)
    if Vt.shape[0] < 3:
        return None
    if len(X) >= 4 and s[2] > 1e-6 * max(s[0], 1e-300):
        return None
    Q = Vt.T.copy()
    if np.linalg.det(Q) < 0:
        Q[:, 2] *= -1
    xy = (X - o) @ Q[:, :2]
    return o, Q, xy


class PolyBackprojection:
    """The stage-0 generic central model: pixel → ray ``(p, f(|p|))``, ``p = (q − c)/N``."""

    def __init__(self, c, N, a):
        self.c = np.asarray(c, float)
        self.N = float(N)
        self.a = np.asarray(a, float)         # a0, a2, a3, a4

    def f(self, rho):
        a = self.a
        return a[0] + sum(a[k - 1] * rho ** k for k in range(2, DEGREE + 1))

    def rays(self, q):
        p = (np.asarray(q, float) - self.c) / self.N
        rho = np.linalg.norm(p, axis=-1)
        d = np.concatenate([p, self.f(rho)[..., None]], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    @property
    def focal_px(self):
        """Pixels per unit tangent at the centre (pinhole focal length near the axis)."""
        return self.a[0] * self.N


def _cross(a, b):
    """``a × b`` over the last axis of 3-vectors, the same operations as ``np.cross`` (same bits)
    without its axis bookkeeping (it dominated the initialisation's small-array overhead)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _null_vector(M):
    """Unit vector minimising |M h| (smallest right singular vector, via the small Gram matrix)."""
    sc = np.linalg.norm(M, axis=0)
    sc[sc == 0] = 1.0
    Ms = M / sc
    w, V = np.linalg.eigh(Ms.T @ Ms)
    h = V[:, 0] / sc
    return h / np.linalg.norm(h)


_NOT_GIVEN = object()


def _stage1(p, X, pf=_NOT_GIVEN):
    """Radial-constraint candidates for one view: list of (R rows 1,2 known; returns full R, t1, t2)
    hypotheses ``(R, t12)`` — R complete (third row from orthonormality), ``t3`` unknown.
    ``pf``: :func:`plane_frame` of ``X`` if already known (it does not depend on the centre)."""
    if pf is _NOT_GIVEN:
        pf = plane_frame(X)
    u, v = p[:, 0], p[:, 1]
    cands = []
    if pf is None:
        M = np.stack([v * X[:, 0], v * X[:, 1], v * X[:, 2], -u * X[:, 0], -u * X[:, 1], -u * X[:, 2],
                      v, -u], -1)
        h = _null_vector(M)
        r1, r2, t1, t2 = h[0:3], h[3:6], h[6], h[7]
        s = 0.5 * (np.linalg.norm(r1) + np.linalg.norm(r2))
        r1, r2, t1, t2 = r1 / s, r2 / s, t1 / s, t2 / s
        A = X @ r1 + t1
        B = X @ r2 + t2
        if np.sum(A * u + B * v) < 0:
            r1, r2, t1, t2 = -r1, -r2, -t1, -t2
        U, _, Vt = np.linalg.svd(np.stack([r1, r2]), full_matrices=False)
        R12 = U @ Vt
        R = np.stack([R12[0], R12[1], _cross(R12[0], R12[1])])
        cands.append((R, np.array([t1, t2]), np.zeros(3), np.eye(3)))
        return cands
    o, Q, xy = pf
    x, y = xy[:, 0], xy[:, 1]
    M = np.stack([v * x, v * y, -u * x, -u * y, v, -u], -1)
    h = _null_vector(M)
    r11, r12, r21, r22, t1, t2 = h
    Aq = r11 * r12 + r21 * r22
    Bq = r11 ** 2 + r21 ** 2
    Cq = r12 ** 2 + r22 ** 2
    disc = np.sqrt((Cq - Bq) ** 2 + 4 * Aq ** 2)
    r31sq = max(0.5 * ((Cq - Bq) + disc), 0.0)
    r31 = np.sqrt(r31sq)
    if r31 > 1e-9 * np.sqrt(Bq + Cq):
        r32 = -Aq / r31
    else:
        r32 = np.sqrt(max(Bq - Cq, 0.0))
    for sgn3 in (1.0, -1.0):
        c1 = np.array([r11, r21, sgn3 * r31])
        c2 = np.array([r12, r22, sgn3 * r32])
        lam = 1.0 / np.sqrt(0.5 * (c1 @ c1 + c2 @ c2))
        c1, c2, tt = c1 * lam, c2 * lam, np.array([t1, t2]) * lam
        A = c1[0] * x + c2[0] * y + tt[0]
        B = c1[1] * x + c2[1] * y + tt[1]
        if np.sum(A * u + B * v) < 0:
            c1, c2, tt = -c1, -c2, -tt
        U, _, Vt = np.linalg.svd(np.stack([c1, c2], 1), full_matrices=False)
        C12 = U @ Vt
        Rp = np.stack([C12[:, 0], C12[:, 1], _cross(C12[:, 0], C12[:, 1])], 1)
        cands.append((Rp, tt, o, Q))
    return cands


def _stage2_basis(p):
    if _native_grid is not None:        # the same operations, compiled
        return _native_grid.basis(np.ascontiguousarray(p, dtype=np.float64), DEGREE)
    rho = np.linalg.norm(p, axis=1)
    return np.stack([np.ones_like(rho)] + [rho ** k for k in range(2, DEGREE + 1)], -1)


def _stage2_rows(p, X, R, t12, o, Q, basis=None):
    """Rows of the stage-2 system for one view: ``(M_poly (2K, DEG), m_t3 (2K,), rhs (2K,))``."""
    Xl = (X - o) @ Q if o is not None else X      # plane/own frame coordinates
    Y = Xl @ R.T
    A = Y[:, 0] + t12[0]
    B = Y[:, 1] + t12[1]
    Z = Y[:, 2]
    if basis is None:
        basis = _stage2_basis(p)
    M = np.concatenate([basis * A[:, None], basis * B[:, None]])
    mt = np.concatenate([-p[:, 0], -p[:, 1]])
    rhs = np.concatenate([p[:, 0] * Z, p[:, 1] * Z])
    return M, mt, rhs


def _solve_stage2(rows, degree_cols=DEGREE):
    """Joint least squares for the polynomial ``a`` and each view's ``t₃``, with the ``t₃``
    eliminated in closed form (normal equations; the arrow structure makes this a
    ``degree_cols``-square system). Returns ``(a, t3 (V,), residual vector)``."""
    N = np.zeros((degree_cols, degree_cols))
    rhs = np.zeros(degree_cols)
    parts = []
    for M, mt, b in rows:
        M = M[:, :degree_cols]
        mm = float(mt @ mt)
        Mm = M.T @ mt
        Mb = M.T @ b
        mb = float(mt @ b)
        N += M.T @ M - np.outer(Mm, Mm) / mm
        rhs += Mb - Mm * mb / mm
        parts.append((M, mt, b, mm, Mm, mb))
    sc = np.sqrt(np.maximum(np.diag(N), 1e-300))
    try:
        a = np.linalg.solve(N / sc[:, None] / sc[None, :], rhs / sc) / sc
    except np.linalg.LinAlgError:
        a = np.full(degree_cols, np.nan)
    t3 = np.array([(mb - Mm @ a) / mm for (_, _, _, mm, Mm, mb) in parts])
    res = np.concatenate([M @ a + mt * t - b for (M, mt, b, _, _, _), t in zip(parts, t3)])
    return a, t3, res


def _pose_from(R, t12, t3, o, Q):
    """Camera pose of the object frame from the view-frame pose (plane frame if planar)."""
    t = np.array([t12[0], t12[1], t3])
    if o is None or (np.allclose(o, 0) and np.allclose(Q, np.eye(3))):
        return R, t
    Rw = R @ Q.T
    return Rw, t - Rw @ o


def _angular_cost(poly, views, poses):
    err = []
    for (X, q), (R, t) in zip(views, poses):
        d = poly.rays(q)
        Y = X @ R.T + t
        Y = Y / np.linalg.norm(Y, axis=1, keepdims=True)
        err.append(np.sum(_cross(d, Y) ** 2, axis=1))
    return float(np.mean(np.concatenate(err)))


def _fit_at_centre(views, c, N, pfs=None):
    """Stages 1–2 at a given centre: ``(poly, poses, cost)`` or ``None``. ``pfs``: the views'
    :func:`plane_frame` (computed here if not given)."""
    pv = [((q - c) / N, X) for X, q in views]
    if pfs is None:
        pfs = [plane_frame(X) for X, _ in views]
    cands = [_stage1(p, X, pf) for (p, X), pf in zip(pv, pfs)]
    chosen = []
    rows = []
    for (p, X), cl in zip(pv, cands):
        basis = _stage2_basis(p)
        if len(cl) == 1:
            chosen.append(cl[0])
            rows.append(_stage2_rows(p, X, *cl[0], basis=basis))
            continue
        best, bc, brow = None, np.inf, None
        for cand in cl:
            M, mt, rhs = _stage2_rows(p, X, *cand, basis=basis)
            a, _, res = _solve_stage2([(M, mt, rhs)], degree_cols=2)
            rc = float(res @ res)
            # positive a0 required: points in front at the centre
            if not a[0] > 0:
                rc *= 1e6
            if rc < bc:
                best, bc, brow = cand, rc, (M, mt, rhs)
        chosen.append(best)
        rows.append(brow if brow is not None else _stage2_rows(p, X, *best, basis=basis))
    a, t3, _ = _solve_stage2(rows)
    if not np.all(np.isfinite(a)) or a[0] <= 0:
        return None
    poses = []
    for cand, tz in zip(chosen, t3):
        R, t12, o, Q = cand
        poses.append(_pose_from(R, t12, tz, o if o is not None else None, Q))
    poly = PolyBackprojection(c, N, a)
    return poly, poses, _angular_cost(poly, views, poses)


class _PlanarPack:
    """All views of planar targets stacked (what does not depend on the centre), for
    :func:`_fit_at_centre_planar`: points ``q``, plane coordinates ``xy``, ``Xl`` (the points in
    their plane frame), view index per point ``rep`` and the views' first rows ``starts``."""

    def __init__(self, views, pfs):
        sizes = np.array([len(q) for _, q in views], dtype=np.int64)
        self.V = len(views)
        self.sizes = sizes
        self.starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.rep = np.repeat(np.arange(self.V), sizes)
        self.q = np.concatenate([np.asarray(q, float) for _, q in views])
        self.X = np.concatenate([np.asarray(X, float) for X, _ in views])
        self.o = np.stack([pf[0] for pf in pfs])
        self.Q = np.stack([pf[1] for pf in pfs])
        self.xy = np.concatenate([pf[2] for pf in pfs])
        self.Xl = np.concatenate([(np.asarray(X, float) - pf[0]) @ pf[1] for (X, _), pf in zip(views, pfs)])
        # _pose_from's test, per view: the plane frame is the object frame
        self.own = np.array([np.all(np.abs(pf[0]) <= 1e-8) and np.all(np.abs(pf[1] - np.eye(3)) <= 1e-8 + 1e-5 * np.eye(3))
                             for pf in pfs])

    def sum(self, a):
        """Per-view sums over the points (first axis)."""
        return np.add.reduceat(a, self.starts, axis=0)


_TRI6 = np.tril_indices(6)
_TRI4 = np.tril_indices(4)


def _min_eigvec(G):
    """Per symmetric matrix of ``G`` (``(S, n, n)``) the unit eigenvector of its smallest
    eigenvalue: compiled Jacobi rotations for n = 6 where built (``raycal.core._smalleig``;
    one LAPACK call per tiny matrix costs more in overhead than in arithmetic), LAPACK's
    ``eigh`` for the rest (and the rows the kernel declines). Equal to round-off and up to
    sign (the sign is arbitrary either way)."""
    if _native_eig is None or G.shape[1:] != (6, 6) or not len(G):
        return np.linalg.eigh(G)[1][:, :, 0]
    h, ok = _native_eig.min_eigvec6(np.ascontiguousarray(G, dtype=np.float64))
    ok = ok.astype(bool)
    if not ok.all():
        h[~ok] = np.linalg.eigh(G[~ok])[1][:, :, 0]
    return h


def _polar32(A):
    """Per ``(3, 2)`` matrix of ``A`` its polar factor (the orthonormal pair nearest to the two
    columns, ``U Vᵀ`` of the thin SVD): closed form where compiled (``_smalleig.polar32``),
    LAPACK's SVD for the rest and for (nearly) dependent columns. Equal to round-off."""
    if _native_eig is None or not len(A):
        Uu, _, Vt = np.linalg.svd(A, full_matrices=False)
        return Uu @ Vt
    P, ok = _native_eig.polar32(np.ascontiguousarray(A, dtype=np.float64))
    ok = ok.astype(bool)
    if not ok.all():
        Uu, _, Vt = np.linalg.svd(A[~ok], full_matrices=False)
        P[~ok] = Uu @ Vt
    return P


def _sym_from_tril(vals, n):
    """``(V, n(n+1)/2)`` lower-triangle entries (``np.tril_indices`` order) → ``(V, n, n)``."""
    i, j = np.tril_indices(n)
    out = np.empty((len(vals), n, n))
    out[:, i, j] = vals
    out[:, j, i] = vals
    return out


class _CentresPack:
    """A :class:`_PlanarPack` repeated for ``C`` candidate centres: ``C × V`` views (centre
    ``k``'s copy of view ``i`` is view ``k V + i``), the centre of every point in ``c``."""

    def __init__(self, pk, cs):
        C, V, K = len(cs), pk.V, len(pk.q)
        self.C, self.V0, self.V = C, V, C * V
        self.rep = (pk.rep[None, :] + V * np.arange(C)[:, None]).ravel()
        self.starts = (pk.starts[None, :] + K * np.arange(C)[:, None]).ravel()
        for k in ("q", "X", "xy", "Xl"):
            setattr(self, k, np.tile(getattr(pk, k), (C, 1)))
        for k in ("o", "Q", "own"):
            a = getattr(pk, k)
            setattr(self, k, np.tile(a, (C,) + (1,) * (a.ndim - 1)))
        self.c = np.repeat(np.asarray(cs, dtype=np.float64), K, axis=0)
        self.cs = np.asarray(cs, dtype=np.float64)

    def sum(self, a):
        return np.add.reduceat(a, self.starts, axis=0)


def _fit_at_centre_planar(pk, c, N):
    """:func:`_fit_at_centre` for planar targets, every view at once (the same equations,
    vectorised over the views; sums in another order, so equal to round-off)."""
    return _fit_at_centres_planar(pk, [c], N)[0]


def _fit_at_centres_planar(pk, cs, N):
    """:func:`_fit_at_centre_planar` at each of the centres ``cs`` (``(C, 2)``), all views of
    all centres in one vectorised pass (the per-view stages are the same element-wise
    operations; the joint stage is solved per centre): the centre search's grid level costs a
    few fits' NumPy overhead, not one per grid point. Returns one result (or ``None``) per
    centre."""
    pk = _CentresPack(pk, cs)
    rep, V = pk.rep, pk.V
    p = (pk.q - pk.c) / N
    u, v = p[:, 0], p[:, 1]
    x, y = pk.xy[:, 0], pk.xy[:, 1]
    # the per-view sums in compiled code where built (raycal.core._initgrid: numpy's sums, the
    # same bits; the NumPy expressions below are the reference)
    nat = _native_grid is not None
    if nat:
        seg = np.append(pk.starts, len(p)).astype(np.int64)
        u, v = np.ascontiguousarray(u), np.ascontiguousarray(v)
        x, y = np.ascontiguousarray(x), np.ascontiguousarray(y)
    # stage 1: null vector of M per view (column-scaled Gram matrix, smallest eigenvector)
    if nat:
        sc, G = _native_grid.stage1(u, v, x, y, seg)
        G = _sym_from_tril(G, 6)
    else:
        M = np.stack([v * x, v * y, -u * x, -u * y, v, -u], -1)
        sc = np.sqrt(pk.sum(M * M))
        sc[sc == 0] = 1.0
        Ms = M / sc[rep]
        G = _sym_from_tril(pk.sum(Ms[:, _TRI6[0]] * Ms[:, _TRI6[1]]), 6)   # products are symmetric
    h = _min_eigvec(G) / sc
    h = h / np.linalg.norm(h, axis=1, keepdims=True)
    r11, r12, r21, r22, t1, t2 = h.T
    Aq = r11 * r12 + r21 * r22
    Bq = r11 ** 2 + r21 ** 2
    Cq = r12 ** 2 + r22 ** 2
    disc = np.sqrt((Cq - Bq) ** 2 + 4 * Aq ** 2)
    r31 = np.sqrt(np.maximum(0.5 * ((Cq - Bq) + disc), 0.0))
    big = r31 > 1e-9 * np.sqrt(Bq + Cq)
    with np.errstate(divide="ignore", invalid="ignore"):
        r32 = np.where(big, -Aq / np.where(big, r31, 1.0), np.sqrt(np.maximum(Bq - Cq, 0.0)))
    basis = _stage2_basis(p)
    if not nat:
        b2 = basis[:, _TRI4[0]] * basis[:, _TRI4[1]]  # basis_i basis_j, i ≥ j (both candidates)
    pp = u * u + v * v
    mm = pk.sum(pp)                                    # m_tᵀ m_t per view
    cands = []
    for sgn3 in (1.0, -1.0):
        c1 = np.stack([r11, r21, sgn3 * r31], -1)
        c2 = np.stack([r12, r22, sgn3 * r32], -1)
        lam = 1.0 / np.sqrt(0.5 * (np.sum(c1 * c1, 1) + np.sum(c2 * c2, 1)))
        c1, c2, tt = c1 * lam[:, None], c2 * lam[:, None], np.stack([t1, t2], -1) * lam[:, None]
        if nat:
            flip = _native_grid.flip_sums(np.stack([c1[:, 0], c2[:, 0], tt[:, 0], c1[:, 1],
                                                    c2[:, 1], tt[:, 1]], 1), x, y, u, v, seg) < 0
        else:
            A = c1[rep, 0] * x + c2[rep, 0] * y + tt[rep, 0]
            B = c1[rep, 1] * x + c2[rep, 1] * y + tt[rep, 1]
            flip = pk.sum(A * u + B * v) < 0
        sg = np.where(flip, -1.0, 1.0)[:, None]
        c1, c2, tt = c1 * sg, c2 * sg, tt * sg
        C12 = _polar32(np.stack([c1, c2], 2))
        Rp = np.stack([C12[:, :, 0], C12[:, :, 1], _cross(C12[:, :, 0], C12[:, :, 1])], 2)
        # stage-2 pieces of this candidate, per point: rows (basis·A, −p_x, p_x Z) and (basis·B, −p_y, p_y Z)
        if nat:
            MtM, Mm, Mb, mb, bb = _native_grid.stage2(np.ascontiguousarray(Rp), pk.Xl,
                                                      np.ascontiguousarray(tt), u, v, basis,
                                                      pp, seg)
            MtM = _sym_from_tril(MtM, 4)
        else:
            Y = np.einsum("kij,kj->ki", Rp[rep], pk.Xl)
            A = Y[:, 0] + tt[rep, 0]
            B = Y[:, 1] + tt[rep, 1]
            Z = Y[:, 2]
            AB = A * A + B * B
            Ap = A * u + B * v
            MtM = _sym_from_tril(pk.sum(b2 * AB[:, None]), 4)                  # (V, 4, 4)
            Mm = -pk.sum(basis * Ap[:, None])
            Mb = pk.sum(basis * (Ap * Z)[:, None])
            mb = -pk.sum(pp * Z)
            bb = pk.sum(pp * Z * Z)
        cands.append(dict(R=Rp, t12=tt, MtM=MtM, Mm=Mm, Mb=Mb, mb=mb, bb=bb))

    def solve_views(cd, k):
        """Per-view 2-column system (the sign test): residual |M a + m t − b|² per view and a0."""
        Nn = cd["MtM"][:, :k, :k] - cd["Mm"][:, :k, None] * cd["Mm"][:, None, :k] / mm[:, None, None]
        rh = cd["Mb"][:, :k] - cd["Mm"][:, :k] * (cd["mb"] / mm)[:, None]
        s2 = np.sqrt(np.maximum(np.diagonal(Nn, axis1=1, axis2=2), 1e-300))
        Ns = Nn / s2[:, :, None] / s2[:, None, :]
        try:
            a = np.linalg.solve(Ns, (rh / s2)[:, :, None])[:, :, 0] / s2
        except np.linalg.LinAlgError:          # a singular view: NaN for it only
            a = np.full((V, k), np.nan)
            for i in range(V):
                try:
                    a[i] = np.linalg.solve(Ns[i], rh[i] / s2[i]) / s2[i]
                except np.linalg.LinAlgError:
                    pass
        t = (cd["mb"] - np.sum(cd["Mm"][:, :k] * a, 1)) / mm
        # |M a + m t − b|² expanded: aᵀMᵀMa + t² mm + bb + 2t aᵀMm − 2aᵀMb − 2t mb
        MtMa = np.einsum("vij,vj->vi", cd["MtM"][:, :k, :k], a)
        rc = (np.sum(a * MtMa, 1) + t * t * mm + cd["bb"] + 2 * t * np.sum(a * cd["Mm"][:, :k], 1)
              - 2 * np.sum(a * cd["Mb"][:, :k], 1) - 2 * t * cd["mb"])
        return a, rc

    rcs = []
    for cd in cands:
        a2, rc = solve_views(cd, 2)
        rcs.append(np.where(a2[:, 0] > 0, rc, rc * 1e6))
    pick1 = (rcs[1] < rcs[0]) | (~(rcs[0] < np.inf) & (rcs[1] < np.inf))
    sel_all = {k: np.where(pick1.reshape((-1,) + (1,) * (cands[0][k].ndim - 1)), cands[1][k],
                           cands[0][k])
               for k in ("R", "t12", "MtM", "Mm", "Mb", "mb")}
    V0, K = pk.V0, len(pk.q) // pk.C
    try:
        return _joint_stage2_all(sel_all, mm, pk, N, basis)
    except np.linalg.LinAlgError:           # a singular centre: one at a time (None for it)
        pass
    out = []
    for ci in range(pk.C):
        vs, ks = slice(ci * V0, (ci + 1) * V0), slice(ci * K, (ci + 1) * K)
        sel = {k: v[vs] for k, v in sel_all.items()}
        out.append(_joint_stage2(sel, mm[vs], pk.Q[vs], pk.o[vs], pk.own[vs], pk.cs[ci], N,
                                 pk.q[ks], pk.X[ks], rep[ks] - ci * V0))
    return out


def _joint_stage2_all(sel, mm, pk, N, basis=None):
    """:func:`_joint_stage2` at every centre of ``pk`` at once: the same element-wise operations
    and, per centre, the same sums (over its views in order, over its points pairwise) and the
    same LAPACK solve, so the same bits; the per-centre Python overhead was most of a grid
    level. Raises ``LinAlgError`` where a centre's system is singular (the caller then goes
    centre by centre)."""
    C, V0 = pk.C, pk.V0
    K = len(pk.q) // C
    Nn = (sel["MtM"] - sel["Mm"][:, :, None] * sel["Mm"][:, None, :] / mm[:, None, None]
          ).reshape(C, V0, 4, 4).sum(1)
    rh = (sel["Mb"] - sel["Mm"] * (sel["mb"] / mm)[:, None]).reshape(C, V0, 4).sum(1)
    s4 = np.sqrt(np.maximum(np.diagonal(Nn, axis1=1, axis2=2), 1e-300))
    a = np.linalg.solve(Nn / s4[:, :, None] / s4[:, None, :], (rh / s4)[:, :, None])[:, :, 0] / s4
    good = np.all(np.isfinite(a), axis=1) & (a[:, 0] > 0)
    Mm = sel["Mm"].reshape(C, V0, 4)
    t3 = (sel["mb"] - np.concatenate([Mm[ci] @ a[ci] for ci in range(C)])) / mm
    R, t12 = sel["R"], sel["t12"]
    tv = np.concatenate([t12, t3[:, None]], 1)
    Rw = R @ np.swapaxes(pk.Q, 1, 2)
    tw = tv - np.einsum("vij,vj->vi", Rw, pk.o)
    Rw = np.where(pk.own[:, None, None], R, Rw)
    tw = np.where(pk.own[:, None], tv, tw)
    if _native_grid is not None:        # the same per-point terms and sums, compiled
        if basis is None:               # (_stage2_basis of the points, the centres' p)
            basis = _stage2_basis((pk.q - pk.c) / float(N))
        cost = _native_grid.joint_cost(pk.q, pk.X, pk.cs, float(N), np.ascontiguousarray(a),
                                       np.ascontiguousarray(Rw), np.ascontiguousarray(tw),
                                       np.append(pk.starts, len(pk.q)).astype(np.int64),
                                       np.ascontiguousarray(basis))
        return _joint_results(pk, a, good, Rw, tw, cost, N)
    # PolyBackprojection.rays at every point with its centre's polynomial
    ap = np.repeat(a, K, axis=0)
    p = (pk.q - pk.c) / float(N)
    rho = np.linalg.norm(p, axis=-1)
    f = 0
    for k in range(2, DEGREE + 1):
        f = f + ap[:, k - 1] * rho ** k
    f = ap[:, 0] + f
    d = np.concatenate([p, f[..., None]], axis=-1)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    Yc = np.einsum("kij,kj->ki", Rw[pk.rep], pk.X) + tw[pk.rep]
    Yc = Yc / np.linalg.norm(Yc, axis=1, keepdims=True)
    cost = np.mean(np.sum(_cross(d, Yc) ** 2, axis=1).reshape(C, K), axis=1)
    return _joint_results(pk, a, good, Rw, tw, cost, N)


def _joint_results(pk, a, good, Rw, tw, cost, N):
    """Per centre of ``pk``: ``(poly, poses, cost)``, ``None`` where its fit is not good."""
    V0 = pk.V0
    out = []
    for ci in range(pk.C):
        if not good[ci]:
            out.append(None)
            continue
        vs = slice(ci * V0, (ci + 1) * V0)
        out.append((PolyBackprojection(pk.cs[ci], N, a[ci]), list(zip(Rw[vs], tw[vs])),
                    float(cost[ci])))
    return out


def _joint_stage2(sel, mm, Q, o, own, c, N, q, X, rep):
    """The joint stage 2 of :func:`_fit_at_centres_planar` at one centre: the polynomial and
    every t₃ (t₃ eliminated), the poses in the object frames and the angular cost."""
    Nn = np.sum(sel["MtM"] - sel["Mm"][:, :, None] * sel["Mm"][:, None, :] / mm[:, None, None], 0)
    rh = np.sum(sel["Mb"] - sel["Mm"] * (sel["mb"] / mm)[:, None], 0)
    s4 = np.sqrt(np.maximum(np.diag(Nn), 1e-300))
    try:
        a = np.linalg.solve(Nn / s4[:, None] / s4[None, :], rh / s4) / s4
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(a)) or a[0] <= 0:
        return None
    t3 = (sel["mb"] - sel["Mm"] @ a) / mm
    R, t12 = sel["R"], sel["t12"]
    tv = np.concatenate([t12, t3[:, None]], 1)
    Rw = R @ np.swapaxes(Q, 1, 2)
    tw = tv - np.einsum("vij,vj->vi", Rw, o)
    Rw = np.where(own[:, None, None], R, Rw)
    tw = np.where(own[:, None], tv, tw)
    poly = PolyBackprojection(c, N, a)
    d = poly.rays(q)
    Yc = np.einsum("kij,kj->ki", Rw[rep], X) + tw[rep]
    Yc = Yc / np.linalg.norm(Yc, axis=1, keepdims=True)
    cost = float(np.mean(np.sum(_cross(d, Yc) ** 2, axis=1)))
    return poly, list(zip(Rw, tw)), cost


def generic_init(views, image_size, *, search_centre=True):
    """Linear generic initialisation from ``views`` = list of ``(X_obj (K,3), pixels (K,2))``.

    Returns ``(PolyBackprojection, poses (V, 6))``. Raises :class:`DegenerateError`."""
    w, h = image_size
    N = 0.5 * np.hypot(w, h)
    c0 = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    pfs = [plane_frame(X) for X, _ in views]
    if all(pf is not None for pf in pfs):           # planar targets: all views at once
        pk = _PlanarPack(views, pfs)

        def fits(cs):                                # a grid level in one pass
            return _fit_at_centres_planar(pk, cs, N)
    else:
        def fits(cs):
            return [_fit_at_centre(views, c, N, pfs) for c in cs]
    best = fits([c0])[0]
    if search_centre:
        span = 0.15 * np.array([w, h])
        c_best = c0
        steps = (-2, -1, 0, 1, 2)
        for level in range(6):
            grid = [c_best + np.array([i, j]) * span / 2 for i in steps for j in steps
                    if level == 0 or (i, j) != (0, 0)]
            for c, r in zip(grid, fits(grid)):
                if r is not None and (best is None or r[2] < best[2]):
                    best, c_best = r, c
            steps = (-1, 0, 1)
            span = span / (2.0 if level else 4.0)
    if best is None:
        raise DegenerateError("the linear initialisation found no camera in front of the targets; "
                              "check the target geometry and the point ids")
    poly, poses, _ = best
    P = np.array([np.concatenate([so3.log(R), t]) for R, t in poses])
    return poly, P


# -- conversion to a requested model ---------------------------------------------------------------

#: the roles the first stage of the ray fit estimates alone (on the central rays)
_CORE_ROLES = ("focal", "centre_x", "centre_y")


def start_values(cls, centre, focal, config=None) -> np.ndarray:
    """The start of every parameter of ``cls`` (under ``config``) from its role
    (:data:`raycal.models.base.ROLES`): focal lengths ``scale × focal``, the centre from
    ``centre``, mirror shapes at the model's declared start, everything else at its neutral
    value (aspect 1, skew, affine, tilt and distortion 0). Nothing comes from the class's
    ``example``, so a start depends only on the measured centre and focal length."""
    from ..models.base import ROLES
    out = []
    for s in cls.specs_for(config):
        if s.role == "focal":
            out.append(s.scale * float(focal))
        elif s.role == "centre_x":
            out.append(float(centre[0]))
        elif s.role == "centre_y":
            out.append(float(centre[1]))
        elif s.role == "mirror":
            out.append(float(s.start))
        elif ROLES[s.role][1] is not None:
            out.append(ROLES[s.role][1])
        else:
            raise ValueError(f"{cls.kind}: parameter {s.name!r} (role {s.role}) has no start "
                             "from the initialisation")
    return np.array(out, dtype=np.float64)


def _start_params(cls, image_size, centre, focal, config=None):
    """The neutral starting model of ``cls`` (:func:`start_values`) and its parameters clamped
    to the bounds."""
    p = start_values(cls, centre, focal, config)
    m = cls(p, image_size, config=config or None)
    return m, m.with_params(p).params


class _RayFitProblem(ResidualProblem):
    """Fit a model to (pixel, direction) pairs: residual ``q − π_θ(d)`` (global params only)."""

    def __init__(self, model, d, q):
        self.model = model.copy()
        self.n_global = model.n_params
        self.n_local = 0
        self.n_blocks = 1
        self.dim = 2
        self.d, self.q = d, q

    def evaluate(self, g, L, jac, blocks=None):
        m = self.model
        if not np.array_equal(m.params, g):       # derived quantities only when θ changed
            m.params = np.asarray(g, float).copy()
            m._params_changed()
        if jac:
            uv, _, Jt = m.project(self.d, jacobians=True)
            return [(self.q - uv, -Jt, np.zeros((len(uv), 2, 0)))]
        return [(self.q - m.project(self.d), None, None)]

    def native_spec(self, blocks):
        """The rays as points in the camera frame (no pose) for the compiled LM run
        (:mod:`raycal.solver.lm_native`), where the model has a compiled kernel."""
        kern = getattr(self.model, "reprojection_kernel", None)
        kk = kern() if kern is not None else None
        if kk is None or list(blocks) != [0] or type(self).evaluate is not _RayFitProblem.evaluate:
            return None
        return {"kind": kk[0], "unrestricted": kk[1], "n_params": self.n_global,
                "field": np.array(self.model.field(), dtype=np.float64),
                "X": np.asarray(self.d, dtype=np.float64), "q": np.asarray(self.q, dtype=np.float64),
                "sizes": np.array([len(self.d)], np.int64)}


def _same_point(g, h, rtol=1e-8):
    """Parameter vectors equal to ``rtol`` relative, element by element (exactly where 0)."""
    return bool(np.all(np.abs(g - h) <= rtol * np.maximum(np.abs(g), np.abs(h))))


def fit_model_to_rays(cls, image_size, pixels, dirs, *, centre, focal, config=None, fixed=(),
                      good_px=None):
    """Fit model ``cls`` to pixels and their unit rays; returns ``(model, rms_px)``.

    The start is :func:`start_values` (focal parameters at their declared multiple of
    ``focal``, e.g. ``1 + ξ`` for the unified model); several multiples of ``focal`` are tried
    besides, as the linear initialisation's near-axis focal may be off on strong distortion.
    ``good_px``: the first start whose fit reaches this RMS is returned (a caller that only
    needs a fit that good, e.g. an exact one, does not pay for the other starts)."""
    if hasattr(cls, "fit_rays"):
        m = cls.fit_rays(pixels, dirs, image_size)
        r = m.project(dirs) - pixels
        return m, float(np.sqrt(np.nanmean(np.sum(r ** 2, 1))))
    from ..solver import solve
    best = None
    seen = []
    for fs in (1.0, 0.7, 1.5, 2.2, 3.0):
        try:
            m, p0 = _start_params(cls, image_size, centre, focal * fs, config)
            m = m.with_params(p0)
        except (ValueError, TypeError):
            continue
        q0 = m.project(dirs)
        ok = np.all(np.isfinite(q0), axis=1)
        if ok.sum() < max(10, m.n_params):
            continue
        free = np.array([n not in fixed for n in m.names()])
        lo, hi = m.bounds()
        core = np.array([s.role in _CORE_ROLES for s in m.specs()]) & free
        theta = np.degrees(np.arccos(np.clip(dirs[:, 2], -1, 1)))
        g = m.params.copy()
        sol = None
        try:
            # centre and focal on the central rays first (distortion is weak near the axis at
            # any FOV), then all parameters on the rays the current fit already explains
            # roughly, growing the set until it holds every ray (a pinhole start on a 180°
            # lens would otherwise be dominated by the rays near 90°; widening by fixed angle
            # bands would let the distortion overfit a narrow band and extrapolate wildly)
            diag = float(np.hypot(*image_size))
            lim0 = max(30.0, float(np.percentile(theta[ok], 40)))
            sel = ok & (theta <= lim0)
            if sel.sum() >= 20 and core.any():
                mm = m.with_params(g)
                okk = sel & np.all(np.isfinite(mm.project(dirs)), axis=1)
                sol = solve(_RayFitProblem(mm, dirs[okk], pixels[okk]), g, None, free=core,
                            bounds=(lo, hi), loss="linear", reject=False, sigma_known=False,
                            covariance=False, max_iter=60)
                g = sol.g
            # the rest of this start is a deterministic function of g: a start whose centre /
            # focal stage converged to the point of an earlier start (the focal is free there,
            # so it usually does) would repeat that start's work and reach its result
            if any(_same_point(g, h) for h in seen):
                continue
            seen.append(g.copy())
            prev = -1
            for _ in range(5):
                mm = m.with_params(g)
                e = np.linalg.norm(mm.project(dirs) - pixels, axis=1)
                fin = ok & np.isfinite(e)
                if fin.sum() < max(10, m.n_params):
                    break
                thr = max(0.02 * diag, 5.0 * float(np.median(e[fin])))
                okk = fin & (e <= thr)
                if okk.sum() <= prev:
                    break
                sol = solve(_RayFitProblem(mm, dirs[okk], pixels[okk]), g, None, free=free,
                            bounds=(lo, hi), loss="linear", reject=False, sigma_known=False,
                            covariance=False, max_iter=60)
                g = sol.g
                prev = int(okk.sum())
                if okk.sum() == fin.sum():
                    break
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            continue
        if sol is None:
            continue
        mm = m.with_params(sol.g)
        r = mm.project(dirs) - pixels
        n_ok = np.all(np.isfinite(r), axis=1)
        if n_ok.sum() < 0.5 * len(r):
            continue
        rms = float(np.sqrt(np.mean(np.sum(r[n_ok] ** 2, 1)))) * (len(r) / n_ok.sum())
        if best is None or rms < best[1]:
            best = (mm, rms)
        if good_px is not None and rms <= good_px:
            break
    if best is None:
        raise DegenerateError(f"model {cls.kind!r} cannot represent the initial rays "
                              f"(no start converged); it may not suit this camera's field of view")
    return best
