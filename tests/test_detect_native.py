"""The compiled detection kernels (raycal.core._detect) against the NumPy reference, and the
detector's fast path (classic candidate first, board window, reduced search on large images).

Reference for every identity limit: the NumPy implementation in src/raycal/detect (refine.py,
covariance.py) run in the same test; the kernels compute the same sums in another order, so they
agree to round-off (1e-6 px / relative 1e-6 is the brief's acceptance level, far above it)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

import raycal.detect.covariance as cv_mod
from raycal.detect import detect_chessboard, refine
from raycal.detect.chessboard import _local_spacing, board_noise
from raycal.detect.covariance import corner_covariance, noise_sigma

from raycal.core import _detect as _native  # noqa: F401  (the suite runs on a built core)


def _left(real_data, k=1):
    return cv2.imread(str(real_data / "opencv_samples" / f"left0{k}.jpg"), cv2.IMREAD_GRAYSCALE)


def _classic_grid(gray):
    ok, c = cv2.findChessboardCorners(gray, (9, 6), cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    assert ok
    return c.reshape(6, 9, 2).astype(np.float64)


@pytest.mark.parametrize("quadratic", [True, False])
def test_native_refinement_equals_numpy(real_data, quadratic):
    gray = _left(real_data, 2)
    g = _classic_grid(gray)
    sig = noise_sigma(gray)
    prep = refine.prepare(gray.astype(np.float64))
    rad = np.clip(0.5 * _local_spacing(g), 2.0, 12.0).ravel()
    pts = g.reshape(-1, 2).copy()
    # two starts near the image border: the window masks and clips of the reference must agree
    pts = np.r_[pts, [[5.5, 240.2], [636.0, 3.0]]]
    rad = np.r_[rad, 8.0, 6.0]
    kw = dict(sigma_n=sig, max_shift=5.0, quadratic=quadratic, want_influence=True)
    a = refine.refine_symmetric(prep, pts, rad, native=False, **kw)
    b = refine.refine_symmetric(prep, pts, rad, native=True, **kw)
    assert np.array_equal(a.ok, b.ok) and a.ok[:54].all()
    assert np.abs(a.pixels - b.pixels).max() < 1e-6
    f = a.ok
    scale = np.abs(a.cov[f]).max((1, 2))[:, None, None]
    assert np.abs(a.cov[f] - b.cov[f]).max() / scale.min() < 1e-6
    assert np.allclose(a.sigma_res, b.sigma_res, rtol=1e-6, atol=1e-9)
    assert np.allclose(a.dof, b.dof, rtol=1e-6)
    assert np.array_equal(a.patch_origin, b.patch_origin)
    assert np.abs(a.influence - b.influence).max() < 1e-6 * np.abs(a.influence).max()
    # no-covariance mode (grid_extends): same positions and verdicts
    c = refine.refine_symmetric(prep, pts, rad, native=True, want_cov=False,
                                **{k: v for k, v in kw.items() if k != "want_influence"})
    assert np.array_equal(c.ok, b.ok) and np.abs(c.pixels - b.pixels).max() < 1e-12


def test_native_noise_kernels_equal_numpy(real_data, monkeypatch):
    gray = _left(real_data, 3)
    g = _classic_grid(gray)
    gf = gray.astype(np.float64)
    prep = refine.prepare(gf)
    sig = noise_sigma(gray)
    rad = np.clip(0.5 * _local_spacing(g), 2.0, 12.0).ravel()
    res = refine.refine_symmetric(prep, g.reshape(-1, 2), rad, sigma_n=sig, want_influence=True)
    acov_n = board_noise(gf, g, sig)
    cov_n = corner_covariance(res.influence, res.sigma_res, acov_n, dof=res.dof, kernel=res.kernel)
    monkeypatch.setattr(cv_mod, "_native", None)
    monkeypatch.setattr(cv_mod, "_native_noise", None)    # the flat-region pass (_boardnoise)
    acov_p = board_noise(gf, g, sig)
    cov_p = corner_covariance(res.influence, res.sigma_res, acov_p, dof=res.dof, kernel=res.kernel)
    assert np.count_nonzero(acov_p) > 1            # correlated JPEG noise: lags beyond 0 kept
    assert np.abs(acov_n - acov_p).max() < 1e-9 * np.abs(acov_p).max()
    assert np.abs(cov_n - cov_p).max() < 1e-9 * np.abs(cov_p).max()


def test_fused_noise_terms_equal_influence_maps(real_data):
    """The compiled refinement's noise sums (``acov`` given: corner_noise.hpp, no influence maps
    returned) give the covariance that corner_covariance forms from the maps, correlated JPEG
    noise included; positions and residual levels are those of the run with maps."""
    gray = _left(real_data, 4)
    g = _classic_grid(gray)
    gf = gray.astype(np.float64)
    prep = refine.prepare(gf)
    sig = noise_sigma(gray)
    rad = np.clip(0.5 * _local_spacing(g), 2.0, 12.0).ravel()
    acov = board_noise(gf, g, sig)
    assert np.count_nonzero(acov) > 1
    a = refine.refine_symmetric(prep, g.reshape(-1, 2), rad, sigma_n=sig, want_influence=True)
    b = refine.refine_symmetric(prep, g.reshape(-1, 2), rad, sigma_n=sig, want_influence=True, acov=acov)
    assert b.influence is None and b.noise_terms is not None
    assert np.array_equal(a.pixels, b.pixels) and np.array_equal(a.sigma_res, b.sigma_res)
    ca = corner_covariance(a.influence, a.sigma_res, acov, dof=a.dof, kernel=a.kernel)
    cb = corner_covariance(None, b.sigma_res, acov, dof=b.dof, kernel=b.kernel, terms=b.noise_terms)
    assert np.abs(ca - cb).max() < 1e-9 * np.abs(ca).max()


@pytest.mark.parametrize("k", [1, 2, 5])
def test_native_flat_noise_equals_numpy(real_data, monkeypatch, k):
    """The compiled flat-region pass of noise_autocov (raycal.core._boardnoise: blurred gradient,
    percentile, dilation, box means, lag products) gives the NumPy/OpenCV autocovariance, on the
    board's squares and on the whole image (more edges, other percentile)."""
    from raycal.core import _boardnoise  # noqa: F401
    gray = _left(real_data, k)
    g = _classic_grid(gray)
    gf = gray.astype(np.float64)
    sig = noise_sigma(gray)
    a_board, a_full = board_noise(gf, g, sig), cv_mod.noise_autocov(gf)
    monkeypatch.setattr(cv_mod, "_native_noise", None)
    p_board, p_full = board_noise(gf, g, sig), cv_mod.noise_autocov(gf)
    for a, p in ((a_board, p_board), (a_full, p_full)):
        assert np.count_nonzero(p) > 1
        assert np.array_equal(a != 0, p != 0)
        assert np.abs(a - p).max() < 1e-9 * np.abs(p).max()


