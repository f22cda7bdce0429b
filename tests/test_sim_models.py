"""The simulation-only camera models: panomorph-like lens and the blob distortion wrapper
(the generic model tests also cover both through their ``example``)."""
from __future__ import annotations

import numpy as np
import pytest

import raycal
from raycal.sim import presets
from raycal.sim.blobs import thesis_pair, wrap


def test_panomorph_fov_asymmetry_resolution():
    m = presets.camera("panomorph")
    assert m.kind == "panomorph" and m.central and m.image_size == (2592, 1944)
    # 182° field of view: rays at 90.9° project, 91.1° do not
    for phi in np.linspace(-np.pi, np.pi, 13):
        P = np.array([[np.sin(np.radians(t)) * np.cos(phi), np.sin(np.radians(t)) * np.sin(phi),
                       np.cos(np.radians(t))] for t in (90.9, 91.1)])
        uv = m.project(P)
        assert np.isfinite(uv[0]).all() and np.isnan(uv[1]).all()
    # not rotationally symmetric: the image radius of the 80° cone depends on the azimuth
    phi = np.linspace(-np.pi, np.pi, 73)
    t = np.radians(80.0)
    P = np.stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.full_like(phi, np.cos(t))], -1)
    uv = m.project(P) - m.params[2:4]
    rx = np.abs(uv[np.abs(np.cos(phi)) > 0.999, 0])
    assert np.ptp(rx) > 20                          # left/right radii differ by > 20 px
    # elliptical: horizontal and vertical radii differ
    assert abs(np.abs(uv[:, 0]).max() - np.abs(uv[:, 1]).max()) > 150
    # locally varying resolution: px per degree along the x axis peaks between centre and rim
    th = np.radians(np.linspace(1, 90, 90))
    P = np.stack([np.sin(th), 0 * th, np.cos(th)], -1)
    x = m.project(P)[:, 0]
    res = np.diff(x)
    k = int(np.argmax(res))
    assert 10 < k < 80
    assert 600 < x[k] - m.params[2] < 900           # the peak ≈ 750 px from the centre


def test_blobs_pair_shape_and_inverse():
    base = presets.camera("thesis-mpc")
    m = presets.camera("thesis-mpc-blobs")
    assert m.kind == "blobs" and m.central
    blobs = thesis_pair(base.image_size)
    q = np.random.default_rng(0).uniform([0, 0], [1279, 719], (3000, 2))
    L = base.backproject(q)
    P = np.cross(L[:, :3], L[:, 3:]) + 3.0 * L[:, :3]
    d = m.project(P) - base.project(P)
    # y only, amplitude 8 px at the centres, zero outside 175 px
    assert np.abs(d[:, 0]).max() < 1e-12
    r = np.min([np.linalg.norm(base.project(P) - np.asarray(b["centre"]), axis=-1) for b in blobs], axis=0)
    assert (r > 175.0).sum() > 1000 and np.all(np.abs(d[r > 175.0, 1]) < 1e-12)
    assert np.all(np.abs(d[r < 100.0, 1]) > 1.0)
    Pc = base.backproject(np.array([b["centre"] for b in blobs]))
    dc = m.project(Pc[:, :3]) - np.array([b["centre"] for b in blobs])
    np.testing.assert_allclose(dc, [[0, 8.0], [0, -8.0]], atol=1e-9)
    assert np.abs(d[:, 1]).max() <= 8.0 + 1e-9
    # exact inverse
    Lm = m.backproject(q)
    Pm = np.cross(Lm[:, :3], Lm[:, 3:]) + 2.0 * Lm[:, :3]
    assert np.abs(m.project(Pm) - q).max() < 1e-9


def test_blobs_on_a_raytraced_mirror_and_file_roundtrip(tmp_path):
    base = presets.camera("thesis-hypercatadioptric")
    m = wrap(base, [{"centre": [300.0, 300.0], "radius": 175.0, "amplitude": [0.0, 8.0]}])
    assert not m.central
    raycal.save(m, tmp_path / "b.json")
    m2 = raycal.load(tmp_path / "b.json")
    q = np.random.default_rng(1).uniform([0, 0], [1023, 767], (200, 2))
    np.testing.assert_array_equal(m2.backproject(q), m.backproject(q))
    L = m.backproject(q)
    P = np.cross(L[:, :3], L[:, 3:]) + 1.5 * L[:, :3]
    assert np.abs(m.project(P) - q).max() < 1e-9


def test_cone_profile_blob_values_jacobian_and_inverse():
    """The other reading of 001 L2151, w(s) = 1 − s³: exact values along a radius, ∂Δ/∂p against
    central differences (away from the rim's kink), exact inverse, and the stricter invertibility
    bound (g = 3)."""
    from raycal.sim.blobs import _blob_terms
    base = presets.camera("thesis-mpc")
    blobs = thesis_pair(base.image_size, profile="cone")
    c = np.asarray(blobs[0]["centre"])
    s = np.array([0.0, 0.25, 0.5, 0.9, 1.2])
    q = c + np.stack([s * 175.0, np.zeros_like(s)], 1)
    D, J = _blob_terms(q, blobs)
    np.testing.assert_allclose(D[:, 1], 8.0 * np.where(s < 1, 1 - s ** 3, 0.0), atol=1e-12)
    rng = np.random.default_rng(3)
    p = c + rng.uniform(-150, 150, (200, 2))
    p = p[np.abs(np.linalg.norm(p - c, axis=1) - 175.0) > 1.0]
    _, J = _blob_terms(p, blobs)
    h = 1e-5
    for k in range(2):
        e = np.zeros(2); e[k] = h
        num = (_blob_terms(p + e, blobs)[0] - _blob_terms(p - e, blobs)[0]) / (2 * h)
        np.testing.assert_allclose(J[..., k], num, atol=1e-8)
    m = wrap(base, blobs)
    qq = rng.uniform([0, 0], [1279, 719], (2000, 2))
    L = m.backproject(qq)
    P = np.cross(L[:, :3], L[:, 3:]) + 2.0 * L[:, :3]
    assert np.abs(m.project(P) - qq).max() < 1e-9
    with pytest.raises(ValueError):      # g|A|/R = 3 · 55 / 175 ≥ 0.9, fine for the smooth profile
        wrap(base, [{"centre": [600.0, 300.0], "radius": 175.0, "amplitude": [0.0, 55.0], "profile": "cone"}])
    wrap(base, [{"centre": [600.0, 300.0], "radius": 175.0, "amplitude": [0.0, 55.0]}])


def test_blobs_reject_noninvertible():
    base = presets.camera("thesis-mpc")
    with pytest.raises(ValueError):
        wrap(base, [{"centre": [600.0, 300.0], "radius": 20.0, "amplitude": [0.0, 15.0]}])


def test_ray_data_noise_matches_sigma():
    from raycal.sim.rays import grid, ray_data
    cam = presets.camera("thesis-conic-realistic")
    q = grid(cam, 48)
    assert len(q) > 100 and cam.valid_pixels(q).all()
    L0 = ray_data(cam, q)
    np.testing.assert_array_equal(L0, cam.backproject(q))
    Ln = ray_data(cam, q, 0.5, seed=3)
    ok = np.all(np.isfinite(Ln), -1)
    # reproject the noisy rays: their pixels scatter around q with sigma 0.5
    P = np.cross(Ln[ok, :3], Ln[ok, 3:]) + 2.0 * Ln[ok, :3]
    e = cam.project(P) - q[ok]
    assert abs(e.std() - 0.5) < 0.06 and abs(e.mean()) < 0.06
