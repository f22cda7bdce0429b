"""Chessboard corner detection with consistent ids, rejection of wrong grids and per-corner covariance.

Pipeline (:func:`detect_chessboard`)
    1. Candidates, in order, until one passes the checks of step 2: the classic
       ``findChessboardCorners`` (adaptive threshold, normalisation; the fast path for sharp,
       well-lit boards), OpenCV's ``findChessboardCornersSB`` (``CALIB_CB_EXHAUSTIVE |
       CALIB_CB_ACCURACY``), and SB and classic again on the image upsampled ×2 (small squares in
       fisheye and catadioptric images). Upsampled coordinates map back with ``x = (x' − 0.5)/2``
       (pixel centres at integers, CONVENTIONS §1). Images larger than ``_FIND_MAX`` are searched
       on a reduced copy first (``x = (x' + 0.5) s − 0.5``), then at full size.
       Steps 2–4 read only the board's window of the image (:func:`board_window`): the noise level
       σ_n is that of the window, and a large image costs what its board's area costs.
    2. Checks on the grid of ``rows × cols`` corners: every cell has the same orientation (no fold or
       crossing), the grid is smooth (second differences along rows and columns small against the
       spacing), the squares alternate in brightness with clear contrast, and the symmetric
       refinement of :mod:`.refine` converges for every corner within a fraction of the local
       spacing. A failed check rejects the candidate (a wrong or mirrored detection is never returned).
    3. Ids: among the symmetries of the grid (180° rotation, the two mirror flips, and the transposes
       when ``cols == rows``) the one is chosen for which the square between corners 0, 1, cols,
       cols+1 is dark (the board convention of :mod:`raycal.targets`) and whose handedness matches
       ``mirrored`` (``False``: the board is seen directly, object x→y turns clockwise in the image as
       image x→y does; ``True``: seen through one mirror, as in catadioptric cameras; ``None``: either).
       When ``cols + rows`` is even the board is 180°-symmetric and colour cannot tell the two
       rotations apart; the rotation whose first row points most along +x in the image is chosen
       (deterministic, documented ambiguity).
    4. Sub-pixel refinement by point symmetry with a window of half the local square size, and a
       covariance from the image (:mod:`.refine`, :mod:`.covariance`): the noise autocovariance
       measured on the board's squares propagated through the refinement, plus the corner-model
       misfit that the refinement's residuals show beyond chance. Blur moves the level lines of
       curved edges (lens distortion) towards their centres of curvature, and so the symmetric
       centre, by ``σ²κ/2`` per edge: subtracted, with σ² measured at each saddle and κ from the
       board's lines through the neighbouring corners (:func:`.refine.blur_curvature_shift`).
       An error locked to the sensor's two-pixel lattice (demosaicing), which adds up along edges
       near the pixel axes and which no corner's residuals show, is measured on the grid and
       added per coordinate (:mod:`.lattice_phase`).

Partial boards (``partial=True``)
    When the full board is not found, ``findChessboardCornersSB`` with ``CALIB_CB_LARGER`` gives the
    largest visible sub-grid. Without markers its position on the board is unknown, so its ids are
    assigned as if its first corner were corner 0 (with the colour parity kept). For single-camera
    calibration this is exact: a shift of the board in its own plane is absorbed by the view's pose.
    Such detections carry ``extra["partial"] = True``; do not use them where absolute board
    coordinates matter (rigs of several cameras, 3-D targets). A full-size grid is still refused
    when the board continues beyond it (the size is wrong), and a sub-grid larger than the given
    size is never taken; ``raycal detect`` searches partial boards by default and refuses a set in
    which no image shows the whole board (a wrong ``--target`` otherwise looks like partial views).
"""
from __future__ import annotations

import sys
import threading
from dataclasses import dataclass, field

import cv2
import numpy as np

from .covariance import (corner_covariance, noise_autocov, noise_sigma, small_square_autocov,
                         white_autocov)
from .lattice_phase import lattice_phase_variance
from .refine import blur_curvature_shift, prepare, refine_symmetric, xjunction_ok

try:                                        # the compiled blur × curvature shift (cpp/python/_detectfast.cpp)
    from ..core import _detectfast as _native_fast
except ImportError:                         # not built: the NumPy implementation
    _native_fast = None


