"""The Python face of the runtime: Rectifier (maps, accuracy vs a float64 remap, memory, views),
C2W directions vs the extended-omni model, and the ``raycal undistort`` command."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import raycal
from raycal.models import registry
from raycal.runtime.rectify import Rectifier, reference_remap
from conftest import cli_env

ROOT = Path(__file__).resolve().parents[1]


def _image(w, h, channels=1, seed=0, dtype=np.uint8):
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    base = (base - base.min()) / np.ptp(base)
    img = np.stack([np.roll(base, 17 * c, axis=1) for c in range(channels)], -1) if channels > 1 else base
    scale = 255 if dtype == np.uint8 else 65535
    return np.round(img * scale).astype(dtype)


@pytest.fixture(scope="module")
def pin_rect():
    m = registry.get("pinhole").example_model()
    return m, Rectifier(m)


def test_maps_match_the_model(pin_rect):
    m, r = pin_rect
    mx, my = r.maps()
    w, h = r.size
    ys, xs = np.mgrid[0:h:37, 0:w:41]
    q = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    exact = r.exact_map(q)
    got = np.stack([mx[ys.ravel(), xs.ravel()], my[ys.ravel(), xs.ravel()]], 1)
    err = np.linalg.norm(got - exact, axis=1)
    assert np.max(err) <= r.threshold_px + 1e-4
    # the target view is the pinhole with the model's own focal length on the axis
    assert r.focal == pytest.approx(np.mean(m.params[:2]), rel=1e-3)
    d = m.backproject(exact)[:, :3]
    np.testing.assert_allclose(d, r.rays(q), atol=1e-4)


@pytest.mark.parametrize("channels,dtype", [(1, np.uint8), (3, np.uint8), (1, np.uint16), (3, np.uint16)])
def test_output_matches_float64_remap(pin_rect, channels, dtype):
    m, r = pin_rect
    w, h = m.image_size
    img = _image(w, h, channels, dtype=dtype)
    out = r(img)
    assert out.dtype == dtype and out.shape == img.shape
    mx, my = r.maps()
    ref = reference_remap(img, mx, my)
    scale = 1 if dtype == np.uint8 else 257            # grey levels of 8-bit
    diff = np.abs(out.astype(float) - ref) / scale
    # exact fractional weights (no coordinate quantisation): only the final rounding (½) remains,
    # plus float round-off (≤ ~1e-4 grey levels for 8-bit)
    assert diff.max() <= 0.5 + 1e-3, diff.max()
    assert diff.mean() < 0.26                          # rounding alone: E|U(−½, ½)| = 0.25
    # against the exact (float64 model) map: the tables' ≤ threshold map error only
    yy, xx = np.mgrid[0:h, 0:w]
    E = r.exact_map(np.stack([xx.ravel(), yy.ravel()], 1).astype(float))
    ref64 = reference_remap(img, E[:, 0].reshape(h, w), E[:, 1].reshape(h, w))
    d64 = np.abs(out.astype(float) - ref64) / scale
    assert d64.mean() < 0.3 and d64.max() < 1.5


def test_threads_and_cv2_agree(pin_rect):
    m, r = pin_rect
    img = _image(*m.image_size, 3)
    a, b = r(img, threads=1), r(img, threads=2)
    assert np.array_equal(a, b)
    mx, my = r.maps()
    cv = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    inner = (slice(20, -20), slice(20, -20))
    assert np.abs(cv[inner].astype(int) - a[inner]).max() <= 2     # cv2: 1/32 px weights


def test_output_into_a_given_buffer(pin_rect):
    """``out=``: the same pixels written in place (a video loop allocates nothing per frame); a
    buffer of the wrong shape, type or one overlapping the input is refused with InputError."""
    m, r = pin_rect
    img = _image(*m.image_size, 3)
    fresh = r(img)
    buf = np.full_like(fresh, 99)
    assert r(img, out=buf) is buf
    assert np.array_equal(buf, fresh)
    for bad in (np.empty(fresh.shape[:2], np.uint8), np.empty(fresh.shape, np.uint16),
                np.empty((fresh.shape[0], fresh.shape[1] * 2, 3), np.uint8)[:, ::2], img):
        with pytest.raises(raycal.errors.InputError):
            r(img, out=bad)


def test_memory_is_tiny_vs_cv2_fixed_point_maps(pin_rect):
    m, r = pin_rect
    w, h = r.size
    cv_bytes = w * h * (4 + 2)                      # CV_16SC2 + CV_16UC1 interpolation table
    assert r.memory()["total_bytes"] <= 0.02 * cv_bytes


def test_wide_views_and_crop():
    m = registry.get("kannala-brandt").example_model()
    for view in ("cylindrical", "equirectangular"):
        r = Rectifier(m, view=view, size=(480, 360))
        mx, my = r.maps()
        ys, xs = np.mgrid[5:360:23, 5:480:29]
        q = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
        src = np.stack([mx[ys.ravel(), xs.ravel()], my[ys.ravel(), xs.ravel()]], 1)
        ok = (src[:, 0] > 0) & (src[:, 1] > 0) & (src[:, 0] < m.image_size[0] - 1) & (src[:, 1] < m.image_size[1] - 1)
        assert ok.mean() > 0.3
        d = m.backproject(src[ok])[:, :3]
        ang = np.degrees(np.arccos(np.clip(np.sum(d * r.rays(q[ok]), 1), -1, 1)))
        assert np.max(ang) < 0.1, (view, np.max(ang))
    # crop: every output pixel of the pinhole view sees the image
    r = Rectifier(registry.get("pinhole").example_model(), focal="crop", size=(320, 200))
    mx, my = r.maps()
    assert mx.min() >= -0.6 and my.min() >= -0.6 and mx.max() <= 1279.6 and my.max() <= 799.6
    with pytest.raises(raycal.InputError):
        Rectifier(m, focal="all")                   # > 180°: cannot be a pinhole view


def test_directions_match_extended_omni():
    """C2W of the runtime (Eq 3.43 general, Eq 3.47 square-root-free) equals the extended-omni
    model's back projection (APs zero: the unified model)."""
    from raycal.core import _runtime as rt
    cls = registry.get("extended-omni")
    m0 = cls.example_model()
    names = list(m0.names())
    for a2, kind in ((m0.params[names.index("a2")], 1), (1.0, 2), (1.0, 1)):
        p = m0.params.copy()
        for k in ("A1", "A2", "A3", "B1", "B2"):
            p[names.index(k)] = 0.0
        p[names.index("a2")] = a2
        m = m0.with_params(p)
        w, h = m.image_size
        q = np.stack(np.meshgrid(np.linspace(0, w - 1, 23), np.linspace(0, h - 1, 19)), -1).reshape(-1, 2)
        L = m.backproject(q)
        ok = np.all(np.isfinite(L), 1)
        a1, xo, yo = (m.params[names.index(k)] for k in ("a1", "xo", "yo"))
        d = rt.directions(np.ascontiguousarray(q[ok]), a1, a1, xo, yo, 0.0, kind, a2)
        np.testing.assert_allclose(d, L[ok, :3], atol=1e-10)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "raycal", *args], capture_output=True, text=True,
                          cwd=ROOT, env=cli_env())


