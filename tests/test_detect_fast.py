"""The compiled X-junction ring test (raycal.core._detectfast) against the NumPy reference, and the
grid-extends pre-check: the probes skipped by it change no verdict, and the compiled
refinement's conditioning verdicts against the NumPy refinement's."""
import cv2
import numpy as np

import raycal.detect.chessboard as cb
from raycal.detect import detect_chessboard
from raycal.detect.refine import prepare, refine_symmetric, xjunction_ok


def _left(real_data, k=1):
    return cv2.imread(str(real_data / "opencv_samples" / f"left0{k}.jpg"), cv2.IMREAD_GRAYSCALE)


def test_native_ring_test_equals_numpy(real_data):
    # reference: the NumPy ring test of the same function; points everywhere in the image (board
    # corners, squares, edges, margins) and at the border (partly outside rings), radii 1–12 px
    img = _left(real_data).astype(np.float64)
    h, w = img.shape
    rng = np.random.default_rng(3)
    det = detect_chessboard(img.astype(np.uint8), 9, 6)
    pts = np.r_[det.pixels, det.pixels + rng.normal(0, 3, det.pixels.shape),
                rng.uniform([-5, -5], [w + 5, h + 5], (3000, 2)), [[0.0, 0.0], [w - 1.0, h - 1.0]]]
    rad = rng.uniform(1.0, 12.0, len(pts))
    for sigma in (0.5, 2.0, 8.0):
        a = xjunction_ok(img, pts, rad, sigma_n=sigma, native=True)
        b = xjunction_ok(img, pts, rad, sigma_n=sigma, native=False)
        assert np.array_equal(a, b)
    # it is a real test: the refined corners pass, most random points do not
    assert xjunction_ok(img, det.pixels, 10.0, sigma_n=2.0, native=True).all()
    assert xjunction_ok(img, pts[2 * det.n:], rad[2 * det.n:], sigma_n=2.0, native=True).mean() < 0.2


def test_probe_precheck_keeps_the_verdicts(real_data, monkeypatch):
    # the pre-check only skips refinements: with every probe refined (the check before it) the
    # verdict of grid_extends is the same, on the right size (False) and on sub-grids of the
    # board (True: one side continues), on the real subset
    args = []
    orig = cb.grid_extends

    def record(*a, **k):
        args.append((a, k))
        return orig(*a, **k)

    monkeypatch.setattr(cb, "grid_extends", record)
    for k in (1, 6):
        img = _left(real_data, k)
        assert detect_chessboard(img, 9, 6) is not None
        # sub-grids of the board, found by OpenCV, refused by the probes (the board continues)
        for c, r in ((8, 6), (7, 6)):
            assert detect_chessboard(img, c, r) is None
    img = cv2.imread(str(real_data / "ocamcalib" / "Fisheye2" / "Fisheye2_2.jpg"), cv2.IMREAD_GRAYSCALE)
    assert detect_chessboard(img, 6, 8, mirrored=None) is not None
    monkeypatch.setattr(cb, "grid_extends", orig)
    new = [orig(*a, **k) for a, k in args]
    n = {"calls": 0}

    def precheck_passes_all(image, pixels, radius, **k):
        # grid_extends's first two ring tests are the pre-check, the third the real test
        n["calls"] += 1
        if n["calls"] % 3 != 0:
            return np.ones(len(pixels), bool)
        return xjunction_ok(image, pixels, radius, **k)

    monkeypatch.setattr(cb, "xjunction_ok", precheck_passes_all)
    ref = [orig(*a, **k) for a, k in args]
    assert n["calls"] == 3 * len(args)
    assert len(args) >= 6 and any(ref) and not all(ref)
    assert new == ref


def test_native_conditioning_verdicts_equal_numpy(real_data):
    # the compiled refinement decides cond(M) < 1e10 by a cheap bound tr(M) tr(M⁻¹) first and
    # the Jacobi eigenvalues only where it does not pass; reference: the NumPy refinement's
    # eigvalsh test. Starts on edges and in flat squares and margins (ill-conditioned, most of
    # them refused) as well as on corners
    gray = _left(real_data, 2)
    img = gray.astype(np.float64)
    prep = prepare(img)
    det = detect_chessboard(gray, 9, 6)
    rng = np.random.default_rng(7)
    pts = np.r_[det.pixels[:10], rng.uniform([20, 20], [620, 460], (150, 2))]
    rad = np.full(len(pts), 8.0)
    for quadratic in (True, False):
        kw = dict(sigma_n=2.0, max_shift=3.0, quadratic=quadratic, want_cov=False, max_iter=10)
        a = refine_symmetric(prep, pts, rad, native=False, **kw)
        b = refine_symmetric(prep, pts, rad, native=True, **kw)
        assert np.array_equal(a.ok, b.ok)
        assert a.ok[:10].all() and 0.05 < a.ok[10:].mean() < 0.95


def test_native_blur_shift_equals_numpy(real_data, monkeypatch):
    # reference: the NumPy line geometry and blur × curvature shift (the same function with
    # native=False), on the grids refine_grid hands it for OpenCV left images and a fisheye view
    # (curved lines, shifts up to ~0.01 px), with corners dropped at random (missing neighbours,
    # NaN directions and straight-line fallbacks); libm's erf/sin/acos may differ from SciPy's and
    # NumPy's in the last bit, hence 1e-12 relative
    calls = []
    orig = cb.blur_shift_grid

    def record(*a, **k):
        calls.append(a)
        return orig(*a, **k)

    monkeypatch.setattr(cb, "blur_shift_grid", record)
    for k in (1, 4):
        assert detect_chessboard(_left(real_data, k), 9, 6) is not None
    fish = cv2.imread(str(real_data / "ocamcalib" / "Fisheye2" / "Fisheye2_2.jpg"), cv2.IMREAD_GRAYSCALE)
    assert detect_chessboard(fish, 6, 8, mirrored=None) is not None
    rng = np.random.default_rng(5)
    nonzero = 0
    for prep, px, ok, rad in calls:
        for drop in (0.0, 0.15, 0.4):
            okk = ok & (rng.random(ok.shape) >= drop)
            a = orig(prep, px, okk, rad, native=True)
            b = orig(prep, px, okk, rad, native=False)
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-18)
            nonzero += np.count_nonzero(np.abs(b) > 1e-4)
    assert nonzero > 100
