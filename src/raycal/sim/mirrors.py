"""Ray-traced catadioptric cameras: a quadric mirror in front of a pinhole or fisheye camera.

Registered as ``catadioptric``. The model has no estimated parameters; the whole geometry lives
in ``config`` (so it saves as a model file and loads back bit-exactly):

``camera``
    The inner (dioptric) camera: ``{"kind": "pinhole" | "equidistant", "fx", "fy", "cx", "cy"}``
    in pixels. Pinhole: ``d = ((x − cx)/fx, (y − cy)/fy, 1)``. Equidistant fisheye:
    ``(a, b) = ((x − cx)/fx, (y − cy)/fy)``, ``θ = √(a² + b²)`` (radians, ``θ < π``),
    ``d = (sin θ · a/θ, sin θ · b/θ, cos θ)``.
``mirror``
    ``{"type": ..., ...}`` in metres, in the *mirror frame*: symmetry axis ``z``, vertex (or
    cone tip) at the origin, the mirror bulging towards ``−z`` where the camera sits, i.e. the
    reflecting surface is ``z = g(r) ≥ 0`` with ``g(0) = 0`` and ``g`` increasing:

    * ``hyperboloid`` (``a``, ``b``): ``(z + a)²/a² − r²/b² = 1``, sheet ``z > −a``; foci on the
      axis at ``z = −a ± c`` with ``c = √(a² + b²)``: the inner (mirror) focus ``F1 = (0, 0, c − a)``
      and the outer one ``F2 = (0, 0, −a − c)`` (000 (3.2.16)–(3.2.17), shifted to the vertex).
    * ``paraboloid`` (``f``): ``z = r²/(4 f)``, focus ``(0, 0, f)`` (000 (3.2.15)).
    * ``cone`` (``half_angle`` in degrees, the thesis's opening angle α is twice it):
      ``r = z tan(half_angle)``, ``z ≥ 0``. The ray through the tip itself has no normal and is
      NaN (the mapping is discontinuous there, 000 L1837).
    * ``sphere`` (``radius``): ``r² + (z − R)² = R²``, front hemisphere ``z ≤ R``.

    Optional ``rim_radius`` (m): the mirror ends at this distance from its axis.
``mirror_pose``
    ``{"rvec": [3], "tvec": [3]}``: ``X_cam = R(rvec) X_mirror + tvec``. Aligned setups have
    ``rvec = 0`` and ``tvec = (0, 0, D)``; any other value is an arbitrary misalignment.
``mask``
    Optional occlusion mask in pixels, ``{"centre": [x, y], "inner_radius": r0,
    "outer_radius": r1}``: pixels closer than ``r0`` (the camera's own image) or further than
    ``r1`` (outside the lens's circle) have no ray (NaN), 000 §4.2.1.4.
``origin``
    A 3-vector (m) in the inner camera's frame: the point this model uses as its origin. The
    model's frame is the inner camera's frame (x right, y down, z along the inner camera's optical
    axis, i.e. towards the mirror) translated so that ``origin`` becomes ``(0, 0, 0)``. Default
    ``(0, 0, 0)``: the inner camera's optical centre (the frame of 000 §4.2.1, where the caustic
    centre of the hypercatadioptric camera is ``(0, 0, 51.28)`` mm). A central setup (hyperboloid
    with the camera centre at ``F2``) uses ``origin = F1`` so that every ray has ``m = 0``.

Back projection (exact): the inner camera's ray ``o + s d`` is intersected with the quadric
``Xᵀ A X + 2 bᵀ X + c = 0`` (closed-form quadratic, smallest positive root on the valid sheet and
inside the rim), the normal is ``n ∝ A X + b`` and the reflected direction is
``r = d − 2 (d · n) n`` (|n| = 1). The line leaves the mirror point ``X`` along ``r``.

Forward projection (exact to round-off): Gauss–Newton on the pixel ``q`` of the residual
``e(q) = r(q) × u(q)``, ``u = (P − X(q))/|P − X(q)|`` (zero iff the reflected ray passes through
``P`` on its forward side), with forward-difference Jacobians of the exact back projection (they only steer; the
solution is where the exact residual vanishes) and Levenberg damping. Starts come from a table of back-projected rays on a coarse pixel grid: the
``n_starts`` grid pixels whose rays point most nearly at ``P`` (further starts only for points
the previous ones did not solve; points whose nearest table ray is more than four local grid
spacings + 0.05 rad away are outside the field of view and skipped). The best converged solution
wins; a point is NaN if no start converges (``|e| < 1e-12``) with ``(P − X) · r > 0``.

Jacobians (``jacobians=True``): back projection by central differences of the exact map (step
1e-3 px, accurate to ~1e-9 relative); forward projection by the implicit-function theorem,
``∂q/∂P = −J_q⁺ ∂e/∂P`` with ``∂e/∂P = [r]× (I − u uᵀ)/|P − X|``. There are no parameters.
"""
from __future__ import annotations

