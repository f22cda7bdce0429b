"""Ray-traced catadioptric cameras: exact forward/back agreement, centrality, the thesis caustic
centre (000 §4.2.1.2), occlusion masks, model-file round trip."""
from __future__ import annotations

import numpy as np
import pytest

import raycal
from raycal.geometry import plucker
from raycal.sim import presets
from raycal.sim.mirrors import hyperbolic, mirror_camera

from conftest import numeric_jacobian

CAM = dict(presets.PINHOLE_000)
A = 0.0125
B = float(np.sqrt(0.02 ** 2 - A ** 2))


def _random_pixels(m, n, seed=0):
    w, h = m.image_size
    return np.random.default_rng(seed).uniform([-0.5, -0.5], [w - 0.5, h - 0.5], (n, 2))


def _roundtrip(m, n=600, dist=(0.3, 2.0, 20.0), seed=0):
    q = _random_pixels(m, n, seed)
    L = m.backproject(q)
    ok = np.all(np.isfinite(L), -1)
    errs = []
    for s in dist:
        P = plucker.foot_point(L[ok]) + s * L[ok, :3]
        q2 = m.project(P)
        errs.append(np.linalg.norm(q2 - q[ok], axis=-1))
    return ok, np.concatenate(errs)


MIRRORS = [
    ("hyper-offaxis", lambda: hyperbolic(A, B, CAM, (1024, 768), camera_offset=0.01,
                                         rvec=(0.03, -0.02, 0.01), dt=(0.002, -0.001, 0.0))),
    ("hyper-central", lambda: hyperbolic(A, B, CAM, (1024, 768))),
    ("parabola-misaligned", lambda: mirror_camera({"type": "paraboloid", "f": 0.02}, CAM, (1024, 768), 0.06,
                                                  rvec=(0.02, 0.01, 0.0), dt=(0.001, 0.0, 0.0))),
    ("cone-misaligned", lambda: mirror_camera({"type": "cone", "half_angle": 60.0}, CAM, (1024, 768), 0.15,
                                              rvec=(0.0, 0.02, 0.0), dt=(0.001, 0.0, 0.0))),
    ("sphere-fisheye", lambda: mirror_camera({"type": "sphere", "radius": 0.05},
                                             {"kind": "equidistant", "fx": 800.0, "fy": 800.0, "cx": 512.0, "cy": 384.0},
                                             (1024, 768), 0.03, rvec=(0.01, 0.0, 0.0))),
    ("thesis-conic-realistic", lambda: presets.camera("thesis-conic-realistic")),
]