def test_cli_undistort(tmp_path):
    m = registry.get("pinhole").example_model()
    raycal.save(m, tmp_path / "cam.json")
    w, h = m.image_size
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"img{i}.png"), _image(w, h, 3, seed=i))
    r = _cli("undistort", str(tmp_path / "cam.json"), str(tmp_path / "img0.png"), str(tmp_path / "img1.png"),
             "-o", str(tmp_path / "out"), "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["images"] == 2
    a = cv2.imread(str(tmp_path / "out" / "img0.png"))
    np.testing.assert_array_equal(a, Rectifier(m, threshold_px=0.02)(cv2.imread(str(tmp_path / "img0.png"))))
    # wrong size: exit 2, one line, no output written
    cv2.imwrite(str(tmp_path / "small.png"), _image(64, 48))
    r = _cli("undistort", str(tmp_path / "cam.json"), str(tmp_path / "small.png"), "-o", str(tmp_path / "o2"), "--json")
    assert r.returncode == 2 and "64x48" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o2" / "small.png").exists()
    (tmp_path / "junk.png").write_bytes(b"not an image")
    r = _cli("undistort", str(tmp_path / "cam.json"), str(tmp_path / "junk.png"), "-o", str(tmp_path / "o3"))
    assert r.returncode == 2 and "cannot be read" in r.stderr