import numpy as np

from ..geometry import so3
from ..models.base import CameraModel, as_pixels, as_points
from ..models.registry import register


def _hyperboloid_foci(a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    c = float(np.hypot(a, b))
    return np.array([0.0, 0.0, c - a]), np.array([0.0, 0.0, -a - c])


@register("catadioptric")
class Catadioptric(CameraModel):
    """A ray-traced catadioptric camera; see the module docstring."""

    central = False
    estimable = False          # a simulator: ground truth, never fitted
    params_spec = ()

    @classmethod
    def default_config(cls) -> dict:
        return {
            "camera": {"kind": "pinhole", "fx": 1200.0, "fy": 1200.0, "cx": 512.0, "cy": 384.0},
            "mirror": {"type": "hyperboloid", "a": 0.0125, "b": float(np.sqrt(0.02 ** 2 - 0.0125 ** 2))},
            "mirror_pose": {"rvec": [0.0, 0.0, 0.0], "tvec": [0.0, 0.0, 0.0525]},
            "mask": None,
            "origin": [0.0, 0.0, 0.0],
            "grid": [64, 48],
            "n_starts": 3,
        }

    # -- geometry ----------------------------------------------------------------------------
    def _configure(self) -> None:
        cam = self.config["camera"]
        if cam.get("kind") not in ("pinhole", "equidistant"):
            raise ValueError(f"catadioptric: camera.kind must be 'pinhole' or 'equidistant', got {cam.get('kind')!r}")
        self._K = np.array([cam["fx"], cam["fy"], cam["cx"], cam["cy"]], dtype=np.float64)
        m = self.config["mirror"]
        t = m.get("type")
        A = np.zeros((3, 3))
        b = np.zeros(3)
        if t == "hyperboloid":
            a, bb = float(m["a"]), float(m["b"])
            # (z + a)²/a² − (x² + y²)/b² − 1 = 0
            A = np.diag([-1.0 / bb ** 2, -1.0 / bb ** 2, 1.0 / a ** 2])
            b = np.array([0.0, 0.0, 1.0 / a])
            c = 0.0
            self._sheet = lambda X, a=a: X[..., 2] > -a
        elif t == "paraboloid":
            f = float(m["f"])
            A = np.diag([1.0, 1.0, 0.0])
            b = np.array([0.0, 0.0, -2.0 * f])
            c = 0.0
            self._sheet = lambda X: np.ones(X.shape[:-1], bool)
        elif t == "cone":
            ta = np.tan(np.radians(float(m["half_angle"])))
            A = np.diag([1.0, 1.0, -ta ** 2])
            c = 0.0
            self._sheet = lambda X: X[..., 2] >= 0.0
        elif t == "sphere":
            R = float(m["radius"])
            A = np.eye(3)
            b = np.array([0.0, 0.0, -R])
            c = 0.0
            self._sheet = lambda X, R=R: X[..., 2] <= R
        else:
            raise ValueError(f"catadioptric: mirror.type must be hyperboloid, paraboloid, cone or sphere, got {t!r}")
        self._A, self._b, self._c = A, b, c
        self._rim = m.get("rim_radius")
        pose = self.config["mirror_pose"]
        self._R = so3.exp(np.asarray(pose["rvec"], dtype=np.float64))
        self._t = np.asarray(pose["tvec"], dtype=np.float64)
        self._origin = np.asarray(self.config["origin"], dtype=np.float64)
        self._table = None
        # central iff a hyperboloid with the inner camera's centre at its outer focus F2
        central = False
        if t == "hyperboloid":
            F1, F2 = _hyperboloid_foci(float(m["a"]), float(m["b"]))
            C_mir = self._R.T @ (np.zeros(3) - self._t)
            central = bool(np.linalg.norm(C_mir - F2) < 1e-12)
        self.central = central

    def viewpoint(self) -> np.ndarray | None:
        """For a central setup, the single effective viewpoint (mirror focus ``F1``) in the
        model frame; ``None`` otherwise."""
        if not self.central:
            return None
        m = self.config["mirror"]
        F1, _ = _hyperboloid_foci(float(m["a"]), float(m["b"]))
        return self._R @ F1 + self._t - self._origin

    def caustic_centre(self, step: float = 2.0) -> np.ndarray:
        """The caustic centre (000 L1680, L1756): the least-squares point closest to the rays of
        all valid pixels on a grid of ``step`` px (model frame, metres)."""
        w, h = self.image_size
        x, y = np.meshgrid(np.arange(0, w, float(step)), np.arange(0, h, float(step)))
        L = self.backproject(np.stack([x.ravel(), y.ravel()], -1))
        L = L[np.all(np.isfinite(L), -1)]
        from ..geometry.plucker import closest_point
        return closest_point(L)

    def _inner_rays(self, q: np.ndarray) -> np.ndarray:
        fx, fy, cx, cy = self._K
        a = (q[:, 0] - cx) / fx
        b = (q[:, 1] - cy) / fy
        if self.config["camera"]["kind"] == "pinhole":
            d = np.stack([a, b, np.ones_like(a)], -1)
        else:
            th = np.hypot(a, b)
            with np.errstate(invalid="ignore", divide="ignore"):
                s = np.where(th > 1e-12, np.sin(th) / np.where(th > 0, th, 1.0), 1.0)
            d = np.stack([s * a, s * b, np.cos(th)], -1)
            d[th >= np.pi] = np.nan
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def _inner_project(self, D: np.ndarray) -> np.ndarray:
        """Inner camera: camera-frame directions/points → pixels (NaN behind a pinhole)."""
        fx, fy, cx, cy = self._K
        if self.config["camera"]["kind"] == "pinhole":
            with np.errstate(invalid="ignore", divide="ignore"):
                z = np.where(D[:, 2] > 0, D[:, 2], np.nan)
                return np.stack([fx * D[:, 0] / z + cx, fy * D[:, 1] / z + cy], -1)
        rxy = np.hypot(D[:, 0], D[:, 1])
        th = np.arctan2(rxy, D[:, 2])
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(rxy > 0, th / np.where(rxy > 0, rxy, 1.0), 1.0 / np.maximum(D[:, 2], 1e-300))
        return np.stack([fx * s * D[:, 0] + cx, fy * s * D[:, 1] + cy], -1)

    def _trace(self, q: np.ndarray):
        """Unmasked exact trace: pixels ``(N, 2)`` → mirror points ``X`` and reflected unit
        directions ``r``, both ``(N, 3)`` in the inner camera's frame (NaN where no hit)."""
        d_cam = self._inner_rays(q)
        R, t = self._R, self._t
        o = -(R.T @ t)                                  # camera centre in the mirror frame
        d = d_cam @ R                                   # Rᵀ d  (row vectors)
        A, b, c = self._A, self._b, self._c
        Ad = d @ A
        qa = np.sum(Ad * d, -1)
        qb = np.sum(Ad * o, -1) + d @ b                 # half the linear coefficient
        qc = float(o @ A @ o + 2 * b @ o + c)
        with np.errstate(invalid="ignore", divide="ignore"):
            disc = qb * qb - qa * qc
            sq = np.sqrt(disc)
            lin = np.abs(qa) < 1e-14 * np.maximum(1.0, np.abs(qb))
            # numerically stable roots of qa s² + 2 qb s + qc = 0
            qq = -(qb + np.copysign(sq, qb))
            s1 = np.where(lin, -qc / (2 * qb), qq / qa)
            s2 = np.where(lin, np.nan, qc / qq)
        best = np.full(len(q), np.inf)
        for s in (s1, s2):
            X = o + s[:, None] * d
            ok = np.isfinite(s) & (s > 1e-12) & self._sheet(X)
            if self._rim is not None:
                ok &= np.hypot(X[:, 0], X[:, 1]) <= float(self._rim)
            best = np.where(ok & (s < best), s, best)
        best[~np.isfinite(best)] = np.nan
        X = o + best[:, None] * d
        # polish the root with Newton steps on Q(o + s d) evaluated at the hit point itself:
        # near-double roots (rays grazing a cone tip) lose ~half the digits in the closed form
        for _ in range(2):
            g = X @ A + b
            Q = np.sum(X * (X @ A), -1) + 2 * (X @ b) + c
            dQ = 2 * np.sum(d * g, -1)
            with np.errstate(invalid="ignore", divide="ignore"):
                ds = np.where(np.abs(dQ) > 0, Q / dQ, 0.0)
            ds = np.where(np.abs(ds) < 1e-9, ds, 0.0)      # a polish, never a jump to the other root
            best = best - ds
            X = o + best[:, None] * d
        n = X @ A + b
        with np.errstate(invalid="ignore", divide="ignore"):     # NaN where no hit / cone tip
            n = n / np.linalg.norm(n, axis=-1, keepdims=True)
            r = d - 2 * np.sum(d * n, -1, keepdims=True) * n
            Xc = X @ R.T + t
            rc = r @ R.T
            rc = rc / np.linalg.norm(rc, axis=-1, keepdims=True)
        return Xc, rc

    def _masked(self, q: np.ndarray) -> np.ndarray:
        """True where the occlusion mask removes the pixel (or it lies outside the image)."""
        bad = ~self.in_image(q)
        mk = self.config.get("mask")
        if mk:
            cx, cy = mk.get("centre", [self._K[2], self._K[3]])
            rho = np.hypot(q[:, 0] - cx, q[:, 1] - cy)
            if mk.get("inner_radius") is not None:
                bad |= rho < float(mk["inner_radius"])
            if mk.get("outer_radius") is not None:
                bad |= rho > float(mk["outer_radius"])
        return bad

    # -- back projection ---------------------------------------------------------------------
    def _lines(self, q: np.ndarray, masked: bool = True) -> np.ndarray:
        X, r = self._trace(q)
        X = X - self._origin
        L = np.concatenate([r, np.cross(X, r)], -1)
        if masked:
            L[self._masked(q)] = np.nan
        return L

    def backproject(self, pixels, jacobians: bool = False):
        q, shape = as_pixels(pixels)
        L = self._lines(q)
        if not jacobians:
            return L.reshape(shape + (6,))
        h = 1e-3
        J = np.empty((len(q), 6, 2))
        for k in range(2):
            e = np.zeros(2); e[k] = h
            J[:, :, k] = (self._lines(q + e, False) - self._lines(q - e, False)) / (2 * h)
        J[~np.all(np.isfinite(L), -1)] = np.nan
        return L.reshape(shape + (6,)), J.reshape(shape + (6, 2)), np.zeros(shape + (6, 0))

    # -- forward projection ------------------------------------------------------------------
    def _start_table(self):
        if self._table is None:
            w, h = self.image_size
            gx, gy = self.config["grid"]
            x, y = np.meshgrid(np.linspace(-0.5, w - 0.5, gx), np.linspace(-0.5, h - 0.5, gy))
            q = np.stack([x.ravel(), y.ravel()], -1)
            X, r = self._trace(q)
            ok = np.all(np.isfinite(r), -1) & ~self._masked(q)
            # local angular spacing of the table: the largest angle to a valid grid neighbour
            R3 = np.where(ok[:, None], r, np.nan).reshape(gy, gx, 3)
            sp = np.zeros((gy, gx))
            for sl_a, sl_b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                               ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
                c = np.arccos(np.clip(np.sum(R3[sl_a] * R3[sl_b], -1), -1, 1))
                c = np.nan_to_num(c, nan=0.0)
                sp[sl_a] = np.maximum(sp[sl_a], c)
                sp[sl_b] = np.maximum(sp[sl_b], c)
            from scipy.spatial import cKDTree
            from ..geometry.plucker import closest_point
            Lt = np.concatenate([r[ok], np.cross(X[ok], r[ok])], -1)
            C = closest_point(Lt) if ok.sum() >= 2 else np.zeros(3)
            self._table = (q[ok], X[ok], r[ok], sp.ravel()[ok], cKDTree(r[ok]), C)
        return self._table

    def _residual(self, q, P):
        X, r = self._trace(q)
        v = P - X
        nv = np.linalg.norm(v, axis=-1, keepdims=True)
        u = v / nv
        return np.cross(r, u), X, r, u, nv[:, 0]

    def _solve(self, q0, P, iters=40):
        """Damped Gauss–Newton from starts ``q0`` for points ``P`` (both ``(N, ·)``)."""
        q = q0.copy()
        lam = np.full(len(q), 1e-6)
        e, _, r, u, _ = self._residual(q, P)
        cost = np.sum(e * e, -1)
        cost[~np.isfinite(cost)] = np.inf
        h = 1e-4
        active = np.isfinite(cost)
        w, hh = self.image_size
        far = 0.25 * max(w, hh)
        for it in range(iters):
            if it >= 12:
                # hopeless: still far from a solution after 12 steps (a converging point is at
                # round-off by now), or wandering far outside the image
                out = ((q[:, 0] < -far) | (q[:, 0] > w + far) | (q[:, 1] < -far) | (q[:, 1] > hh + far))
                active &= ~((cost > 1e-8) | out)
            if not active.any():
                break
            idx = np.nonzero(active)[0]
            qa, Pa = q[idx], P[idx]
            ea = e[idx]
            J = np.empty((len(idx), 3, 2))
            for k in range(2):           # forward differences: the Jacobian only steers
                dq = np.zeros(2); dq[k] = h
                J[:, :, k] = (self._residual(qa + dq, Pa)[0] - ea) / h
            JtJ = np.einsum("nki,nkj->nij", J, J)
            g = np.einsum("nki,nk->ni", J, ea)
            # scale-aware damping (Levenberg–Marquardt on the diagonal)
            D = JtJ + lam[idx, None, None] * np.eye(2) * (np.trace(JtJ, axis1=1, axis2=2)[:, None, None] + 1e-300)
            with np.errstate(invalid="ignore"):
                try:
                    step = -np.linalg.solve(D, g[..., None])[..., 0]
                except np.linalg.LinAlgError:
                    step = np.full_like(qa, np.nan)
            bad = ~np.all(np.isfinite(step), -1)
            step[bad] = 0.0
            # limit steps to 50 px
            ns = np.linalg.norm(step, axis=-1, keepdims=True)
            step = np.where(ns > 50, step * 50 / np.maximum(ns, 1e-300), step)
            qn = qa + step
            en = self._residual(qn, Pa)[0]
            cn = np.sum(en * en, -1)
            cn[~np.isfinite(cn)] = np.inf
            better = cn <= cost[idx]
            ib = idx[better]
            q[ib] = qn[better]
            e[ib] = en[better]
            stepsz = np.linalg.norm(step, axis=-1)
            cost[ib] = cn[better]
            lam[ib] = np.maximum(lam[ib] * 0.1, 1e-12)
            lam[idx[~better]] *= 10.0
            # converged: a tiny step, or no further decrease at the round-off floor of the
            # residual (|e| < 1e-12 rad); failed: the damping ran away
            done = ((better & (stepsz < 1e-11)) | (cost[idx] < 1e-30) | (~better & (cost[idx] < 1e-24))
                    | (lam[idx] > 1e8) | bad)
            active[idx[done]] = False
        return q, cost

    def project(self, points, jacobians: bool = False):
        P, shape = as_points(points)
        Pc = P + self._origin                       # model frame → inner camera frame
        uv = np.full((len(P), 2), np.nan)
        fin = np.all(np.isfinite(Pc), -1)
        if fin.any():
            qt, Xt, rt, spt, tree, C = self._start_table()
            Pf = Pc[fin]
            n_st = int(self.config["n_starts"])
            # candidate starts: the table rays nearest in direction to P as seen from the
            # table's caustic centre C (k-d tree), then ranked by their exact angle to P as seen
            # from their own mirror points
            k = min(max(8, 2 * n_st), len(qt))
            U = Pf - C
            U /= np.linalg.norm(U, axis=-1, keepdims=True)
            _, cand = tree.query(U, k=k)
            cand = np.asarray(cand).reshape(len(Pf), k)
            V = Pf[:, None, :] - Xt[cand]
            V /= np.linalg.norm(V, axis=-1, keepdims=True)
            cosang = np.einsum("nkj,nkj->nk", V, rt[cand])
            order = np.argsort(-cosang, axis=1)[:, :n_st]
            starts = np.take_along_axis(cand, order, 1)
            if starts.shape[1] < n_st:
                starts = np.concatenate([starts, np.repeat(starts[:, :1], n_st - starts.shape[1], 1)], 1)
            best_cos = np.take_along_axis(cosang, order[:, :1], 1)[:, 0]
            best_q = np.full((len(Pf), 2), np.nan)
            best_c = np.full(len(Pf), np.inf)
            # points far outside the field of view (no table ray within a few grid spacings,
            # plus a parallax margin for near points) cannot converge: skip them
            ang = np.arccos(np.clip(best_cos, -1, 1))
            todo = ang < 4.0 * spt[starts[:, 0]] + 0.05
            for j in range(n_st):
                idx = np.nonzero(todo & ~(best_c < 1e-28))[0]
                if len(idx) == 0:
                    break
                q, c = self._solve(qt[starts[idx, j]], Pf[idx])
                _, X, r, u, _ = self._residual(q, Pf[idx])
                fwd = np.sum((Pf[idx] - X) * r, -1) > 0
                ok = fwd & (c < 1e-24) & (c < best_c[idx])
                best_q[idx[ok]] = q[ok]
                best_c[idx[ok]] = c[ok]
            best_q[self._masked(best_q) | ~np.isfinite(best_c)] = np.nan
            uv[fin] = best_q
        if not jacobians:
            return uv.reshape(shape + (2,))
        JP = np.full((len(P), 2, 3), np.nan)
        ok = np.all(np.isfinite(uv), -1)
        if ok.any():
            q, Pk = uv[ok], Pc[ok]
            h = 1e-3
            J = np.empty((len(q), 3, 2))
            for k in range(2):
                dq = np.zeros(2); dq[k] = h
                J[:, :, k] = (self._residual(q + dq, Pk)[0] - self._residual(q - dq, Pk)[0]) / (2 * h)
            _, X, r, u, nv = self._residual(q, Pk)
            Pu = (np.eye(3) - u[:, :, None] * u[:, None, :]) / nv[:, None, None]
            dedP = so3.skew(r) @ Pu
            JP[ok] = -np.linalg.pinv(J) @ dedP
        return uv.reshape(shape + (2,)), JP.reshape(shape + (2, 3)), np.zeros(shape + (2, 0))

    def valid_region(self):
        return None

    def __repr__(self) -> str:
        m = self.config["mirror"]
        return (f"<catadioptric {self.image_size[0]}x{self.image_size[1]} {m['type']} "
                f"{'central' if self.central else 'non-central'}>")


def hyperbolic(a, b, camera, image_size, *, camera_offset=0.0, rvec=(0, 0, 0), dt=(0, 0, 0),
               mask=None, origin=None, rim_radius=None) -> Catadioptric:
    """A hyperboloidal mirror (mirror-frame semi-axes ``a``, ``b`` in m) with the inner camera on
    the axis at its outer focus ``F2``, moved ``camera_offset`` metres further away from the
    mirror, then misaligned by the extra mirror rotation ``rvec`` and translation ``dt``.
    ``origin`` defaults to ``F1`` for the exactly central setup and to the camera centre
    otherwise."""
    c = float(np.hypot(a, b))
    D = a + c + camera_offset                          # camera-to-vertex distance
    tvec = np.array([0.0, 0.0, D]) + np.asarray(dt, dtype=np.float64)
    mirror = {"type": "hyperboloid", "a": float(a), "b": float(b)}
    if rim_radius is not None:
        mirror["rim_radius"] = float(rim_radius)
    cfg = {"camera": dict(camera), "mirror": mirror,
           "mirror_pose": {"rvec": [float(v) for v in rvec], "tvec": tvec.tolist()},
           "mask": mask, "origin": [0.0, 0.0, 0.0]}
    m = Catadioptric((), image_size, config=cfg)
    if origin is None and m.central:
        origin = (m._R @ np.array([0.0, 0.0, c - a]) + m._t).tolist()
    if origin is not None:
        cfg["origin"] = [float(v) for v in origin]
        m = Catadioptric((), image_size, config=cfg)
    return m


def mirror_camera(mirror: dict, camera: dict, image_size, distance: float, *, rvec=(0, 0, 0),
                  dt=(0, 0, 0), mask=None, origin=(0.0, 0.0, 0.0)) -> Catadioptric:
    """Any mirror with its vertex/tip ``distance`` metres in front of the inner camera on its
    optical axis, optionally misaligned by ``rvec`` (mirror rotation) and ``dt``."""
    tvec = np.array([0.0, 0.0, distance]) + np.asarray(dt, dtype=np.float64)
    cfg = {"camera": dict(camera), "mirror": dict(mirror),
           "mirror_pose": {"rvec": [float(v) for v in rvec], "tvec": tvec.tolist()},
           "mask": mask, "origin": [float(v) for v in origin]}
    return Catadioptric((), image_size, config=cfg)
