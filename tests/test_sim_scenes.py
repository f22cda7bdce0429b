"""Pose generators, simulated observations, presets and their determinism."""
from __future__ import annotations

import numpy as np
import pytest

from raycal.errors import InputError
from raycal.geometry import so3
from raycal.observations import chessboard_target
from raycal.sim import observe, poses, presets


@pytest.fixture(scope="module")
def fisheye():
    return presets.camera("thesis-fisheye190")


def _normals(P):
    return so3.exp(P[:, :3])[:, :, 2]


def test_hemispheres_radii_visibility_and_no_parallel(fisheye):
    tg = chessboard_target(8, 6, 0.04)
    P = poses.hemispheres(fisheye, tg, 30, (0.5, 0.7, 0.94), seed=1, min_angle_deg=3.0, min_offset=0.05)
    assert P.shape == (30, 6)
    # board centres lie on the three spheres (±5 %), boards fully visible
    C = np.einsum("vij,j->vi", so3.exp(P[:, :3]), poses.board_centre(tg)) + P[:, 3:]
    r = np.linalg.norm(C, axis=-1)
    near = np.min(np.abs(r[:, None] / np.array([0.5, 0.7, 0.94]) - 1), axis=1)
    assert near.max() <= 0.0501
    uv = fisheye.project(np.einsum("vij,nj->vni", so3.exp(P[:, :3]), tg.points) + P[:, None, 3:])
    assert np.all(np.isfinite(uv)) and np.all(fisheye.in_image(uv))
    # boards face the camera: the view direction to the centre is within 40° of the normal
    n = _normals(P)
    cosang = np.sum(n * C, -1) / r
    assert np.all(cosang > np.cos(np.radians(40.01)))
    # no two boards near-parallel and at the same offset
    off = np.sum(n * P[:, 3:], -1)
    for i in range(30):
        for j in range(i):
            assert not (abs(n[i] @ n[j]) > np.cos(np.radians(3.0)) and abs(off[i] - off[j]) < 0.05)
    # the directions spread over the wide field: some boards beyond 60° off-axis
    assert np.degrees(np.arccos(C[:, 2] / r)).max() > 60