def _canvas(img, shape, at, seed):
    out = np.random.default_rng(seed).normal(128.0, 2.0, shape)
    out[at[1]:at[1] + img.shape[0], at[0]:at[0] + img.shape[1]] = img
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def test_result_depends_only_on_the_board_window(real_data):
    """The same board at two places of two different canvases (different noise around it): the same
    corners up to the shift and the same covariances, since everything after the search reads only
    the board's window. Not bit-identical: OpenCV's search normalises the whole image, so its start
    points differ slightly and the iteration (step tolerance 1e-3 px, quadratic convergence) ends
    within ~1e-6 px of the same point; an image-dependent σ_n or smoothing would move ≥ 1e-3."""
    img = _left(real_data, 1)
    a = detect_chessboard(_canvas(img, (1400, 1800), (100, 300), 1), 9, 6)
    b = detect_chessboard(_canvas(img, (1500, 1700), (900, 700), 2), 9, 6)
    assert a is not None and b is not None and a.n == b.n == 54
    assert a.extra["method"] == "classic"
    assert np.abs((a.pixels - [100, 300]) - (b.pixels - [900, 700])).max() < 1e-4
    assert a.extra["sigma_n"] == b.extra["sigma_n"]
    assert np.abs(a.cov_px - b.cov_px).max() < 1e-3 * np.abs(a.cov_px).max()


def test_large_image_reduced_search(real_data):
    """A 6016×4016 image (the mrcal tour's size) holding a 640×480 sample zoomed 5×: found on the
    reduced copy, refined at full size; its corners are the small image's corners mapped by the zoom
    (x' = 5 (x + ½) − ½, cubic zoom)."""
    img = _left(real_data, 1)
    small = detect_chessboard(img, 9, 6)
    zoom = 5
    big = cv2.resize(img, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_CUBIC)
    canvas = np.full((4016, 6016), 128, np.uint8)
    canvas[500:500 + big.shape[0], 1000:1000 + big.shape[1]] = big
    det = detect_chessboard(canvas, 9, 6)
    # (the zoom magnifies the JPEG blocks 5×: a corner whose window they make asymmetric may be
    # dropped as misfit, as the detector documents; the board itself must be found)
    assert det is not None and det.n >= 51 and det.extra["method"].endswith("/4")
    assert set(det.ids.tolist()) <= set(small.ids.tolist())
    mapped = zoom * (small.pixels[np.searchsorted(small.ids, det.ids)] + 0.5) - 0.5 + [1000, 500]
    # the two refinements see different parts of the junction (window radius capped at 12 px, the
    # squares 5× larger here), which on this JPEG differ by ~0.1 px of the small image (0.5 px
    # here; OpenCV's own corners differ from raycal's by that much, tests/test_detect_chessboard.py);
    # the wrong pyramid mapping x' = 4x would put every corner 1.5 px off (half a reduced pixel)
    assert np.median(np.linalg.norm(det.pixels - mapped, axis=1)) < 1.0


def test_native_noise_sigma_equals_numpy(real_data, monkeypatch):
    """The compiled integer median of the Laplacian responses equals the NumPy one exactly."""
    imgs = [_left(real_data, k) for k in (1, 4)]
    imgs.append(np.random.default_rng(3).integers(0, 256, (37, 53)).astype(np.uint8))
    imgs.append(np.ascontiguousarray(imgs[0][100:300:2, 50:400]))
    fast = [noise_sigma(im) for im in imgs]
    monkeypatch.setattr(cv_mod, "_native", None)
    assert fast == [noise_sigma(im) for im in imgs]


def test_final_evaluation_for_diagnostics(real_data):
    """``final=`` hands out the NumPy estimator's last evaluation, at the returned positions (one
    residual and weight per window pixel and corner); the compiled estimator refuses it."""
    gray = _left(real_data, 2)
    g = _classic_grid(gray)
    prep = refine.prepare(gray.astype(np.float64))
    rad = np.clip(0.5 * _local_spacing(g), 2.0, 12.0).ravel()
    fin = {}
    a = refine.refine_symmetric(prep, g.reshape(-1, 2), rad, sigma_n=noise_sigma(gray), final=fin)
    assert np.array_equal(fin["c"], a.pixels)
    assert fin["r"].shape == fin["wt"].shape == (len(rad), fin["kx"].size)
    assert np.all(np.isfinite(fin["r"][fin["wt"] > 0]))
    with pytest.raises(ValueError, match="NumPy"):
        refine.refine_symmetric(prep, g.reshape(-1, 2), rad, sigma_n=1.0, native=True, final={})
