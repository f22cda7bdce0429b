"""The shortcuts of issue 17's fifth detection round give what the plain computations give: the
per-thread work buffers of detect_chessboard (no state leaks between images or threads), the
flat-noise pass reading crops in place (row strides), and corner_covariance's cheap
positive-definiteness test (the eigenvalue test's verdicts)."""
import threading
import weakref

import cv2
import numpy as np

from raycal.core import _boardnoise
from raycal.detect import detect_chessboard
from raycal.detect.covariance import _surely_pd
from raycal.detect.refine import prepare


def _left(real_data, k):
    return cv2.imread(str(real_data / "opencv_samples" / f"left0{k}.jpg"), cv2.IMREAD_GRAYSCALE)


def _same(a, b):
    return np.array_equal(a.ids, b.ids) and np.array_equal(a.pixels, b.pixels) and \
        np.array_equal(a.cov_px, b.cov_px)


def test_work_buffers_keep_detections_independent(real_data):
    # reference: each image detected first on its own; then interleaved (the buffers now hold
    # another image's window, of another size) and from two threads at once: bit-identical
    imgs = [_left(real_data, k) for k in (1, 2, 3, 4)]
    ref = [detect_chessboard(im, 9, 6) for im in imgs]
    assert all(r is not None and r.n == 54 for r in ref)
    again = [detect_chessboard(im, 9, 6) for im in imgs[::-1]][::-1]
    assert all(_same(a, b) for a, b in zip(ref, again))
    out = {}

    def run(i):
        out[i] = [detect_chessboard(imgs[j], 9, 6) for j in (i, i + 2, i)]

    th = [threading.Thread(target=run, args=(i,)) for i in (0, 1)]
    for t in th:
        t.start()
    for t in th:
        t.join()
    for i in (0, 1):
        assert _same(out[i][0], ref[i]) and _same(out[i][1], ref[i + 2]) and _same(out[i][2], ref[i])


def test_work_buffers_never_overwrite_arrays_still_held(real_data, monkeypatch):
    # a wrapper that keeps refine_grid's arguments (as tests replaying calls do): the arrays it
    # holds keep their values through later detections; without such a holder the buffers are
    # reused (the point of them)
    import raycal.detect.chessboard as cb
    held, orig = [], cb.refine_grid

    def keep(gray_f, g, sigma_n, **k):
        held.append((gray_f, gray_f.copy(), k["prep"], k["prep"].img.copy()))
        return orig(gray_f, g, sigma_n, **k)

    monkeypatch.setattr(cb, "refine_grid", keep)
    for k in (1, 2, 3, 1):
        assert detect_chessboard(_left(real_data, k), 9, 6) is not None
    for a, a0, prep, s0 in held:
        assert np.array_equal(a, a0) and np.array_equal(prep.img, s0)
    monkeypatch.setattr(cb, "refine_grid", orig)
    held.clear()
    detect_chessboard(_left(real_data, 3), 9, 6)         # the largest window of the three
    buf = weakref.ref(cb._work.flat["f"])               # (a strong reference would count as a holder)
    for k in (1, 2, 3):
        detect_chessboard(_left(real_data, k), 9, 6)
        assert cb._work.flat["f"] is buf()


def test_prepare_into_buffers_equals_fresh_arrays(real_data):
    # reference: prepare() into new arrays; into (dirty) work buffers the same values
    img = _left(real_data, 1).astype(np.float64)
    p0 = prepare(img)
    out, at = np.full(img.shape, np.nan), np.full(img.shape, 7.0)
    p1 = prepare(img, out=out, at_out=at)
    assert p1.img is out and np.array_equal(p1.img, p0.img)
    assert p1.at_pixels is at and np.array_equal(p1.at_pixels, p0.at_pixels)
    # a buffer of the wrong shape is not used
    p2 = prepare(img, out=np.empty((3, 3)))
    assert np.array_equal(p2.img, p0.img)


def test_flat_noise_reads_crops_in_place(real_data):
    # reference: the same crop as a contiguous copy (the former call); a strided view gives the
    # same sums bit for bit, and a view without contiguous pixels is refused, not misread
    img = _left(real_data, 1).astype(np.float64)
    reg = np.zeros(img.shape, np.uint8)
    reg[60:400, 100:520] = 1
    f, r = img[40:420, 80:560], reg[40:420, 80:560]
    a = _boardnoise.flat_noise(np.ascontiguousarray(f), np.ascontiguousarray(r), 3)
    b = _boardnoise.flat_noise(f, r, 3)
    assert a[1] > 500 and a[1] == b[1] and a[2] == b[2]
    assert np.array_equal(a[0], b[0])
    try:
        _boardnoise.flat_noise(img[40:420:2, 80:560:2], reg[40:420:2, 80:560:2], 3)
    except (ValueError, TypeError):
        pass
    else:
        raise AssertionError("a crop without contiguous pixels was accepted")


def test_cheap_pd_test_never_contradicts_eigvalsh():
    # reference: numpy.linalg.eigvalsh's smallest eigenvalue > 0 (the test corner_covariance
    # used); the cheap test may only say "positive definite" where it holds, and must say it for
    # well-conditioned covariances (else it saves nothing)
    rng = np.random.default_rng(7)
    m = rng.normal(size=(20000, 2, 2))
    m = m @ m.transpose(0, 2, 1)
    m *= rng.choice([1e-9, 1.0, 1e7], (len(m), 1, 1))
    m -= rng.choice([0.0, 1e-12, 1e-3, 1.0], (len(m), 1, 1)) * np.eye(2)
    m[rng.random(len(m)) < 0.02] = np.nan
    ev = np.linalg.eigvalsh(np.where(np.isfinite(m), m, 0.0))[:, 0] > 0
    sp = _surely_pd(m)
    assert not (sp & ~ev).any()
    well = ev & (np.linalg.cond(np.where(np.isfinite(m), m, 1.0)) < 1e3)
    assert sp[well].all() and well.sum() > 5000
