"""Photometric rendering of planar calibration targets through any camera model.

``render_target(camera, target, rvec, tvec, ...)`` renders the target posed by
``X_cam = R(rvec) X_obj + tvec`` (CONVENTIONS.md §1) into an 8-bit grey (or raw mosaic) image:

1. Every pixel is split into ``supersample × supersample`` sub-pixel samples at offsets
   ``(i + ½)/s − ½`` (a box filter over the pixel's footprint, centred on the pixel centre).
2. Each sample is back-projected (``camera.backproject``: central or not, ray-traced mirrors
   included) and its line intersected with the target plane ``v · X + v_h = 0`` (``v = R e_z``,
   ``v_h = −v · t``; :func:`raycal.geometry.plucker.intersect_plane`); the hit must lie on the
   forward side of the ray. The object coordinates ``Rᵀ(X − t)`` select the reflectance.
3. The samples are averaged (anti-aliasing), then optional optical blur (Gaussian, σ in px),
   vignetting (gain ``1 − v (ρ/ρ_max)²`` about the image centre, ρ_max the half diagonal),
   sensor noise (Gaussian, σ in grey levels) and an optional colour-filter mosaic
   (``"RGGB"``, ``"BGGR"``, ``"GRBG"``, ``"GBRG"`` Bayer or ``"RCCB"``, with per-channel gains
   of a grey target) are applied, and the image is rounded to uint8.

Appearance (shared with :mod:`raycal.targets`):

* ``chessboard`` (extra ``rows``, ``cols``, ``spacing`` = s): inner corners ``cols × rows``,
  ``(cols+1) × (rows+1)`` squares, corner id 0 at the object origin, the square
  ``x ∈ (−s, 0), y ∈ (−s, 0)`` black, colours alternating, one white square of margin around.
* ``charuco`` (extra ``squares_x``, ``squares_y``, ``square_length``, ``marker_length``,
  ``dictionary``, e.g. ``"DICT_4X4_50"``): exactly as ``cv2.aruco.CharucoBoard.generateImage``
  draws it, the board's outer corner at the object origin, x along ``squares_x``, y down the
  board image; inner corner ``id = r (squares_x − 1) + c`` at ``((c+1) L, (r+1) L)`` (OpenCV's
  ``getChessboardCorners``); one white square of margin around.
* ``circles`` (extra ``rows``, ``cols``, ``spacing``, ``radius``): dark filled circles of radius
  ``radius`` centred at the target points, on white extending ``spacing`` beyond the outer
  circles.
* ``points`` (extra ``radius``): a planar field renders as dark dots on white (margin ``2·radius``);
  a 3-D field (a test stand) is handed to :func:`raycal.sim.stands.render_stand` (dark discs on
  white, each facing the camera or along ``extra["normals"]``; no mosaic/vignetting there).

Outside the target the scene is a uniform grey background; pixels without a ray are black.
``result.ids`` / ``result.pixels`` are the exact images of the visible target points
(``camera.project`` of ``R X + t``): corners, or circle/marker centres (the centre's projection,
not the centroid of the imaged ellipse).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geometry import plucker, so3
from .lattice import corners4, sample_offsets
from .rendered import RenderResult
from .stands import render_stand

BLACK, WHITE, BACKGROUND = 0.12, 0.88, 0.45

MOSAICS = {
    # gains of a grey target through each filter: 2×2 pattern, row-major
    "RGGB": [[0.55, 1.0], [1.0, 0.45]],
    "BGGR": [[0.45, 1.0], [1.0, 0.55]],
    "GRBG": [[1.0, 0.55], [0.45, 1.0]],
    "GBRG": [[1.0, 0.45], [0.55, 1.0]],
    "RCCB": [[0.55, 1.0], [1.0, 0.45]],          # clear pixels ≈ full sensitivity
}


# -- reflectance of the target in its own frame ------------------------------------------------
class _Pattern:
    def __init__(self, target):
        self.kind = target.kind
        ex = target.extra
        self.points = np.asarray(target.points, dtype=np.float64)
        if self.kind == "chessboard":
            self.s = float(ex["spacing"])
            self.cols, self.rows = int(ex["cols"]), int(ex["rows"])
        elif self.kind == "charuco":
            self._init_charuco(ex)
        elif self.kind in ("circles", "points"):
            self.radius = float(ex.get("radius", 0.25 * float(ex.get("spacing", 0.02))))
            margin = float(ex.get("spacing", 4 * self.radius))
            lo = self.points[:, :2].min(0) - self.radius - margin
            hi = self.points[:, :2].max(0) + self.radius + margin
            self.box = (lo, hi)
            from scipy.spatial import cKDTree
            self.tree = cKDTree(self.points[:, :2])
        else:
            raise InputError(f"render: target kind {self.kind!r} cannot be rendered")

    def _init_charuco(self, ex):
        import cv2
        self.sx, self.sy = int(ex["squares_x"]), int(ex["squares_y"])
        self.L = float(ex["square_length"])
        dname = ex.get("dictionary", "DICT_4X4_50")
        dic = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dname) if isinstance(dname, str) else int(dname))
        board = cv2.aruco.CharucoBoard((self.sx, self.sy), self.L, float(ex["marker_length"]), dic)
        self.ppsq = int(ex.get("texture_px_per_square", 120))
        img = board.generateImage((self.sx * self.ppsq, self.sy * self.ppsq), marginSize=0, borderBits=1)
        self.tex = img.astype(np.float64) / 255.0

    def object_box(self):
        """``(x_lo, x_hi, y_lo, y_hi)``: object coordinates outside this box have NaN reflectance
        (background), with a relative slack of 1e-9 for the rounding of the tests below."""
        if self.kind in ("chessboard", "charuco"):
            if self.kind == "chessboard":
                s, lo_u, hi_u, lo_v, hi_v = self.s, -1, self.cols, -1, self.rows
            else:
                s, lo_u, hi_u, lo_v, hi_v = self.L, 0, self.sx, 0, self.sy
            b = np.array([(lo_u - 1) * s, (hi_u + 1) * s, (lo_v - 1) * s, (hi_v + 1) * s])
        else:
            lo, hi = self.box
            b = np.array([lo[0], hi[0], lo[1], hi[1]], dtype=np.float64)
        slack = 1e-9 * max(b[1] - b[0], b[3] - b[2]) + 1e-300
        return b + np.array([-slack, slack, -slack, slack])

    def reflectance(self, x, y, wx=None, wy=None, wr=None):
        """Reflectance at object coordinates; NaN outside the target (→ background).

        ``wx``, ``wy``: the width, in object units, of one sub-sample's footprint across
        edges of constant x and of constant y (from the local image-to-object Jacobian), and
        ``wr`` across a radial edge: edges inside a footprint are box-filtered analytically
        (a linear ramp), so edge positions are not quantised to the sub-sample grid."""
        out = np.full(x.shape, np.nan)
        if self.kind in ("chessboard", "charuco"):
            if self.kind == "chessboard":
                s = self.s
                u, v = x / s, y / s
                lo_u, hi_u, lo_v, hi_v = -1, self.cols, -1, self.rows      # square index range
            else:
                s = self.L
                u, v = x / s, y / s
                lo_u, hi_u, lo_v, hi_v = 0, self.sx, 0, self.sy
            i, j = np.floor(u), np.floor(v)
            board = (u >= lo_u) & (u < hi_u) & (v >= lo_v) & (v < hi_v)
            margin = (u >= lo_u - 1) & (u < hi_u + 1) & (v >= lo_v - 1) & (v < hi_v + 1)
            out = np.where(margin, WHITE, out)
            Su = np.where(i % 2 == 0, 1.0, -1.0)
            Sv = np.where(j % 2 == 0, 1.0, -1.0)
            if wx is not None:
                for S, w_, c, lo, hi in ((Su, wx, u, lo_u, hi_u), (Sv, wy, v, lo_v, hi_v)):
                    wu = w_ / s
                    k = np.rint(c)
                    dl = np.abs(c - k)
                    inner = (k > lo) & (k < hi)               # only edges between squares
                    with np.errstate(invalid="ignore", divide="ignore"):
                        ramp = np.where(inner & (dl < wu / 2), 2 * dl / np.where(wu > 0, wu, 1.0), 1.0)
                    S *= ramp
            P = Su * Sv                                        # +1 on black squares
            val = 0.5 * (WHITE + BLACK) - 0.5 * (WHITE - BLACK) * P
            if self.kind == "charuco":
                # markers (from OpenCV's drawing) inside the white squares, bilinear texture
                white_sq = ((i + j) % 2 != 0)
                n = self.ppsq
                tu = np.clip(u * n - 0.5, 0, self.sx * n - 1.000001)
                tv = np.clip(v * n - 0.5, 0, self.sy * n - 1.000001)
                tu = np.nan_to_num(tu); tv = np.nan_to_num(tv)
                iu, iv = tu.astype(np.int64), tv.astype(np.int64)
                au, av = tu - iu, tv - iv
                T = self.tex
                tex = ((1 - av) * ((1 - au) * T[iv, iu] + au * T[iv, iu + 1])
                       + av * ((1 - au) * T[iv + 1, iu] + au * T[iv + 1, iu + 1]))
                # keep a border of half a marker-margin untouched so corners stay analytic
                fu, fv = u - i, v - j
                inside = (fu > 0.05) & (fu < 0.95) & (fv > 0.05) & (fv < 0.95)
                val = np.where(white_sq & inside, BLACK + (WHITE - BLACK) * tex, val)
            out = np.where(board, val, out)
        else:
            lo, hi = self.box
            inside = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
            out = np.where(inside, WHITE, out)
            xy = np.stack([np.nan_to_num(x, nan=1e9), np.nan_to_num(y, nan=1e9)], -1)
            dist, _ = self.tree.query(xy.reshape(-1, 2))
            dist = dist.reshape(x.shape) - self.radius          # signed distance to the rim
            if wr is not None:
                with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                    f = np.clip(0.5 - dist / np.where(wr > 0, wr, 1e-300), 0.0, 1.0)   # dark fraction
                f = np.where(wr > 0, f, (dist <= 0).astype(float))
            else:
                f = (dist <= 0).astype(float)
            out = np.where(inside, WHITE - (WHITE - BLACK) * f, out)
        return out


def _plane(rvec, tvec):
    R = so3.exp(np.asarray(rvec, dtype=np.float64))
    t = np.asarray(tvec, dtype=np.float64)
    v = R[:, 2]
    return R, t, np.concatenate([v, [-v @ t]])


def visible_points(camera, target, rvec, tvec):
    """Ids and exact pixels of the target points that project into the image."""
    R, t, _ = _plane(rvec, tvec)
    Xc = np.asarray(target.points) @ R.T + t
    uv = camera.project(Xc)
    ok = np.all(np.isfinite(uv), -1) & camera.in_image(uv)
    if ok.any():
        ok[ok] &= camera.valid_pixels(uv[ok])
    return np.asarray(target.ids)[ok].astype(np.int64), uv[ok]


def _hit(L, central, R, t, plane):
    """Object-plane coordinates ``(N, 2)`` of lines ``L`` (central: ``(N, >= 3)``, the
    directions first; NaN: no forward hit)."""
    if central:
        # rays through the origin (m = 0): the same intersection and forward test without the
        # moment terms (v × 0 and the foot point 0 add exact zeros: the same values)
        # (dot products written out: the same sums, in the same order, as np.sum over 3)
        d, v, vh = L[:, :3], plane[:3], plane[3:4]
        den = ((v[0] * d[:, 0] + v[1] * d[:, 1]) + v[2] * d[:, 2])[:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            P = -(d * vh) / den
        P = np.where(np.abs(den) > 1e-15, P, np.nan)
        fwd = ((P[:, 0] * d[:, 0] + P[:, 1] * d[:, 1]) + P[:, 2] * d[:, 2]) > 0
    else:
        P = plucker.intersect_plane(L, plane)
        fwd = np.sum((P - plucker.foot_point(L)) * L[:, :3], -1) > 0
    if len(P) == 1:
        # a single row takes another matrix-product path (last-bit differences): pad to two
        return _hit(np.concatenate([L, L]), central, R, t, plane)[:1]
    Po = (P - t) @ R                                  # Rᵀ (P − t)
    Po[~fwd] = np.nan
    return Po[:, :2]


def _object_coords(camera, q, R, t, plane):
    """Exact object-plane coordinates ``(N, 2)`` of the rays of pixels ``q`` (NaN: no hit)."""
    L = camera.backproject(q)
    return _hit(L, getattr(camera, "central", False), R, t, plane), ~np.all(np.isfinite(L), -1)


def _interpolate(Ol, ss):
    """Sub-sample object coordinates ``(nr·ss, m·ss, 2)`` and their derivatives along image x and
    y (per pixel) by bilinear interpolation in the lattice cells of ``Ol`` ``(nr+1, m+1, 2)``."""
    # the sub-samples sit at the same fractions f_k = (k + ½)/s of every lattice cell, so the
    # bilinear interpolation is separable: first along x, then along y
    f = ((np.arange(ss) + 0.5) / ss)[:, None]
    A0, A1 = Ol[:, :-1, None], Ol[:, 1:, None]               # (nr+1, m, 1, 2)
    Ox = A0 * (1 - f) + A1 * f                                # (nr+1, m, ss, 2)
    Dx = np.broadcast_to(A1 - A0, Ox.shape)                   # ∂/∂q_x along the cell
    fy = f[:, :, None, None]
    O = Ox[:-1, None] * (1 - fy) + Ox[1:, None] * fy          # (nr, ss, m, ss, 2)
    Gx = Dx[:-1, None] * (1 - fy) + Dx[1:, None] * fy
    Gy = np.repeat((Ox[1:] - Ox[:-1])[:, None], ss, axis=1)
    shp = ((Ol.shape[0] - 1) * ss, (Ol.shape[1] - 1) * ss, 2)
    return O.reshape(shp), Gx.reshape(shp), Gy.reshape(shp)


def _shade(pat, O, Gx, Gy, ss, background):
    """Sample values (background outside the target) and the reflectance (NaN outside)."""
    # footprint of one sub-sample (a 1/ss px square) across x- and y-edges, in object units
    wx = (np.abs(Gx[..., 0]) + np.abs(Gy[..., 0])) / ss
    wy = (np.abs(Gx[..., 1]) + np.abs(Gy[..., 1])) / ss
    wr = np.sqrt(np.maximum(wx * wy, 0.0))
    wx, wy, wr = (np.nan_to_num(a, nan=0.0) for a in (wx, wy, wr))
    refl = pat.reflectance(O[..., 0], O[..., 1], wx, wy, wr)
    return np.where(np.isnan(refl), background, refl), refl


def _chunk_full(camera, pat, R, t, plane, y0, y1, w, ss, off, background, exact_rays):
    """Sample values and target flags of pixel rows ``y0 .. y1 − 1``, every lattice cell traced
    (the reference of :func:`_chunk_restricted`, and ``exact_rays``)."""
    lx = np.arange(w + 1) - 0.5
    ly = np.arange(y0, y1 + 1) - 0.5
    LX, LY = np.meshgrid(lx, ly)
    # sub-sample positions of rows y0..y1-1
    sx = (np.arange(w)[:, None] + off[None]).ravel()          # (w*ss,)
    sy = (np.arange(y0, y1)[:, None] + off[None]).ravel()     # (nr*ss,)
    SX, SY = np.meshgrid(sx, sy)
    if exact_rays:
        O, noray = _object_coords(camera, np.stack([SX.ravel(), SY.ravel()], -1), R, t, plane)
        O = O.reshape(SX.shape + (2,))
        noray = noray.reshape(SX.shape)
        # local Jacobian from neighbouring samples (one sub-sample apart)
        Gx = np.gradient(O, axis=1) * ss
        Gy = np.gradient(O, axis=0) * ss
    else:
        Ol, _ = _object_coords(camera, np.stack([LX.ravel(), LY.ravel()], -1), R, t, plane)
        O, Gx, Gy = _interpolate(Ol.reshape(LX.shape + (2,)), ss)
        bad = ~np.all(np.isfinite(O), -1)
        noray = np.zeros(SX.shape, bool)
        if bad.any():
            Oe, nre = _object_coords(camera, np.stack([SX[bad], SY[bad]], -1), R, t, plane)
            O[bad] = Oe
            noray[bad] = nre
            Gx[bad] = 0.0
            Gy[bad] = 0.0
    val, refl = _shade(pat, O, Gx, Gy, ss, background)
    return np.where(noray, 0.0, val), np.isfinite(refl)


def _chunk_restricted(camera, pat, rays, R, t, plane, y0, y1, w, ss, off, background, box, tau):
    """:func:`_chunk_full` with the work restricted to where the target can be seen, the same
    sample values: lattice cells whose four corners hit the plane outside ``box`` (one side of
    it: the convex hull of the corners, so every interpolated sample, is outside) are background
    without interpolation; the other cells with four hits are interpolated in one column range;
    cells with a missing corner are traced exactly sample by sample, except (central camera and
    a :class:`~raycal.sim.lattice.RayLattice`) cells whose ray spread ``kappa`` is below ``tau``,
    which cannot see the target (see the lattice module)."""
    central = bool(getattr(camera, "central", False))
    nr = y1 - y0
    if rays is not None:
        L = rays.lattice_rows(y0, y1)
        nrc = rays.nr_cell[y0:y1]
    else:
        LX, LY = np.meshgrid(np.arange(w + 1) - 0.5, np.arange(y0, y1 + 1) - 0.5)
        L = camera.backproject(np.stack([LX.ravel(), LY.ravel()], -1))
        nrc = None
    Ol = _hit(L, central, R, t, plane).reshape(nr + 1, w + 1, 2)
    fin = np.all(np.isfinite(Ol), -1)
    good = np.logical_and.reduce(corners4(fin))
    with np.errstate(invalid="ignore"):
        X, Y = Ol[..., 0], Ol[..., 1]
        out = (np.logical_and.reduce(corners4(X < box[0])) | np.logical_and.reduce(corners4(X > box[1]))
               | np.logical_and.reduce(corners4(Y < box[2])) | np.logical_and.reduce(corners4(Y > box[3])))
    val = np.full((nr * ss, w * ss), background)
    rfin = np.zeros((nr * ss, w * ss), bool)
    cols = np.flatnonzero((good & ~out).any(0))
    if cols.size:
        c0, c1 = int(cols[0]), int(cols[-1]) + 1
        O, Gx, Gy = _interpolate(Ol[:, c0:c1 + 1], ss)
        v, refl = _shade(pat, O, Gx, Gy, ss, background)
        val[:, c0 * ss:c1 * ss] = v                 # samples of missing-corner cells: set below
        rfin[:, c0 * ss:c1 * ss] = np.isfinite(refl)
    bad = ~good
    if not bad.any():
        return val, rfin
    sx = (np.arange(w)[:, None] + off[None]).ravel()
    sy = (np.arange(y0, y1)[:, None] + off[None]).ravel()
    Os, nos, rs, cs = [], [], [], []
    trace = bad
    if rays is not None:
        # cells next to pixels without a ray: the stored sub-sample rays
        # cells next to pixels without a ray: no ray (0) but for the stored sub-sample rays
        m = np.repeat(np.repeat(bad & nrc, ss, 0), ss, 1)
        val[m] = 0.0
        rfin[m] = False
        sl = rays.nr_samples(y0, y1)
        fl = rays.nr_index[sl] - y0 * ss * w * ss
        r, c = fl // (w * ss), fl % (w * ss)
        use = bad[r // ss, c // ss]
        if use.any():
            Os.append(_hit(rays.nr_rays[sl][use], central, R, t, plane))
            nos.append(np.zeros(int(use.sum()), bool))
            rs.append(r[use])
            cs.append(c[use])
        trace = bad & ~nrc
        if central and rays.kappa is not None:
            trace = trace & ~(rays.kappa[y0:y1] + 1e-9 < tau)
    if trace.any():
        m = np.repeat(np.repeat(trace, ss, 0), ss, 1)
        r, c = np.nonzero(m)
        Oe, nre = _object_coords(camera, np.stack([sx[c], sy[r]], -1), R, t, plane)
        Os.append(Oe)
        nos.append(nre)
        rs.append(r)
        cs.append(c)
    if Os:
        O = np.concatenate(Os)
        z = np.zeros(len(O))
        v, refl = _shade(pat, O, z[:, None] * [1, 1], z[:, None] * [1, 1], ss, background)
        r, c = np.concatenate(rs), np.concatenate(cs)
        val[r, c] = np.where(np.concatenate(nos), 0.0, v)
        rfin[r, c] = np.isfinite(refl)
    return val, rfin


def render_target(camera, target, rvec, tvec, *, supersample: int = 4, blur_sigma: float = 0.0,
                  noise_sigma: float = 0.0, vignetting: float = 0.0, mosaic: str | None = None,
                  seed: int = 0, background: float = BACKGROUND, exact_rays: bool = False,
                  chunk_rows: int = 32, rays=None, restrict: bool = True) -> RenderResult:
    """Render ``target`` at pose ``(rvec, tvec)`` through ``camera``; see the module docstring.

    Rays are traced exactly on the lattice of pixel corners and pixel centres' neighbours (one
    ray per pixel, at integer + ½ positions, plus the last row/column); the object-plane
    coordinates of the sub-pixel samples are interpolated bilinearly inside lattice cells whose
    four corners all hit the target plane (error ≈ h²/8 · |∂²x/∂q²|, about 1e-4 px for a board
    seen by a 1200 px pinhole), and traced exactly elsewhere (mask borders, mirror tips,
    horizons). ``exact_rays=True`` traces every sample.

    Only the part of the lattice that can see the target is interpolated and shaded
    (``restrict``; the same image as ``restrict=False``, which shades every cell).
    ``rays``: a :class:`~raycal.sim.lattice.RayLattice` of this camera and ``supersample``,
    built once for a series of views (the pose-independent back-projections).

    The optical blur is applied on the supersampled image before the box average, so the
    result approximates the area integral of the blurred irradiance; without blur a box filter
    of ``s × s`` samples quantises edge positions to ``1/s`` px (use ``blur_sigma ≥ 0.5`` or a
    larger ``supersample`` for hundredth-pixel work).
    """
    if mosaic is not None and mosaic not in MOSAICS:
        raise InputError(f"render: mosaic must be one of {sorted(MOSAICS)}, got {mosaic!r}")
    if target.kind == "points" and not target.planar:
        # a 3-D point field (test stand): every marker on its own small disc
        res = render_stand(camera, target, np.concatenate([np.ravel(rvec), np.ravel(tvec)]),
                           supersample=max(int(supersample), 2), blur_sigma=blur_sigma,
                           noise_sigma=noise_sigma, seed=seed)
        return res
    ss = int(supersample)
    if ss < 1:
        raise InputError("render: supersample must be >= 1")
    if rays is not None and not rays.matches(camera, ss):
        raise InputError("render: rays= was built for another camera or supersample; build a "
                         "RayLattice(camera, supersample) for this one")
    w, h = camera.image_size
    R, t, plane = _plane(rvec, tvec)
    pat = _Pattern(target)
    off = sample_offsets(ss)                             # sub-sample offsets in a pixel
    big = np.empty((h * ss, w * ss), np.float32)
    cover = np.zeros((h, w), bool)
    box = pat.object_box()
    # a sample that hits the target within distance D of the camera centre has |v · d| >= |v_h| / D
    corners = np.array([[box[i], box[j], 0.0] for i in (0, 1) for j in (2, 3)])
    tau = abs(float(plane[3])) / float(np.max(np.linalg.norm(corners @ R.T + t, axis=1)))
    for y0 in range(0, h, chunk_rows):
        y1 = min(h, y0 + chunk_rows)
        if exact_rays or not restrict:
            val, rfin = _chunk_full(camera, pat, R, t, plane, y0, y1, w, ss, off, background, exact_rays)
        else:
            val, rfin = _chunk_restricted(camera, pat, rays, R, t, plane, y0, y1, w, ss, off, background,
                                          box, tau)
        big[y0 * ss:y1 * ss] = val
        c = ss // 2
        cover[y0:y1] = rfin[c::ss, c::ss]
    if blur_sigma > 0:
        import cv2
        sg = float(blur_sigma) * ss
        big = cv2.GaussianBlur(big, (0, 0), sigmaX=sg, sigmaY=sg, borderType=cv2.BORDER_REPLICATE)
    img = big.reshape(h, ss, w, ss).mean(axis=(1, 3), dtype=np.float64)
    if vignetting:
        yy, xx = np.mgrid[0:h, 0:w]
        rho2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
        img = img * (1.0 - float(vignetting) * rho2)
    if mosaic is not None:
        g = np.asarray(MOSAICS[mosaic])
        img = img * np.tile(g, (h // 2 + 1, w // 2 + 1))[:h, :w]
    img = img * 255.0
    if noise_sigma > 0:
        img = img + np.random.default_rng(seed).normal(0.0, float(noise_sigma), img.shape)
    image = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    ids, px = visible_points(camera, target, rvec, tvec)
    return RenderResult(image, ids, px, cover, mosaic)


def charuco_target(squares_x: int, squares_y: int, square_length: float, marker_length: float,
                   dictionary: str = "DICT_4X4_50", name: str = "board"):
    """A ChArUco :class:`~raycal.observations.Target` whose points are OpenCV's chessboard
    corners (``id = r (squares_x − 1) + c`` at ``((c+1) L, (r+1) L, 0)``)."""
    from ..observations import Target
    r, c = np.mgrid[0:squares_y - 1, 0:squares_x - 1]
    pts = np.stack([(c.ravel() + 1) * square_length, (r.ravel() + 1) * square_length,
                    np.zeros(c.size)], -1)
    return Target(name, "charuco", np.arange(c.size, dtype=np.int64), pts,
                  {"squares_x": int(squares_x), "squares_y": int(squares_y),
                   "square_length": float(square_length), "marker_length": float(marker_length),
                   "dictionary": dictionary})


def circles_target(cols: int, rows: int, spacing: float, radius: float, name: str = "board"):
    """A grid of circles: id ``r * cols + c`` at ``(c s, r s, 0)``."""
    from ..observations import chessboard_target, Target
    t = chessboard_target(cols, rows, spacing, name)
    return Target(name, "circles", t.ids, t.points,
                  {"rows": int(rows), "cols": int(cols), "spacing": float(spacing), "radius": float(radius)})