def test_generators_deterministic(fisheye):
    tg = chessboard_target(8, 6, 0.04)
    a = poses.hemispheres(fisheye, tg, 10, seed=5)
    b = poses.hemispheres(fisheye, tg, 10, seed=5)
    c = poses.hemispheres(fisheye, tg, 10, seed=6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_rings_for_catadioptric():
    cam = presets.camera("thesis-conic-catadioptric")
    tg = chessboard_target(6, 4, 0.04)
    P = poses.rings(cam, tg, 8, (0.8, 1.0), seed=2)
    C = np.einsum("vij,j->vi", so3.exp(P[:, :3]), poses.board_centre(tg)) + P[:, 3:]
    # the cone mirror looks sideways/backwards: boards around the axis, not in front of the lens
    elev = np.degrees(np.arctan2(-C[:, 2], np.hypot(C[:, 0], C[:, 1])))
    assert np.all(np.abs(elev) < 60)
    az = np.degrees(np.arctan2(C[:, 1], C[:, 0]))
    assert np.ptp(az) > 90                            # spread around the ring


def test_coverage_control_reaches_k():
    cam = presets.camera("thesis-pinhole")
    tg = chessboard_target(9, 6, 0.05)
    P, cnt = poses.with_coverage(cam, tg, k=2, radii=(0.6, 0.8), max_views=80, seed=3)
    assert cnt.min() >= 2
    np.testing.assert_array_equal(cnt, poses.coverage(cam, tg, P))


def test_virtual_plane_set_overlaps_big_board():
    cam = presets.camera("thesis-pinhole")
    big = chessboard_target(16, 12, 0.05)
    small = chessboard_target(6, 4, 0.04)
    bp, rest = poses.virtual_plane_set(cam, big, small, 4, radii=(0.5, 0.6), seed=1)
    q, _, _ = poses.valid_grid(cam)
    cov_big = poses.coverage(cam, big, bp[None], q) > 0
    assert cov_big.mean() > 0.4                        # covers a large image area
    for p in rest:                                     # every further board overlaps it
        c = poses.coverage(cam, small, p[None], q) > 0
        assert (c & cov_big).sum() > 0


def test_observe_noise_outliers_partial():
    cam = presets.camera("thesis-pinhole")
    tg = chessboard_target(9, 6, 0.04)
    P = poses.hemispheres(cam, tg, 20, (0.7, 0.9), seed=0)
    o0, t0 = observe.observe(cam, tg, P)
    assert all(v.cov_px is None for v in o0.views)
    for v, q in zip(o0.views, t0.exact_pixels):
        np.testing.assert_array_equal(v.pixels, q)
    # isotropic noise: residual statistics match sigma, cov_px carries the truth
    o1, t1 = observe.observe(cam, tg, P, noise=0.3, seed=1)
    r = np.concatenate([v.pixels - q for v, q in zip(o1.views, t1.exact_pixels)])
    assert abs(r.std() - 0.3) < 0.03 and abs(r.mean()) < 0.03
    np.testing.assert_allclose(o1.views[0].cov_px[0], 0.09 * np.eye(2))
    # anisotropic with fixed orientation: variance along θ is σ_major²
    th = 0.3
    o2, t2 = observe.observe(cam, tg, P, noise=(0.5, 0.1, th), seed=2)
    r = np.concatenate([v.pixels - q for v, q in zip(o2.views, t2.exact_pixels)])
    u = np.array([np.cos(th), np.sin(th)])
    assert abs(np.std(r @ u) - 0.5) < 0.05 and abs(np.std(r @ np.array([-u[1], u[0]])) - 0.1) < 0.01
    # outliers: flagged points are off by ≥ half the outlier magnitude, others are not
    o3, t3 = observe.observe(cam, tg, P, noise=0.1, outliers=0.05, outlier_px=20, seed=3)
    f = np.concatenate(t3.outliers)
    e = np.concatenate([np.linalg.norm(v.pixels - q, axis=-1) for v, q in zip(o3.views, t3.exact_pixels)])
    assert 0.02 < f.mean() < 0.09
    assert e[f].min() > 9 and e[~f].max() < 1.0
    # partial views: blocks of the grid, at least min_points
    o4, _ = observe.observe(cam, tg, P, partial=1.0, min_points=6, seed=4)
    n = np.array([v.n for v in o4.views])
    assert n.min() >= 6 and (n < 54).mean() > 0.5
    with pytest.raises(InputError):
        observe.observe(cam, tg, P[:, :5])


def test_truth_sidecar(tmp_path):
    res = presets.simulate("thesis-pinhole", views=4, noise=0.2, seed=1)
    observe.write_truth(tmp_path / "t.json", res.observations, res.truth, preset="thesis-pinhole")
    import json
    d = json.loads((tmp_path / "t.json").read_text())
    assert d["format"] == "raycal-sim-truth/1" and len(d["views"]) == 4
    v = d["views"][0]
    R = so3.exp(np.array(v["rvec"]))
    X = res.target.lookup(v["ids"]) @ R.T + np.array(v["tvec"])
    np.testing.assert_allclose(res.camera.project(X), np.array(v["pixels_exact"]), atol=1e-9)


@pytest.mark.parametrize("name", presets.names())
def test_every_preset_simulates_and_is_documented(name):
    doc = presets.__doc__
    assert name in doc
    line = [l for l in doc.splitlines() if l.strip().startswith(name + " ")][0]
    assert "000 " in line or "001 " in line, f"{name}: no thesis section in the preset table"
    cam = presets.camera(name)
    res = presets.simulate(name, views=2, noise=0.1, seed=2)
    assert len(res.observations.views) == 2 and res.poses.shape == (2, 6)
    res2 = presets.simulate(name, views=2, noise=0.1, seed=2)
    for a, b in zip(res.observations.views, res2.observations.views):
        np.testing.assert_array_equal(a.pixels, b.pixels)
    # the exact pixels are the projections of the true poses
    v = res.observations.views[0]
    p = res.poses[0]
    X = res.target.lookup(v.ids) @ so3.exp(p[:3]).T + p[3:]
    np.testing.assert_allclose(cam.project(X), res.truth.exact_pixels[0], atol=1e-9)


def test_unknown_preset():
    with pytest.raises(InputError):
        presets.camera("thesis-nothing")


def test_balanced_covers_the_image_with_exact_count():
    cam = presets.camera("thesis-fisheye190")
    tg = chessboard_target(10, 8, 0.04)
    P = poses.balanced(cam, tg, 115, (0.5, 0.7, 0.94), seed=2)
    assert P.shape == (115, 6)
    c = poses.coverage(cam, tg, P)
    plain = poses.coverage(cam, tg, poses.hemispheres(cam, tg, 115, (0.5, 0.7, 0.94), seed=2))
    # aiming at the least-covered pixels reaches the image border that fully visible boards miss
    assert (c >= 2).mean() > 0.95 and (c >= 2).mean() > (plain >= 2).mean() + 0.2
