"""``Rectifier``: undistort / rectify images of ANY raycal model with the embeddable C++ runtime.

    rect = raycal.Rectifier(model)                 # pinhole target view, prepared once
    out = rect(image)                              # uint8 / uint16, (H, W) or (H, W, C)
    rect(image, out=buf)                           # into a reused buffer (video loops)
    mapx, mapy = rect.maps()                       # float32 maps for cv2.remap

Preparation: the target view gives every output pixel ``(x, y)`` a ray ``d(x, y)`` (camera frame,
optionally rotated by ``R``); the exact source position is ``model.project(d)``. The map's
offset field ``F(x, y) = model.project(d(x, y)) − (x, y)`` is fitted by separable free-function
tables (``raycal.tables``: truncated SVD, the optimal rank-n separable
approximation), choosing the degree ``n`` and step ``s`` of least memory whose maximum error
against the exact map over a dense check grid is within ``threshold_px`` (001 L1455). The steps
tried include 12, 6 and 3 between the powers of two: a map that needs step 4 at step 8's
accuracy floor often meets the threshold at step 6 with less memory, and then costs the runtime
half the table work per frame. The C++
runtime then computes the map on the fly from the tables while it interpolates (bilinear), so the
memory is the tables (tens of KB) instead of a full map (MB). Output pixels whose ray the model
cannot project are excluded with per-row valid spans.

Target views (``view``):

* ``"pinhole"`` — ``d = ((x − c_x)/f, (y − c_y)/f, 1)``. ``focal``: a number (px), or
  ``"center"`` (default: the model's own local focal length on the optical axis, so the centre of
  the image keeps its scale), ``"crop"`` (the largest view whose every pixel is valid, like
  ``alpha = 0`` of ``cv2.getOptimalNewCameraMatrix``) or ``"all"`` (every source pixel inside
  the output, ``alpha = 1``; only for fields of view below 180°).
* ``"cylindrical"`` — x ↔ azimuth ``θ = (x − c_x)/f``, y ↔ height ``h = (y − c_y)/f``:
  ``d = (sin θ, h, cos θ)``; for wide horizontal fields of view.
* ``"equirectangular"`` — x ↔ longitude ``λ``, y ↔ latitude ``φ`` (radians = (pixel − c)/f):
  ``d = (cos φ sin λ, sin φ, cos φ cos λ)``; for any field of view, including > 180°.

For the wide views the default ``focal`` maps the model's horizontal field of view (measured on
the image border) onto the output width.
"""
from __future__ import annotations

import math

import numpy as np

from ..tables import check_grid, fill_missing, fit_separable, n_nodes, node_coords, table7_2_bytes, top_svd
from ..errors import InputError, NotBuiltError

VIEWS = ("pinhole", "cylindrical", "equirectangular")


def _runtime():
    try:
        from ..core import _runtime
    except ImportError:
        raise NotBuiltError("the C++ runtime (raycal.core._runtime) is not built; run tools/dev-build "
                            "or install raycal") from None
    return _runtime


def _boundary_pixels(w, h, n=64):
    t = np.linspace(0, 1, n)
    xs, ys = -0.5 + t * w, -0.5 + t * h
    return np.concatenate([np.stack([xs, np.full(n, -0.5)], 1), np.stack([xs, np.full(n, h - 0.5)], 1),
                           np.stack([np.full(n, -0.5), ys], 1), np.stack([np.full(n, w - 0.5), ys], 1)])


def _valid_directions(model, pixels):
    L = model.backproject(pixels)
    ok = np.all(np.isfinite(L), 1)
    return L[ok, :3]


def reference_remap(image, mapx, mapy, fill=0):
    """Float64 bilinear remap with the runtime's border rule (source positions outside
    ``[0, W−1] × [0, H−1]`` or non-finite → ``fill``); returns float64 (unrounded)."""
    img = np.asarray(image, dtype=np.float64)
    H, W = img.shape[:2]
    mx, my = np.asarray(mapx, np.float64), np.asarray(mapy, np.float64)
    ok = np.isfinite(mx) & np.isfinite(my) & (mx >= 0) & (my >= 0) & (mx <= W - 1) & (my <= H - 1)
    x = np.where(ok, mx, 0.0)
    y = np.where(ok, my, 0.0)
    ix = np.minimum(np.floor(x).astype(int), W - 2)
    iy = np.minimum(np.floor(y).astype(int), H - 2)
    fx, fy = x - ix, y - iy
    if img.ndim == 3:
        fx, fy, okc = fx[..., None], fy[..., None], ok[..., None]
    else:
        okc = ok
    a, b = img[iy, ix], img[iy, ix + 1]
    c, d = img[iy + 1, ix], img[iy + 1, ix + 1]
    out = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy
    return np.where(okc, out, float(fill))