@dataclass
class Detection:
    """One detected target in one image: point ids, pixels ``(K, 2)`` and covariances ``(K, 2, 2)`` px²."""
    ids: np.ndarray
    pixels: np.ndarray
    cov_px: np.ndarray
    extra: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.ids)


_E = cv2.CALIB_CB_EXHAUSTIVE
_A = cv2.CALIB_CB_ACCURACY
_CLASSIC = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE


def to_gray(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
        else:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        f = img.astype(np.float64)
        lo, hi = np.nanmin(f), np.nanmax(f)
        img = np.clip((f - lo) / max(hi - lo, 1e-12) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return img


# the board is searched on a copy whose longer side is at most this (a power-of-two area reduction):
# OpenCV's detectors cost grows with the image, the refinement runs on the full image in windows
_FIND_MAX = 2048
#: from this size (shorter side, px) on, the classic detector runs on an image only where it has
#: found the board on a reduced copy (the half-size copy, or the ×2 search's original): a search
#: that fails costs it seconds at 1024×768 (quads linked at every dilation), a quarter of that
#: on the half-size copy, whereas a search that succeeds costs milliseconds at either size
_CLASSIC_CHECK = 720


class _Work(threading.local):
    """Per-thread work buffers for the board window's full-size float arrays (the window as
    float, its smoothing, the B-spline values): fresh arrays of this size are page-faulted in by
    every detection (~10 % of one on the OpenCV sample images). Views of one flat buffer per
    name, grown as needed; a buffer is reused only when no view of it is alive any more (its
    reference count: an array kept by a caller, e.g. a wrapper recording the arguments of
    ``refine_grid``, is never overwritten); windows above ``_WORK_MAX`` pixels get new arrays
    (no memory held)."""

    def __init__(self):
        self.flat = {}

    def get(self, name, shape, dtype=np.float64):
        n = int(np.prod(shape))
        if n > _WORK_MAX:
            return np.empty(shape, dtype)
        b = self.flat.get(name)
        # references: the dict, b, getrefcount's argument; more = a view still in use somewhere
        if b is None or b.size < n or b.dtype != dtype or sys.getrefcount(b) > 3:
            b = self.flat[name] = np.empty(n, dtype)
        return b[:n].reshape(shape)


_WORK_MAX = 1 << 20
_work = _Work()


def _find_scale(shape) -> int:
    """The reduction ``f`` (a power of two) for the search copy of an image of ``shape``."""
    f = 1
    while max(shape[:2]) / f > _FIND_MAX:
        f *= 2
    return f


def _reduced(gray, f):
    """``gray`` reduced by ``f`` (area average) and the map of its pixel centres back to ``gray``."""
    if f == 1:
        return gray, lambda c: c
    h, w = gray.shape
    small = cv2.resize(gray, (w // f, h // f), interpolation=cv2.INTER_AREA)
    s = np.array([w / small.shape[1], h / small.shape[0]])
    return small, lambda c: (c + 0.5) * s - 0.5


def _candidates(gray, cols, rows):
    """Yield ``(method, (rows, cols, 2) grid)`` candidates from OpenCV's detectors, cheapest first:
    the classic detector (the sharp, well-lit case: a few ms; on large images only where it
    found the board on a reduced copy, ``_CLASSIC_CHECK``), then the sector-based one, on the
    image (large images: on a reduced copy first, the grid mapped back), then both on the image
    upsampled ×2 (small squares in fisheye and catadioptric images; images up to ``_FIND_MAX``)."""
    size = (cols, rows)
    f = _find_scale(gray.shape)
    levels = [f] + ([1] if f > 1 else [])
    classic_ok = None            # the classic detector's verdict on the last, smaller copy
    for lev in levels:
        img, back = _reduced(gray, lev)
        tag = "" if lev == 1 else f"-/{lev}"
        if classic_ok is None and min(img.shape) >= _CLASSIC_CHECK:
            classic_ok = bool(cv2.findChessboardCorners(_reduced(img, 2)[0], size, _CLASSIC)[0])
        if classic_ok is not False:
            ok, c = cv2.findChessboardCorners(img, size, _CLASSIC)
            classic_ok = bool(ok)
            if ok:
                yield "classic" + tag, back(c.reshape(rows, cols, 2).astype(np.float64))
        ok, c = cv2.findChessboardCornersSB(img, size, _E | _A)
        if ok:
            yield "sb" + tag, back(c.reshape(rows, cols, 2).astype(np.float64))
    if f > 1:
        return
    up = cv2.resize(gray, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
    ok, c = cv2.findChessboardCornersSB(up, size, _E | _A)
    if ok:
        yield "sb-x2", (c.reshape(rows, cols, 2).astype(np.float64) - 0.5) / 2.0
    if classic_ok is not False or min(up.shape) < _CLASSIC_CHECK:
        ok, c = cv2.findChessboardCorners(up, size, _CLASSIC)
        if ok:
            yield "classic-x2", (c.reshape(rows, cols, 2).astype(np.float64) - 0.5) / 2.0


def _partial_candidates(gray, cols, rows):
    f = _find_scale(gray.shape)
    small, back = _reduced(gray, f)
    for scale in ((1,) if f > 1 else (1, 2)):
        img = small if scale == 1 else cv2.resize(gray, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
        try:
            ok, c, meta = cv2.findChessboardCornersSBWithMeta(img, (3, 3), _E | _A | cv2.CALIB_CB_LARGER)
        except cv2.error:
            continue
        if not ok or meta is None:
            continue
        rr, cc = meta.shape
        if rr * cc != len(c):
            continue
        g = c.reshape(rr, cc, 2).astype(np.float64)
        g = (g - 0.5) / 2.0 if scale == 2 else back(g)
        yield f"sb-larger{'-x2' if scale == 2 else (f'-/{f}' if f > 1 else '')}", g


def _cell_cross(g):
    a = g[:-1, 1:] - g[:-1, :-1]      # along a row (c+1)
    b = g[1:, :-1] - g[:-1, :-1]      # along a column (r+1)
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def grid_is_consistent(g, max_turn_deg: float = 60.0, max_ratio: float = 2.5) -> bool:
    """No folded cell; along every row and column successive steps turn by less than
    ``max_turn_deg`` and change length by less than ``max_ratio`` (wrong orderings jump or fold back,
    while even strong fisheye or mirror distortion bends a row by well under 60° per square)."""
    cr = _cell_cross(g)
    if not ((cr > 0).all() or (cr < 0).all()):
        return False
    cmin = np.cos(np.radians(max_turn_deg))
    for axis in (0, 1):
        # steps along the axis and their lengths (np.linalg.norm's sqrt of the sum of squares)
        st = g[1:] - g[:-1] if axis == 0 else g[:, 1:] - g[:, :-1]
        sx, sy = st[..., 0], st[..., 1]
        ln = np.sqrt(sx * sx + sy * sy)
        if (ln <= 1e-6).any():
            return False
        if g.shape[axis] < 3:
            continue
        a, b = (slice(1, None), slice(None, -1))
        cut = (a, b) if axis == 0 else ((slice(None), a), (slice(None), b))
        i1, i0 = cut
        cos = (sx[i1] * sx[i0] + sy[i1] * sy[i0]) / (ln[i1] * ln[i0])
        ratio = ln[i1] / ln[i0]
        if (cos < cmin).any() or (ratio > max_ratio).any() or (ratio < 1.0 / max_ratio).any():
            return False
    return True


def square_parity(gray, g) -> tuple[int, float]:
    """Brightness order of the interior squares: ``(+1, contrast)`` when the squares (i, j) with even
    i + j are the dark ones, ``(-1, contrast)`` when the odd ones are, ``(0, contrast)`` when the
    pattern is not a clean alternation. Judged locally (every pair of adjacent squares must differ
    in the same sense for ≥ 90 % of the pairs), so illumination gradients and vignetting do not
    matter; contrast is the median difference in grey levels."""
    centres = 0.25 * (g[:-1, :-1] + g[:-1, 1:] + g[1:, :-1] + g[1:, 1:])
    # the centre and the points 0.3 of the way to each of its four corners, sampled in one go
    corners = np.stack([g[:-1, :-1], g[:-1, 1:], g[1:, :-1], g[1:, 1:]])
    t = np.array([0.0, 0.3])[:, None, None, None, None]
    p = (centres + t * (corners - centres)).reshape((8,) + centres.shape)
    x = np.clip(np.round(p[..., 0]).astype(int), 0, gray.shape[1] - 1)
    y = np.clip(np.round(p[..., 1]).astype(int), 0, gray.shape[0] - 1)
    # the median of the eight samples (np.median's mean of the middle two of the sorted values)
    srt = np.sort(gray[y, x].astype(np.float64), 0)
    v = (srt[3] + srt[4]) / 2.0
    i, j = np.mgrid[0:v.shape[0], 0:v.shape[1]]
    sgn = np.where((i + j) % 2 == 0, 1.0, -1.0)
    # difference "odd minus even" for horizontally and vertically adjacent pairs
    dh = (v[:, 1:] - v[:, :-1]) * sgn[:, :-1]
    dv = (v[1:, :] - v[:-1, :]) * sgn[:-1, :]
    d = np.r_[dh.ravel(), dv.ravel()]
    if d.size == 0:
        return 0, 0.0
    contrast = float(np.median(np.abs(d)))
    if np.mean(d > 0) >= 0.9:
        return 1, contrast
    if np.mean(d < 0) >= 0.9:
        return -1, contrast
    return 0, contrast


def _orientations(g):
    """All index symmetries of a (rows, cols) grid that keep its shape, as (name, grid, parity flip)."""
    rows, cols = g.shape[:2]
    out = [("identity", g, 0), ("rot180", g[::-1, ::-1], (rows + cols) % 2),
           ("flip-c", g[:, ::-1], cols % 2), ("flip-r", g[::-1, :], rows % 2)]
    if rows == cols:
        t = np.transpose(g, (1, 0, 2))
        out += [("transpose", t, 0), ("anti-transpose", t[::-1, ::-1], 0),
                ("rot90", t[:, ::-1], cols % 2), ("rot270", t[::-1, :], rows % 2)]
    return out


def canonical_order(gray, g, mirrored: bool | None = False):
    """Reorder grid ``g (rows, cols, 2)`` to the board's id convention; None when impossible."""
    parity, contrast = square_parity(gray, g)
    if parity == 0:
        return None
    # parity of square (0, 0) after the reindexing: dark when parity * (-1)^flip == +1
    return pick_orientation(g, mirrored, lambda gg, flip: parity * (-1 if flip else 1) == 1)


def pick_orientation(g, mirrored: bool | None, accept=lambda gg, flip: True):
    """Among the index symmetries of grid ``g`` that ``accept`` and whose handedness matches
    ``mirrored`` (None: either), the one whose first row runs most nearly along +x, as
    ``(name, grid)``; None when no symmetry qualifies. Deterministic, so ids are consistent."""
    best = None
    for name, gg, flip in _orientations(g):
        if not accept(gg, flip):
            continue
        hand = np.sign(np.median(_cell_cross(gg)))
        if mirrored is not None and hand != (-1 if mirrored else 1):
            continue
        row = gg[0, -1] - gg[0, 0]
        score = row[0] / max(np.hypot(*row), 1e-12)
        if best is None or score > best[0] + 1e-9:
            best = (score, name, gg)
    return None if best is None else (best[1], best[2])


def _local_spacing(g):
    """Per-corner minimum distance to its 4-neighbours in the grid, ``(rows, cols)``."""
    rows, cols = g.shape[:2]
    d = np.full((rows, cols), np.inf)
    dc = np.linalg.norm(g[:, 1:] - g[:, :-1], axis=-1)
    dr = np.linalg.norm(g[1:] - g[:-1], axis=-1)
    d[:, 1:] = np.minimum(d[:, 1:], dc)
    d[:, :-1] = np.minimum(d[:, :-1], dc)
    d[1:] = np.minimum(d[1:], dr)
    d[:-1] = np.minimum(d[:-1], dr)
    return d


def _predict_from_neighbours(px, good):
    """Predict every corner from good neighbours along rows/columns (linear extrapolation or the
    mid-point between two neighbours); NaN where nothing can be predicted. The row and the column
    prediction, where both exist, are averaged."""
    rows, cols = good.shape
    gp = np.zeros((rows + 4, cols + 4), bool)
    gp[2:-2, 2:-2] = good
    pp = np.zeros((rows + 4, cols + 4, 2))
    pp[2:-2, 2:-2] = px

    def at(dr, dc):                               # (good, pixel) at offset (dr, dc) of every corner
        sl = (slice(2 + dr, 2 + dr + rows), slice(2 + dc, 2 + dc + cols))
        return gp[sl], pp[sl]

    total = np.zeros((rows, cols, 2))
    count = np.zeros((rows, cols))
    for dr, dc in ((0, 1), (1, 0)):
        (ga, a), (gb, b) = at(-dr, -dc), at(dr, dc)
        (ga2, a2), (gb2, b2) = at(-2 * dr, -2 * dc), at(2 * dr, 2 * dc)
        mid, lo, hi = ga & gb, ga & ga2, gb & gb2
        cand = np.where(mid[..., None], 0.5 * (a + b),
                        np.where(lo[..., None], 2 * a - a2, 2 * b - b2))
        has = mid | lo | hi
        total += np.where(has[..., None], cand, 0.0)
        count += has
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count[..., None] > 0, total / count[..., None], np.nan)


def board_noise(gray_f, g, sigma_n):
    """Noise autocovariance on the board's squares (:func:`.covariance.noise_autocov` inside the
    grid's outline). Squares too small for its flat margin (catadioptric and fisheye boards):
    :func:`.covariance.small_square_autocov` from the squares' interiors, rather than white
    ``σ_n²`` — the Laplacian estimate sees only the highest frequencies of JPEG / demosaicing
    noise, which understates what moves a corner; white only when that fails too."""
    h, w = gray_f.shape
    outline = np.concatenate([g[0], g[1:, -1], g[-1, ::-1], g[-2:0:-1, 0]]) if min(g.shape[:2]) > 1 \
        else g.reshape(-1, 2)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.round(outline).astype(np.int32).reshape(-1, 1, 2)], 1)
    region = mask.view(bool)                    # 0/1 bytes: a bool view, no copy
    acov = noise_autocov(gray_f, region)
    if acov is None:
        acov = small_square_autocov(gray_f, region)
    return acov if acov is not None else white_autocov(sigma_n)


def refine_grid(gray_f, g, sigma_n, window: float = 0.5, max_radius: float = 12.0, prep=None,
                acov=None):
    """Refine all corners of a grid; returns (pixels (rows, cols, 2), cov (rows, cols, 2, 2), ok).

    Corners whose refinement fails or does not end on an X-junction are re-initialised from their
    refined neighbours and refined once more; those still failing are marked not ok. The
    covariance is :func:`.covariance.corner_covariance` with the noise autocovariance ``acov``
    (default: :func:`board_noise`)."""
    rows, cols = g.shape[:2]
    sp = _local_spacing(g)
    rad = np.clip(window * sp, 2.0, max_radius).ravel()
    maxs = np.maximum(0.25 * sp.ravel(), 1.0)
    prep = prep if prep is not None else prepare(gray_f)
    acov = acov if acov is not None else board_noise(gray_f, g, sigma_n)

    def _refine(start, r):
        # the compiled refinement forms the influence maps' noise sums itself (acov); the NumPy
        # one returns the maps
        res = refine_symmetric(prep, start, r, sigma_n=sigma_n, max_shift=float(maxs.max()),
                               want_influence=True, acov=acov)
        cov = corner_covariance(res.influence, res.sigma_res, acov, prep.presmooth, res.dof,
                                kernel=res.kernel, terms=res.noise_terms)
        return res, np.where(res.ok[:, None, None], cov, np.nan)

    res, cov = _refine(g.reshape(-1, 2), rad)
    shift = np.linalg.norm(res.pixels - g.reshape(-1, 2), axis=-1)
    ok = res.ok & (shift <= maxs) & xjunction_ok(gray_f, res.pixels, rad, sigma_n=sigma_n)
    px = res.pixels.reshape(rows, cols, 2).copy()
    cov = cov.reshape(rows, cols, 2, 2).copy()
    ok = ok.reshape(rows, cols)
    sres = res.sigma_res.reshape(rows, cols).copy()
    if ok.sum() >= 3:
        # second chance from the neighbours' prediction, for failed corners and for corners that sit
        # far from where their neighbours put them (a detector start point on the wrong feature)
        pred = _predict_from_neighbours(px, ok)
        dev = np.linalg.norm(px - pred, axis=-1)
        redo = np.all(np.isfinite(pred), -1) & (~ok | (dev > 0.2 * sp))
        if redo.any():
            r2 = rad.reshape(rows, cols)[redo]
            res2, cov2 = _refine(pred[redo], r2)
            ok2 = res2.ok & (np.linalg.norm(res2.pixels - pred[redo], axis=-1) <= maxs.reshape(rows, cols)[redo])
            ok2 &= xjunction_ok(gray_f, res2.pixels, r2, sigma_n=sigma_n)
            better = ok2 & (~ok[redo] | (res2.sigma_res < sres[redo]))
            idx = np.argwhere(redo)[better]
            px[tuple(idx.T)] = res2.pixels[better]
            cov[tuple(idx.T)] = cov2[better]
            sres[tuple(idx.T)] = res2.sigma_res[better]
            ok[tuple(idx.T)] = True
    # corners whose symmetry residual is more than 5× the board's median are not clean
    # X-junctions (an L/T-junction against a dark background, an occlusion): dropped. Milder
    # misfit is in the covariance already (its misfit term).
    if ok.sum() >= 4:
        ref = np.median(sres[ok])
        ratio = np.where(ok, sres / max(ref, 1e-12), 1.0)
        ok = ok & (ratio <= 5.0)
    # blur on curved edges moves the symmetric centre by σ²κ/2 per edge (refine.blur_curvature_shift);
    # the edges' directions and curvatures are those of the board's lines through the good corners
    d = blur_shift_grid(prep, px, ok, rad)
    px = px - np.where(ok[..., None], d.reshape(rows, cols, 2), 0.0)
    # an error locked to the sensor's two-pixel lattice (demosaicing), measured on the grid
    cov = cov + lattice_phase_variance(px, ok)[..., :, None] * np.eye(2)
    return px, cov, ok


def blur_shift_grid(prep, px, ok, rad, native: bool | None = None) -> np.ndarray:
    """The blur × curvature shift ``(rows·cols, 2)`` of every corner of grid ``px (rows, cols, 2)``
    (:func:`.refine.blur_curvature_shift`), with the line directions and curvatures of
    :func:`_line_geometry` through the ``ok`` corners; ``native``: the compiled form
    (``raycal.core._detectfast``, the same arithmetic to round-off), default when built."""
    if native is None:
        native = _native_fast is not None
    if native:
        out = _native_fast.blur_shift_grid(np.ascontiguousarray(prep.img, dtype=np.float64),
                                           np.ascontiguousarray(px, dtype=np.float64),
                                           np.ascontiguousarray(ok, dtype=bool),
                                           np.ascontiguousarray(rad, dtype=np.float64))
        return out[:2 * ok.size].reshape(-1, 2)
    t, kn = _line_geometry(np.where(ok[..., None], px, np.nan))
    return blur_curvature_shift(prep, px.reshape(-1, 2), t.reshape(-1, 2, 2), kn.reshape(-1, 2, 2), rad)[0]


def _curvature_vector(a, b, c):
    """``κ n`` at ``b`` of the circle through ``a, b, c`` (…, 2): towards its centre, length 1/r."""
    ab, cb = a - b, c - b
    den = 2.0 * (ab[..., 0] * cb[..., 1] - ab[..., 1] * cb[..., 0])
    aa, cc = np.sum(ab * ab, -1), np.sum(cb * cb, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.stack([cb[..., 1] * aa - ab[..., 1] * cc, ab[..., 0] * cc - cb[..., 0] * aa], -1) / den[..., None]
        kn = u / np.sum(u * u, -1, keepdims=True)
    return np.where(np.abs(den)[..., None] > 0, kn, 0.0)        # collinear: straight line


def _line_geometry(g):
    """Unit directions ``(rows, cols, 2, 2)`` of the board's row and column lines at every corner
    and their curvature vectors ``κ n`` (from three consecutive corners; a border corner takes
    its inner neighbour's); NaN where the neighbours are missing."""
    rows, cols = g.shape[:2]
    t = np.full((rows, cols, 2, 2), np.nan)
    kn = np.full((rows, cols, 2, 2), np.nan)
    for k, gg in enumerate((g, np.transpose(g, (1, 0, 2)))):
        tt = np.full(gg.shape, np.nan)
        kk = np.full(gg.shape, np.nan)
        if gg.shape[1] >= 3:
            tt[:, 1:-1] = gg[:, 2:] - gg[:, :-2]
            tt[:, 0], tt[:, -1] = gg[:, 1] - gg[:, 0], gg[:, -1] - gg[:, -2]
            kk[:, 1:-1] = _curvature_vector(gg[:, :-2], gg[:, 1:-1], gg[:, 2:])
            kk[:, 0], kk[:, -1] = kk[:, 1], kk[:, -2]
        tt /= np.linalg.norm(tt, axis=-1, keepdims=True)
        if k == 1:
            tt, kk = np.transpose(tt, (1, 0, 2)), np.transpose(kk, (1, 0, 2))
        t[:, :, k], kn[:, :, k] = tt, kk
    return t, kn


def _side_row(a, side, j):
    """Row ``j`` of ``np.rot90(a, side, axes=(0, 1))`` (the grid seen from its side ``side``)."""
    return (a[j], a[:, -1 - j], a[-1 - j, ::-1], a[::-1, j])[side]


def grid_extends(gray_f, px, ok, sigma_n, window: float = 0.5, max_radius: float = 12.0,
                 prep=None) -> bool:
    """Does the board continue beyond the grid? For each of the four sides, extrapolate the row of
    corners one step outwards and test for X-junctions there; more than half X-junctions on a side
    means the grid is a sub-board (the stated board size is too small)."""
    rows, cols = ok.shape
    sp = _local_spacing(px)
    h, w = gray_f.shape
    prep = prep if prep is not None else prepare(gray_f)
    # the four sides' probes are refined in one batch (corners are independent in the estimator)
    preds, rads, shifts, sides, need = [], [], [], [], []
    for side in range(4):
        # rows 0 and 1 of the grid turned by side × 90° (np.rot90), by slicing
        if (rows if side % 2 == 0 else cols) < 2:
            continue
        o0, o1 = _side_row(ok, side, 0), _side_row(ok, side, 1)
        good = o0 & o1
        if good.sum() < 2:
            continue
        pred = 2 * _side_row(px, side, 0)[good] - _side_row(px, side, 1)[good]
        s0 = _side_row(sp, side, 0)[good]
        rad = np.clip(window * s0, 2.0, max_radius)
        inside = (pred[:, 0] > 2) & (pred[:, 0] < w - 3) & (pred[:, 1] > 2) & (pred[:, 1] < h - 3)
        if inside.sum() < 2:
            continue
        preds.append(pred[inside])
        rads.append(rad[inside])
        shifts.append(np.full(int(inside.sum()), float(max(0.25 * s0.min(), 1.0))))
        sides.append(np.full(int(inside.sum()), len(need)))
        need.append(0.5 * good.sum())
    if not preds:
        return False
    pred, rad, side_of = np.concatenate(preds), np.concatenate(rads), np.concatenate(sides)
    shift = np.concatenate(shifts)
    # pre-check (a check, not the estimator): a probe is refined only where the ring test sees an
    # X-junction around the prediction, on the test's own ring (0.6 R) or on one wider by the
    # largest move the refinement may make (√2 max_shift), so a junction within reach is seen
    # either way; the probes off the board (most of them: margins, T-junctions) cost one ring
    # test instead of a non-converging refinement
    pre = xjunction_ok(gray_f, pred, rad, sigma_n=sigma_n) | xjunction_ok(
        gray_f, pred, rad + np.sqrt(2.0) * shift / 0.6, sigma_n=sigma_n)
    # a side whose probes pass the pre-check at most ``need`` times cannot pass: not refined
    need = np.array(need)
    pre &= (np.bincount(side_of, weights=pre, minlength=len(need)) > need)[side_of]
    xj = np.zeros(len(pred), bool)
    if pre.any():
        res = refine_symmetric(prep, pred[pre], rad[pre], sigma_n=sigma_n, quadratic=False,
                               max_iter=10, max_shift=shift[pre], want_cov=False)
        xj[pre] = res.ok & xjunction_ok(gray_f, res.pixels, rad[pre], sigma_n=sigma_n)
    return bool(np.any(np.bincount(side_of, weights=xj, minlength=len(need)) > need))


def board_window(shape, g, max_radius: float = 12.0):
    """``(x0, y0, x1, y1)``: the part of an image of ``shape`` that the refinement and the checks
    of grid ``g`` read — the grid's bounding box grown by one and a quarter of its largest step
    (the probes of :func:`grid_extends` lie one step outside), their windows and the smoothing's
    reach — so that their cost grows with the board's area, not the image's."""
    h, w = shape[:2]
    steps = [np.linalg.norm(np.diff(g, axis=a), axis=-1) for a in (0, 1) if g.shape[a] > 1]
    step = max(float(np.nanmax(s_)) for s_ in steps) if steps else 0.0
    m = int(np.ceil(1.25 * step + 2 * max_radius + 30))
    lo = np.floor(np.nanmin(g.reshape(-1, 2), 0)).astype(int) - m
    hi = np.ceil(np.nanmax(g.reshape(-1, 2), 0)).astype(int) + m + 1
    return max(0, lo[0]), max(0, lo[1]), min(w, hi[0]), min(h, hi[1])


def detect_chessboard(image, cols: int, rows: int, *, mirrored: bool | None = False,
                      partial: bool = False, refine: bool = True,
                      min_fraction: float = 0.8) -> Detection | None:
    """Find a chessboard of ``cols × rows`` inner corners; ``None`` when no consistent board is found.

    ``image``: 2-D grey or BGR array. Ids ``r * cols + c`` follow the target convention of
    :func:`raycal.targets.chessboard`. With ``refine=False`` OpenCV's own corners are returned
    (still with the covariance of the symmetric estimator). Corners that cannot be refined to an
    X-junction are left out (the detection then holds a subset of the ids; ``extra["dropped"]``
    counts them); a board with fewer than ``min_fraction`` good corners is rejected.
    """
    gray = to_gray(image)
    gens = [(_candidates(gray, cols, rows), False)]
    if partial:
        gens.append((_partial_candidates(gray, cols, rows), True))
    for gen, sub_grids in gens:
        for method, g in gen:
            rr, cc = g.shape[:2]
            if (rr, cc) != (rows, cols):
                if not (rr <= rows and cc <= cols) and (cc <= rows and rr <= cols):
                    g = np.transpose(g, (1, 0, 2))
                rr, cc = g.shape[:2]
                if rr > rows or cc > cols or rr < 2 or cc < 2:
                    continue
            if not grid_is_consistent(g):
                continue
            co = canonical_order(gray, g, mirrored)
            if co is None:
                continue
            orient, g = co
            if g.shape[:2] != (rr, cc):     # transposed square grid keeps its shape
                continue
            # everything below reads only the board's window of the image (noise level, smoothing,
            # refinement, checks); coordinates there are shifted by its origin
            x0, y0, x1, y1 = board_window(gray.shape, g)
            o = np.array([x0, y0], np.float64)
            gray_w = gray[y0:y1, x0:x1]
            # the window's float arrays in this thread's work buffers (none outlives the call)
            gray_f = _work.get("f", gray_w.shape)
            gray_f[...] = gray_w
            sigma_n = noise_sigma(gray_w)
            prep = prepare(gray_f, out=_work.get("s", gray_w.shape),
                           at_out=_work.get("a", gray_w.shape))
            g = g - o
            px, cov, ok = refine_grid(gray_f, g, sigma_n, prep=prep)
            if ok.mean() < min_fraction or ok.sum() < 4:
                continue
            # a border row or column that is mostly not X-junctions: the grid includes the board's
            # outline (L- and T-junctions against the white margin), i.e. the size is wrong
            if min(ok[0].mean(), ok[-1].mean(), ok[:, 0].mean(), ok[:, -1].mean()) < 0.5:
                continue
            if not grid_is_consistent(np.where(ok[..., None], px, g)):
                continue
            # a full-size grid with X-junctions beyond it is part of a larger board (wrong size),
            # with or without ``partial``; the sub-grids of the partial search are cut by design
            if not sub_grids and grid_extends(gray_f, np.where(ok[..., None], px, g), ok, sigma_n,
                                              prep=prep):
                continue
            if not refine:
                px = g
            r, c = np.mgrid[0:rr, 0:cc]
            ids = (r * cols + c)[ok].astype(np.int64)
            px = px[ok] + o
            cov = cov[ok]
            return Detection(ids, px, cov,
                             {"method": method, "orientation": orient, "sigma_n": sigma_n,
                              "partial": (rr, cc) != (rows, cols),
                              "dropped": int((~ok).sum())})
    return None