@pytest.mark.parametrize("make", [m[1] for m in MIRRORS], ids=[m[0] for m in MIRRORS])
def test_forward_back_agree_1e9(make):
    m = make()
    ok, err = _roundtrip(m)
    assert ok.mean() > 0.5
    assert np.all(np.isfinite(err)), "forward projection failed for some points"
    assert err.max() < 1e-9, f"max forward/back disagreement {err.max():.3g} px"
    L = m.backproject(_random_pixels(m, 200, 3))
    L = L[np.all(np.isfinite(L), -1)]
    np.testing.assert_allclose(np.linalg.norm(L[:, :3], axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(plucker.constraint(L), 0.0, atol=1e-15)


def test_reflection_law_and_ray_direction():
    m = presets.camera("thesis-hypercatadioptric")
    q = _random_pixels(m, 100, 5)
    X, r = m._trace(q)
    d = m._inner_rays(q)
    # incidence and reflection angles to the normal are equal, and r lies in the plane (d, n)
    Xm = (X - m._t) @ m._R
    n = Xm @ m._A + m._b
    n = (n / np.linalg.norm(n, axis=-1, keepdims=True)) @ m._R.T
    np.testing.assert_allclose(np.abs(np.sum(d * n, -1)), np.abs(np.sum(r * n, -1)), atol=1e-13)
    np.testing.assert_allclose(np.sum(np.cross(d, n) * r, -1), 0.0, atol=1e-13)
    # the mirror point lies on the inner camera's ray and on the mirror quadric
    np.testing.assert_allclose(np.linalg.norm(np.cross(X, d), axis=-1), 0.0, atol=1e-15)
    Q = np.sum(Xm * (Xm @ m._A), -1) + 2 * Xm @ m._b + m._c
    np.testing.assert_allclose(Q, 0.0, atol=1e-12)
    # thesis: around the image centre the rays point against the pinhole's principal axis
    _, rc = m._trace(np.array([[512.0, 384.0], [600.0, 300.0]]))
    assert np.all(rc[:, 2] < -0.8)


def test_aligned_hyperbola_at_focus_is_central():
    m = hyperbolic(A, B, CAM, (1024, 768))
    assert m.central
    q = _random_pixels(m, 2000, 1)
    L = m.backproject(q)
    # origin = mirror focus F1: every line passes within 1e-9 m of it (moment ≈ 0)
    dist = plucker.point_distance(L, np.zeros(3))
    assert dist.max() < 1e-9
    np.testing.assert_allclose(m.viewpoint(), 0.0, atol=1e-15)
    # in the pinhole's frame the single point is F1, 2c = 40 mm in front of the camera at F2
    m0 = hyperbolic(A, B, CAM, (1024, 768), origin=(0.0, 0.0, 0.0))
    L0 = m0.backproject(q)
    F1 = np.array([0.0, 0.0, 2 * 0.02])
    assert plucker.point_distance(L0, F1).max() < 1e-9


def test_thesis_hypercatadioptric_noncentral_and_caustic_centre():
    m = presets.camera("thesis-hypercatadioptric")
    assert not m.central
    x, y = np.meshgrid(np.arange(0, 1024, 2.0), np.arange(0, 768, 2.0))
    L = m.backproject(np.stack([x.ravel(), y.ravel()], -1))
    assert np.all(np.isfinite(L))
    Pc = plucker.closest_point(L)
    d = plucker.point_distance(L, Pc)
    assert d.max() > 1e-4, "rays should miss a common point by more than 0.1 mm"
    # thesis 000 L1811: (0, 0, 51.28) mm in the pinhole's frame; the least-squares point of
    # the dense pixel grid is 51.269 mm (the thesis value depends on its pixel sample)
    np.testing.assert_allclose(Pc[:2] * 1000, 0.0, atol=1e-3)
    assert abs(Pc[2] * 1000 - 51.28) < 0.02
    np.testing.assert_allclose(m.caustic_centre(2.0), Pc, atol=1e-12)
    assert m.metadata["preset"] == "thesis-hypercatadioptric" and "4.2.1.2" in m.metadata["reproduces"]


def test_conic_tip_maps_to_x512_and_realistic_masks():
    m = presets.camera("thesis-conic")
    # the inner ray through the principal point hits the tip (150 mm along the axis)
    X, _ = m._trace(np.array([[512.0, 384.0 + 1e-9]]))
    np.testing.assert_allclose(X[0], [0, 0, 0.15], atol=1e-9)
    mr = presets.camera("thesis-conic-realistic")
    q = np.array([[512.0 + 30, 384.0], [512.0 + 50, 384.0], [512.0, 384.0 + 379], [512.0 + 300, 384.0 + 300]])
    L = mr.backproject(q)
    assert np.isnan(L[0]).all() and np.isfinite(L[1]).all() and np.isfinite(L[2]).all()
    assert np.isnan(L[3]).all()
    valid = mr.valid_pixels(q)
    assert valid.tolist() == [False, True, True, False]
    # points seen through a masked pixel project to NaN
    Lu = mr._lines(q, masked=False)
    P = plucker.foot_point(Lu) + 2.0 * Lu[:, :3]
    uv = mr.project(P)
    assert np.isnan(uv[0]).all() and np.isnan(uv[3]).all()
    np.testing.assert_allclose(uv[1], q[1], atol=1e-9)


def test_points_behind_or_invisible_are_nan():
    m = presets.camera("thesis-hypercatadioptric")
    # rays go backwards: a point in front of the pinhole, beyond the mirror, is not seen
    uv = m.project(np.array([[0.0, 0.0, 5.0], [0.3, 0.2, -2.0]]))
    assert np.isnan(uv[0]).all()
    assert np.isfinite(uv[1]).all()


def test_jacobians_match_finite_differences():
    m = presets.camera("thesis-hypercatadioptric")
    q = np.array([[300.0, 200.0], [700.5, 600.25]])
    L, Jq, Jt = m.backproject(q, jacobians=True)
    assert Jt.shape == (2, 6, 0)
    for k in range(2):
        Jn = numeric_jacobian(lambda x: m.backproject(x[None])[0], q[k], eps=1e-4)
        np.testing.assert_allclose(Jq[k], Jn, rtol=1e-6, atol=1e-9)
    P = plucker.foot_point(L) + 1.5 * L[:, :3]
    uv, JP, Jt = m.project(P, jacobians=True)
    for k in range(2):
        Jn = numeric_jacobian(lambda X: m.project(X[None])[0], P[k], eps=1e-6)
        np.testing.assert_allclose(JP[k], Jn, rtol=1e-5, atol=1e-5 * np.abs(Jn).max())


@pytest.mark.parametrize("name", ["thesis-hypercatadioptric", "thesis-conic-realistic"])
def test_modelfile_roundtrip(name, tmp_path):
    m = presets.camera(name)
    raycal.save(m, tmp_path / "m.json")
    m2 = raycal.load(tmp_path / "m.json")
    assert m2.kind == "catadioptric" and m2.config == m.config and m2.central == m.central
    q = _random_pixels(m, 300, 2)
    np.testing.assert_array_equal(m2.backproject(q), m.backproject(q))


def test_bad_config_rejected():
    from raycal.sim.mirrors import Catadioptric
    with pytest.raises(ValueError):
        Catadioptric((), (100, 100), config={"mirror": {"type": "ellipsoid"}})