class Rectifier:
    """Prepared rectification of one model into one target view (see the module doc)."""

    def __init__(self, model, view="pinhole", size=None, focal="center", center=None, R=None,
                 threshold_px=0.02, n=None, step=None, degrees=(2, 4, 6, 8, 12, 16, 24, 32),
                 steps=(16, 12, 8, 6, 4, 3, 2), threads=1, fill=0, distance=10.0):
        if view not in VIEWS:
            raise InputError(f"unknown target view {view!r}; choose one of {', '.join(VIEWS)}")
        self.model = model
        self.view = view
        self.source_size = tuple(int(v) for v in model.image_size)
        w, h = (self.source_size if size is None else (int(size[0]), int(size[1])))
        if w < 2 or h < 2:
            raise InputError(f"output size {w}x{h} is too small")
        self.size = (w, h)
        self.center = ((w - 1) / 2.0, (h - 1) / 2.0) if center is None else tuple(map(float, center))
        self.R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64).reshape(3, 3)
        self.distance = float(distance)
        self.threads = int(threads)
        self.fill = int(fill)
        self.focal = self._choose_focal(focal)
        self._prepare(threshold_px, n, step, degrees, steps)

    # -- target view ---------------------------------------------------------------------------
    def rays(self, pixels) -> np.ndarray:
        """Camera-frame directions ``(N, 3)`` of output pixels ``(N, 2)``."""
        q = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        a = (q[:, 0] - self.center[0]) / self.focal
        b = (q[:, 1] - self.center[1]) / self.focal
        if self.view == "pinhole":
            d = np.stack([a, b, np.ones_like(a)], 1)
        elif self.view == "cylindrical":
            d = np.stack([np.sin(a), b, np.cos(a)], 1)
        else:
            d = np.stack([np.cos(b) * np.sin(a), np.sin(b), np.cos(b) * np.cos(a)], 1)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        return d @ self.R.T

    def exact_map(self, pixels) -> np.ndarray:
        """The exact source positions ``(N, 2)`` (float64, NaN where the model cannot project
        the ray) of output pixels ``(N, 2)``."""
        d = self.rays(pixels)
        P = d * self.distance
        if not getattr(self.model, "central", True):
            P = d * self.distance       # a point on the ray 10 m out: parallax negligible
        return np.asarray(self.model.project(P), dtype=np.float64).reshape(-1, 2)

    def _choose_focal(self, focal):
        if isinstance(focal, (int, float)) and not isinstance(focal, bool):
            if not focal > 0:
                raise InputError(f"focal length must be positive, got {focal}")
            return float(focal)
        w, h = self.size
        sw, sh = self.source_size
        Rt = self.R.T
        dirs = _valid_directions(self.model, _boundary_pixels(sw, sh)) @ Rt.T
        if self.view == "pinhole":
            if focal == "center":
                P = np.array([[0.0, 0.0, 1.0]]) @ self.R.T
                _, JP, _ = self.model.project(P, jacobians=True)
                f = float(np.mean(np.abs(np.diag(JP[0][:, :2]))))    # Z = 1: ∂u/∂(X/Z) = ∂u/∂X
                if not np.isfinite(f) or f <= 0:
                    raise InputError("the model has no finite focal length on the optical axis; "
                                     "give --focal or use an equirectangular view")
                return f * max(w / sw, h / sh) if (w, h) != (sw, sh) else f
            front = dirs[dirs[:, 2] > 1e-6]
            if len(front) == 0:
                raise InputError("no part of the image border lies in front of the camera; "
                                 "use view='equirectangular'")
            xn, yn = np.abs(front[:, 0] / front[:, 2]), np.abs(front[:, 1] / front[:, 2])
            if focal == "all":
                if len(front) < len(dirs):
                    raise InputError("the field of view reaches 180°; 'all' pixels cannot fit a "
                                     "pinhole view — use 'crop', a focal length, or a wide view")
                return float(min((w / 2) / max(xn.max(), 1e-12), (h / 2) / max(yn.max(), 1e-12)))
            if focal == "crop":
                with np.errstate(divide="ignore"):
                    g = np.minimum((w / 2) / xn, (h / 2) / yn)
                return float(np.max(g[np.isfinite(g)]))
            raise InputError(f"focal must be a number, 'center', 'crop' or 'all', got {focal!r}")
        az = np.abs(np.arctan2(dirs[:, 0], dirs[:, 2]))
        lim = float(np.max(az)) if len(az) else math.pi / 2
        return (w / 2) / max(lim, 1e-6)

    # -- preparation -----------------------------------------------------------------------------
    def _prepare(self, threshold_px, n, step, degrees, steps):
        w, h = self.size
        sw, sh = self.source_size
        spacing = max(1.0, min(w, h) / 240)
        pts = check_grid(w, h, spacing, offset=spacing / 3)
        # plus every pixel of the outermost rows and columns (corners are the hardest)
        bx, by = np.arange(w, dtype=float), np.arange(h, dtype=float)
        pts = np.concatenate([pts, np.stack([bx, np.zeros(w)], 1), np.stack([bx, np.full(w, h - 1.0)], 1),
                              np.stack([np.zeros(h), by], 1), np.stack([np.full(h, w - 1.0), by], 1)])
        exact = self.exact_map(pts)
        proj = np.all(np.isfinite(exact), 1)
        okc = proj & self._inside(exact, 0.0)          # accuracy matters where the source is seen
        ref = exact - pts
        cache = {}

        def nodes(s):
            if s not in cache:
                xs, ys = node_coords(w, s), node_coords(h, s)
                X, Y = np.meshgrid(xs, ys)
                G = np.stack([X.ravel(), Y.ravel()], 1)
                E = self.exact_map(G)
                M = E - G
                F = M.reshape(len(ys), len(xs), 2)
                # nodes the model cannot project do not matter (the spans cut them off): filled
                valid = np.all(np.isfinite(E), 1).reshape(F.shape[:2])
                if not valid.any():
                    raise InputError("the model cannot project any ray of this target view into its "
                                     "image; choose another view or focal length")
                if not valid.all():
                    # fill the don't-care nodes once per step by smooth row/column extrapolation
                    # of the valid ones; every rank then reuses the filled matrix's SVD
                    F = np.stack([fill_missing(F[..., 0], valid), fill_missing(F[..., 1], valid)], -1)
                sv = top_svd(np.hstack([F[..., 0], F[..., 1]]))
                cache[s] = (F, valid, sv)
            return cache[s]

        if n is not None and step is not None:
            cands = [(0, int(n), int(step))]
        else:
            cands = sorted((table7_2_bytes(w, k, s) + n_nodes(h, s) * k * 4, k, s)
                           for k in degrees for s in steps if n_nodes(min(w, h), s) > k)
        best = None
        tried = []
        for _, k, s in cands:
            F, valid, sv = nodes(s)
            t = fit_separable(F[..., 0], F[..., 1], w, h, s, k, "svd", svd=sv)
            e = np.linalg.norm(t(pts[okc]) - ref[okc], axis=1)
            mx = float(np.max(e)) if len(e) else 0.0
            tried.append((k, s, mx))
            if best is None or mx < best[1]:
                best = (t, mx)
            if mx <= threshold_px:
                best = (t, mx)
                break
        self.tables, self.max_error_px = best
        self.threshold_px = float(threshold_px)
        self.threshold_met = bool(best[1] <= threshold_px)
        self.tried = tried
        # valid spans per output row: needed only where the model cannot project some rays
        # (tables are imputed where the source is far outside the image: there the runtime's
        # own bounds test fills, except where the imputed map happens to land inside; the spans
        # cut those rows' pixels off)
        self.spans = None
        if not all(v.all() for _, v, _ in cache.values()) or not proj.all():
            spans = np.zeros((h, 2), np.int32)
            xs = np.arange(w, dtype=np.float64)
            for y0 in range(0, h, 64):
                ys = np.arange(y0, min(h, y0 + 64), dtype=np.float64)
                X, Y = np.meshgrid(xs, ys)
                m = self.exact_map(np.stack([X.ravel(), Y.ravel()], 1)).reshape(len(ys), w, 2)
                good = np.all(np.isfinite(m), -1) & self._inside(m.reshape(-1, 2), 0.5).reshape(len(ys), w)
                for j in range(len(ys)):
                    v = np.flatnonzero(good[j])
                    spans[y0 + j] = (v[0], v[-1] + 1) if len(v) else (0, 0)
            self.spans = spans
        self.valid_fraction = float(okc.mean())

    def _inside(self, src, margin):
        sw, sh = self.source_size
        src = np.asarray(src)
        with np.errstate(invalid="ignore"):
            return ((src[:, 0] >= -margin) & (src[:, 0] <= sw - 1 + margin)
                    & (src[:, 1] >= -margin) & (src[:, 1] <= sh - 1 + margin))

    # -- use ---------------------------------------------------------------------------------------
    def memory(self) -> dict:
        """Bytes the runtime holds: the tables (and the per-row spans if any)."""
        m = self.tables.memory()
        m["spans_bytes"] = 0 if self.spans is None else int(self.spans.nbytes)
        m["total_bytes"] = m["runtime_bytes"] + m["spans_bytes"]
        return m

    def __call__(self, image, threads=None, fill=None, out=None):
        """The rectified image (a new array, or ``out``: a C-contiguous array of the output's shape
        and type, written in place and returned — a video loop then allocates nothing per frame)."""
        img = np.ascontiguousarray(image)
        if img.ndim not in (2, 3):
            raise InputError(f"image must be (H, W) or (H, W, C), got shape {img.shape}")
        H, W = img.shape[:2]
        if (W, H) != self.source_size:
            raise InputError(f"image is {W}x{H}, the model's image is "
                             f"{self.source_size[0]}x{self.source_size[1]}")
        rt = _runtime()
        t = self.tables
        th = self.threads if threads is None else int(threads)
        fl = self.fill if fill is None else int(fill)
        if img.dtype not in (np.uint8, np.uint16):
            raise InputError(f"image type {img.dtype} is not supported; use 8- or 16-bit images")
        if out is not None:
            shape = (self.size[1], self.size[0]) + img.shape[2:]
            if (not isinstance(out, np.ndarray) or out.shape != shape or out.dtype != img.dtype
                    or not out.flags.c_contiguous or not out.flags.writeable):
                raise InputError(f"out must be a writeable C-contiguous {img.dtype} array of shape {shape}")
            if np.may_share_memory(out, img):
                raise InputError("out must not overlap the input image")
        args = (t.lhx, t.lhy, t.lv, self.size[0], self.size[1], t.step, self.spans, fl, th, out)
        return (rt.rectify_u8 if img.dtype == np.uint8 else rt.rectify_u16)(img, *args)

    def maps(self):
        """``(mapx, mapy)`` float32 ``(H_out, W_out)``: the source position of every output pixel
        as the runtime computes it (−1 where the model cannot project), for ``cv2.remap``."""
        t = self.tables
        mx, my = _runtime().dense_maps(t.lhx, t.lhy, t.lv, self.size[0], self.size[1], t.step)
        if self.spans is not None:
            xs = np.arange(self.size[0])[None, :]
            bad = (xs < self.spans[:, :1]) | (xs >= self.spans[:, 1:])
            mx[bad] = -1.0
            my[bad] = -1.0
        return mx, my

    def camera_matrix(self):
        """The pinhole target view's ``K`` (3 × 3); ``None`` for the wide views."""
        if self.view != "pinhole":
            return None
        f = self.focal
        return np.array([[f, 0, self.center[0]], [0, f, self.center[1]], [0, 0, 1.0]])

    def __repr__(self):
        return (f"<Rectifier {self.model.kind} → {self.view} {self.size[0]}x{self.size[1]} f={self.focal:.4g} "
                f"n={self.tables.n} step={self.tables.step} max err {self.max_error_px:.3g} px>")
