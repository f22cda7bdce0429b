"""raycal's OpenCV-equivalent models against OpenCV itself: 10,000 random points inside each
model's valid domain must project to within 1e-6 px of ``cv2.projectPoints`` (every coefficient
count, with tilt), ``cv2.fisheye.projectPoints`` and ``cv2.omnidir.projectPoints``;
``from_opencv``/``to_opencv`` round-trip; and the back projection is right (or NaN) at the image
corners of a strongly distorted lens where ``cv2.undistortPoints`` is silently wrong."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

import raycal
from raycal.errors import InputError
from raycal.models import registry

N = 10_000
TOL_PX = 1e-6
ZERO3 = np.zeros(3)


def _K(fx, fy, cx, cy, s=0.0):
    return np.array([[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _pinhole_points(rng, r_lim, n=N):
    """Points with normalised image radius uniform in the disc r < r_lim, depths 0.2–50 m."""
    r = r_lim * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    z = np.exp(rng.uniform(np.log(0.2), np.log(50.0), n))
    return np.stack([r * np.cos(phi) * z, r * np.sin(phi) * z, z], -1)


# OpenCV distortion vectors (k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tau_x tau_y), from mild to strong
DIST14 = [
    [-0.291, 0.0864, 6.1e-4, -3.2e-4, -0.0107, 0, 0, 0, 0, 0, 0, 0, 0, 0],
    [0.6, -0.02, 2.1e-4, -4.4e-4, 0.001, 0.95, 0.11, -0.002, 1.3e-3, -2.1e-4, -8.7e-4, 1.5e-4,
     0.0121, -0.0083],
    [-0.05, 0.31, -1.2e-3, 2.2e-3, -0.12, 0.21, 0.42, 0.05, 4.1e-3, -1.1e-3, -3.3e-3, 6e-4,
     0.085, -0.061],
]


@pytest.mark.parametrize("count", [4, 5, 8, 12, 14])
@pytest.mark.parametrize("case", range(len(DIST14)))
def test_pinhole_family_matches_cv2_projectPoints(count, case, rng):
    K = _K(812.4, 790.3, 641.7, 398.2)
    dist = np.array(DIST14[case][:count], dtype=np.float64)
    m = raycal.from_opencv(K, dist, (1280, 800))
    expected_kind = {4: "pinhole", 5: "pinhole", 8: "rational", 12: "rational-thinprism",
                     14: "rational-tilted"}[count]
    assert m.kind == expected_kind
    P = _pinhole_points(rng, min(1.5, 0.98 * m.r_max))
    uv = m.project(P)
    ref, _ = cv2.projectPoints(P, ZERO3, ZERO3, K, dist)
    # inside r < r_max the domain ends only at the field disc (one image diagonal about the
    # image centre, raycal.models.base): finite exactly where OpenCV's pixel lies in it
    inside = m.in_field(ref[:, 0])
    assert inside.mean() > 0.5
    assert np.array_equal(np.all(np.isfinite(uv), -1), inside), \
        "points inside the valid domain must project, the others must be NaN"
    err = np.abs(uv[inside] - ref[inside, 0]).max()
    assert err <= TOL_PX, f"max |raycal - cv2.projectPoints| = {err:.3g} px"


@pytest.mark.parametrize("D", [[0.0181, -0.0052, 0.00087, -6.1e-5], [-0.013, 0.021, -0.011, 0.0024],
                               [0.11, -0.04, 0.012, -0.0015]])
def test_kannala_brandt_matches_cv2_fisheye(D, rng):
    K = _K(458.1, 457.6, 641.3, 511.8)
    D = np.array(D)
    m = raycal.from_opencv(K, D, (1280, 1024), kind="fisheye")
    assert m.kind == "kannala-brandt" and m.theta_max > np.radians(89.5)
    th = np.arccos(rng.uniform(np.cos(np.radians(89.5)), 1.0, N))     # cv2.fisheye: Z > 0 only
    phi = rng.uniform(-np.pi, np.pi, N)
    rad = np.exp(rng.uniform(np.log(0.2), np.log(50.0), N))
    P = rad[:, None] * np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)], -1)
    uv = m.project(P)
    assert np.all(np.isfinite(uv))
    ref, _ = cv2.fisheye.projectPoints(P[:, None, :], ZERO3, ZERO3, K, D)
    err = np.abs(uv - ref[:, 0]).max()
    assert err <= TOL_PX, f"max |raycal - cv2.fisheye.projectPoints| = {err:.3g} px"


@pytest.mark.parametrize("xi,D", [(1.12, [-0.262, 0.0715, 4.1e-4, -2.7e-4]),
                                  (0.78, [-0.05, 0.011, -1.1e-3, 6e-4]),
                                  (1.63, [0.12, -0.03, 2e-4, 3e-4])])
def test_mei_matches_cv2_omnidir(xi, D, rng):
    K = _K(735.4, 734.9, 639.6, 401.3, s=0.21)
    D = np.array(D)
    m = raycal.from_opencv(K, D, (1280, 800), kind="omnidir", xi=xi)
    assert m.kind == "mei"
    s_max, w = m._derived()
    # directions uniform on the sphere, kept where they are strictly inside the domain (checked
    # independently of the model's own mask) and land within a few image widths (|m| < 3; near
    # Z = -xi|X| pixels grow without bound and only relative round-off could be compared)
    v = rng.normal(size=(4 * N, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    mm = v[:, :2] / (v[:, 2:] + xi)
    inside = (v[:, 2] > -w + 1e-3) & (np.sum(mm * mm, -1) < min(9.0, 0.98 * s_max))
    v = v[inside][:N]
    assert len(v) == N
    P = v * np.exp(rng.uniform(np.log(0.2), np.log(50.0), N))[:, None]
    uv = m.project(P)
    ref, _ = cv2.omnidir.projectPoints(P[None], ZERO3, ZERO3, K, xi, D[None])
    # the domain also ends at the field disc (raycal.models.base): finite exactly where OpenCV's
    # pixel lies in it
    inside = m.in_field(ref[0])
    assert inside.mean() > 0.5
    assert np.array_equal(np.all(np.isfinite(uv), -1), inside)
    err = np.abs(uv[inside] - ref[0][inside]).max()
    assert err <= TOL_PX, f"max |raycal - cv2.omnidir.projectPoints| = {err:.3g} px"


# -- from_opencv / to_opencv -----------------------------------------------------------------
ROUND_TRIP = [
    dict(K=_K(800, 801, 640, 400), dist=DIST14[1][:4], image_size=(1280, 800), kind="pinhole"),
    dict(K=_K(800, 801, 640, 400), dist=DIST14[1][:5], image_size=(1280, 800), kind="pinhole"),
    dict(K=_K(800, 801, 640, 400), dist=DIST14[1][:8], image_size=(1280, 800), kind="pinhole"),
    dict(K=_K(800, 801, 640, 400), dist=DIST14[1][:12], image_size=(1280, 800), kind="pinhole"),
    dict(K=_K(800, 801, 640, 400), dist=DIST14[1], image_size=(1280, 800), kind="pinhole"),
    dict(K=_K(458, 457, 641, 511), dist=[0.02, -0.005, 8e-4, -6e-5], image_size=(1280, 1024),
         kind="fisheye"),
    dict(K=_K(735, 734, 639, 401, s=0.2), dist=[-0.26, 0.07, 4e-4, -3e-4],
         image_size=(1280, 800), kind="omnidir", xi=1.1),
]


@pytest.mark.parametrize("spec", ROUND_TRIP, ids=lambda s: f"{s['kind']}{len(s['dist'])}")
def test_from_opencv_to_opencv_round_trip(spec):
    m = raycal.from_opencv(**spec)
    o = m.to_opencv()
    assert o["kind"] == spec["kind"]
    np.testing.assert_array_equal(o["K"], spec["K"])
    n = len(spec["dist"])
    np.testing.assert_array_equal(o["dist"][:n], spec["dist"])
    assert np.all(o["dist"][n:] == 0)                       # 4 coefficients come back as 5
    assert tuple(o["image_size"]) == tuple(spec["image_size"])
    if spec["kind"] == "omnidir":
        assert o["xi"] == spec["xi"]
    m2 = raycal.from_opencv(**o)
    assert m2.kind == m.kind and m2.image_size == m.image_size
    assert np.array_equal(m2.params, m.params)
    assert m2.to_opencv().keys() == o.keys()


@pytest.mark.parametrize("kwargs,needle", [
    (dict(K=_K(800, 800, 640, 400), dist=np.zeros(6), image_size=(1280, 800)), "4, 5, 8, 12 or 14"),
    (dict(K=_K(800, 800, 640, 400, s=1.0), dist=np.zeros(5), image_size=(1280, 800)), "skew"),
    (dict(K=_K(800, 800, 640, 400, s=1.0), dist=np.zeros(4), image_size=(1280, 800),
          kind="fisheye"), "alpha"),
    (dict(K=_K(800, 800, 640, 400), dist=np.zeros(4), image_size=(1280, 800), kind="omnidir"),
     "needs xi"),
    (dict(K=_K(-800, 800, 640, 400), dist=np.zeros(5), image_size=(1280, 800)), "positive"),
    (dict(K=np.eye(2), dist=np.zeros(5), image_size=(1280, 800)), "3x3"),
    (dict(K=_K(800, 800, 640, 400), dist=[np.nan] * 5, image_size=(1280, 800)), "NaN"),
    (dict(K=_K(800, 800, 640, 400), dist=np.zeros(5), image_size=(0, 800)), "positive"),
    (dict(K=_K(800, 800, 640, 400), dist=np.zeros(5), image_size=(1280, 800), kind="scara"),
     "kind must be"),
])
def test_from_opencv_rejects_bad_input(kwargs, needle):
    with pytest.raises(InputError, match=needle):
        raycal.from_opencv(**kwargs)


# -- back projection at the border of a strongly distorted lens -------------------------------
def test_backprojection_correct_or_nan_where_cv2_undistortPoints_is_wrong():
    """Barrel lens k1 = -0.35 on a 1280x800 sensor, f = 500 px: r ↦ r(1 - 0.35 r²) peaks at
    r_max = 1/√1.05, whose image (normalised radius 0.651) lies inside the image, so the corners
    have no preimage at all. raycal returns exact rays inside and NaN outside; cv2.undistortPoints
    returns finite, wrong rays in both places."""
    K = _K(500.0, 500.0, 639.5, 399.5)
    dist = np.array([-0.35, 0.0, 0.0, 0.0, 0.0])
    m = raycal.from_opencv(K, dist, (1280, 800))
    assert m.r_max == pytest.approx(1 / np.sqrt(1.05), rel=1e-12)
    rd_max = m.r_max * (1 - 0.35 * m.r_max ** 2)
    w, h = m.image_size
    x, y = np.meshgrid(np.linspace(-0.5, w - 0.5, 129), np.linspace(-0.5, h - 0.5, 81))
    q = np.stack([x.ravel(), y.ravel()], -1)
    rd = np.hypot(q[:, 0] - 639.5, q[:, 1] - 399.5) / 500.0

    L = m.backproject(q)
    ours = np.all(np.isfinite(L), -1)
    # NaN exactly where no preimage exists (a thin band of round-off width around the limit)
    assert not np.any(ours & (rd >= rd_max))
    assert np.all(ours[rd < rd_max * (1 - 1e-6)])
    # where valid: exact
    err_ours = np.linalg.norm(m.project(L[ours, :3]) - q[ours], axis=-1)
    assert err_ours.max() < 1e-9

    und = cv2.undistortPoints(q[:, None, :], K, dist)[:, 0]
    assert np.all(np.isfinite(und))                  # OpenCV answers everywhere ...
    P_cv = np.concatenate([und, np.ones((len(und), 1))], -1)
    reproj, _ = cv2.projectPoints(P_cv, ZERO3, ZERO3, K, dist)
    err_cv = np.linalg.norm(reproj[:, 0] - q, axis=-1)
    # ... silently wrong inside the valid region near its border (fixed-point iteration did not
    # converge) and necessarily wrong at the corners, which no ray reaches
    near_border = ours & (rd > 0.9 * rd_max)
    assert err_cv[near_border].max() > 1.0
    assert err_cv[~ours].min() > 1.0
    # the rays themselves: OpenCV's differ from the true ones by degrees near the border
    d_true = L[near_border, :3]
    d_cv = P_cv[near_border] / np.linalg.norm(P_cv[near_border], axis=-1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(d_true * d_cv, -1), -1, 1)))
    assert ang.max() > 1.0


def test_registered_opencv_models_have_to_opencv():
    for name in ("pinhole", "rational", "rational-thinprism", "rational-tilted",
                 "kannala-brandt", "mei"):
        m = registry.get(name).example_model()
        o = m.to_opencv()
        m2 = raycal.from_opencv(**o)
        assert m2.kind == name and np.array_equal(m2.params, m.params)
