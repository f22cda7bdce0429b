"""Every model enforces its valid domain (issue 11, "Valid domain"): NaN outside, in ``project``
and ``backproject`` and in the compiled kernels alike, and nothing changes inside.

The domain is the model's own (behind the camera, the monotonic limit of its radial map, folds)
and ends at the field disc of ``raycal.models.base`` (one image diagonal about the image
centre). The issue's examples: the pinhole of OpenCV's sample calibration has a radial map that
never stops increasing, so only the field stops ``project([[10, 0, 1]])`` (1.3e9 px) and
``backproject([[-5000, -5000]])`` (a ray) from returning numbers."""
from __future__ import annotations

import functools

import cv2
import numpy as np
import pytest

import raycal
from raycal.models import _native, registry
from raycal.models.base import CentralModel
from raycal.solver import lm
from raycal.solver.problem import ResidualProblem

NO_FIELD = (0.0, 0.0, np.inf)
#: the perspective models (x = X/Z): nothing at or behind Z = 0
PERSPECTIVE = ["pinhole", "rational", "rational-thinprism", "rational-tilted", "brown-fraser",
               "brown-fryer", "tschebycheff", "legendre", "fourier"]


def _with_example():
    out = []
    for n in registry.names():
        if registry.get(n).example is not None:
            out.append(n)
    return out


WITH_EXAMPLE = _with_example()


@functools.lru_cache(maxsize=None)
def _example(name):
    return registry.get(name).example_model()


def _paths():
    """The compiled kernels (when built) and the NumPy reference."""
    yield "native"
    with _native.python_only():
        yield "python"


def _sphere(n=120):
    th = np.linspace(0.0, np.pi, n)
    ph = np.linspace(-np.pi, np.pi, n, endpoint=False)
    T, F = np.meshgrid(th, ph)
    return np.stack([np.sin(T) * np.cos(F), np.sin(T) * np.sin(F), np.cos(T)], -1).reshape(-1, 3)


# -- the issue's examples ------------------------------------------------------------------------
def test_issue_examples_opencv_sample_pinhole(real_data):
    """OpenCV's published calibration of its sample left images (real_data): the radial map is
    monotonic everywhere (r_max = inf), yet the point 84° off axis and the pixel 5000 px outside
    the 640x480 image are NaN; the image itself back-projects and round-trips."""
    fs = cv2.FileStorage(str(real_data / "opencv_samples" / "left_intrinsics.yml"),
                         cv2.FILE_STORAGE_READ)
    K, dist = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    m = raycal.from_opencv(K, dist.ravel(), (640, 480), kind="pinhole")
    assert np.isinf(m.r_max)
    # what the formula alone gives there (the issue's 8.8e8 px for its own fit of these images)
    ref, _ = cv2.projectPoints(np.array([[10.0, 0.0, 1.0]]), np.zeros(3), np.zeros(3), K, dist)
    assert ref[0, 0, 0] > 1e8
    w, h = m.image_size
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    for _ in _paths():
        assert np.isnan(m.project([[10.0, 0.0, 1.0]])).all()
        assert np.isnan(m.backproject([[-5000.0, -5000.0]])).all()
        L = m.backproject(corners)
        assert np.isfinite(L).all()
        np.testing.assert_allclose(m.project(L[:, :3]), corners, atol=1e-9)


@pytest.mark.parametrize("name", WITH_EXAMPLE)
def test_far_pixel_and_far_projection_are_nan(name):
    """Every model: the issue's pixel is NaN, every finite projection lies in the field disc, and
    the perspective models see nothing at 84° beyond their monotonic/field limit or behind."""
    m = _example(name)
    cx, cy, rad = m.field()
    assert rad == pytest.approx(np.hypot(*m.image_size))
    assert np.isnan(m.backproject([[-5000.0, -5000.0]])).all()
    q = m.project(_sphere())
    ok = np.all(np.isfinite(q), -1)
    assert ok.any()
    assert np.all(np.hypot(q[ok, 0] - cx, q[ok, 1] - cy) <= rad)
    if name in PERSPECTIVE:
        assert np.isnan(m.project([[10.0, 0.0, 1.0], [0.1, 0.0, -1.0], [1.0, 0.0, 0.0]])).all()


@pytest.mark.parametrize("name", WITH_EXAMPLE)
def test_pixels_outside_the_field_are_nan(name):
    """A ring of pixels straddling the field's edge: outside NaN for every model; inside, what
    the model's own domain allows (for these examples the ring lies beyond the image)."""
    m = _example(name)
    cx, cy, rad = m.field()
    a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], -1)
    out = np.array([cx, cy]) + 1.001 * rad * ring
    assert np.isnan(m.backproject(out)).all()


def _central_with_example():
    return [n for n in WITH_EXAMPLE if issubclass(registry.get(n), CentralModel)]


@pytest.mark.parametrize("name", _central_with_example())
def test_inside_the_field_nothing_changes(name):
    """Inside the field the results are bit-identical to the model without the field (so the
    accuracy figures measured before the field existed hold as they were)."""
    m = _example(name).copy()
    w, h = m.image_size
    g = np.stack(np.meshgrid(np.linspace(-0.1 * w, 1.1 * w, 41),
                             np.linspace(-0.1 * h, 1.1 * h, 31)), -1).reshape(-1, 2)
    P = _sphere(60)
    for _ in _paths():
        L, q = m.backproject(g), m.project(P)
        qj, JP, Jt = m.project(P, jacobians=True)
        m.field = lambda: NO_FIELD
        try:
            L0, q0 = m.backproject(g), m.project(P)
            qj0, JP0, Jt0 = m.project(P, jacobians=True)
        finally:
            del m.field
        assert np.isfinite(L).any(-1).mean() > 0.3
        np.testing.assert_array_equal(L, L0)
        inside = m.in_field(q0)
        np.testing.assert_array_equal(q[inside], q0[inside])
        np.testing.assert_array_equal(qj[inside], qj0[inside])
        np.testing.assert_array_equal(JP[inside], JP0[inside])
        np.testing.assert_array_equal(Jt[inside], Jt0[inside])
        assert np.isnan(q[~inside]).all() and np.isnan(JP[~inside]).all()


# -- along meridians: one monotonic piece ---------------------------------------------------------
def _meridian_cases():
    """Every model with an example (the surface and free-function models build theirs), with
    the field; the central formula models also without it (their own limits)."""
    names = [n for n in registry.names()
             if registry.get(n).example is not None or n in ("surface", "free-function")]
    return ([(n, True) for n in names]
            + [(n, False) for n in names if issubclass(registry.get(n), CentralModel)])


def _line_distance(L, P):
    """Distance of points ``P`` from Plücker lines ``L = [d, m]`` (``|d| = 1``)."""
    return np.linalg.norm(np.cross(P, L[:, :3]) - L[:, 3:], axis=-1)


@pytest.mark.parametrize("name,field", _meridian_cases(),
                         ids=[f"{n}-{'field' if f else 'no-field'}" for n, f in _meridian_cases()])
def test_domain_along_meridians_is_one_monotonic_piece(name, field):
    """On each of 6 meridians (angle θ off axis from 0 to π) the projectable directions form one
    interval from the axis, over which the pixel's distance from the axis pixel increases
    strictly; its last direction back-projects to a line through the point; a pixel 1 % further
    out than the last one reached is NaN. With and without the field (central models)."""
    m = _example(name)
    if not field:
        m = m.copy()
        m.field = lambda: NO_FIELD
    th = np.linspace(0.0, np.pi, 4001)[1:-1]
    c = m.project([[0.0, 0.0, 1.0]])[0]
    for ph in np.radians([0.0, 37.0, 90.0, 161.0, 250.0, 333.0]):
        P = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
        q = m.project(P)
        ok = np.all(np.isfinite(q), -1)
        assert ok[0]
        k = int(np.argmin(ok)) if not ok.all() else len(ok)
        assert not ok[k:].any(), f"φ = {np.degrees(ph):.0f}°: the domain has a hole"
        r = np.hypot(q[:k, 0] - c[0], q[:k, 1] - c[1])
        assert np.all(np.diff(r) > 0), f"φ = {np.degrees(ph):.0f}°: not monotonic"
        L = m.backproject(q[k - 1][None])
        assert _line_distance(L, P[k - 1][None])[0] < 1e-6
        if k < len(ok):
            assert np.isnan(m.backproject((c + 1.01 * (q[k - 1] - c))[None])).all()


# -- the models' own limits, just inside and just outside ------------------------------------
def _lift_unified(mx, xi):
    """The unit ray of the unified-plane point (mx, 0) for mirror parameter xi."""
    fac = (xi + np.sqrt(max(1.0 + (1.0 - xi * xi) * mx * mx, 0.0))) / (1.0 + mx * mx)
    return np.array([fac * mx, 0.0, fac - xi])


def _first_fold(rho, J):
    """Index of the first radius where the 2-D distortion Jacobian ``J (n, 2, 2)`` folds
    (``det ≤ 0``), or ``None``."""
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    bad = np.flatnonzero(~(det > 0))
    return None if bad.size == 0 else int(bad[0])


def _limit_points(m, sign):
    """Points just inside and just outside the model's domain on the ±x meridian, from the
    maths of its docstring (not from its projection): on the plane of the distortion the
    domain ends at the stated radial limit (first stationary point of the radial map) or, a
    little before it on one side, where the tangential terms fold the map (det J ≤ 0). Found
    on a grid of 2e5 radii; outside the radial limit: relative 1e-6 beyond it."""
    from raycal.models._plane_ap import brown_ap
    from raycal.models.brown import distort_brown

    if m.kind in ("kannala-brandt", "orthographic"):
        t = m.theta_max
        a, b = t * (1 - 1e-6), t * (1 + 1e-6)
        return (np.array([sign * np.sin(a), 0, np.cos(a)]),
                np.array([sign * np.sin(b), 0, np.cos(b)]))
    if m.kind in ("pinhole", "rational"):
        r_lim = m.r_max
        jac = lambda x: distort_brown(x, 0 * x, m.dist14())[2]                  # noqa: E731
    elif m.kind == "mei":
        r_lim = np.sqrt(m._derived()[0])
        jac = lambda x: distort_brown(x, 0 * x, np.r_[m.params[6:10], np.zeros(8)])[2]  # noqa
    elif m.kind == "brown-fraser":
        r_lim = np.sqrt(m.s_limit)
        jac = lambda x: brown_ap(np.stack([x, 0 * x], -1), *m.params[4:9], True)[1]   # noqa
    else:                   # extended-omni: mirror a2; one-to-one only for |m|² < 1/(a2² − 1)
        a2 = m.params[1]
        r_lim = np.sqrt(min(m.s_limit, 1.0 / (a2 * a2 - 1.0) if a2 > 1 else np.inf))
        jac = lambda x: brown_ap(np.stack([x, 0 * x], -1), *m.params[4:9], True)[1]   # noqa
    rho = np.linspace(0.0, r_lim, 200_001)[1:]
    k = _first_fold(rho, jac(sign * rho))
    r_in, r_out = (r_lim * (1 - 1e-5), r_lim * (1 + 1e-6)) if k is None else (rho[k - 1], rho[k])
    if m.kind in ("pinhole", "rational", "brown-fraser"):
        return np.array([sign * r_in, 0, 1]), np.array([sign * r_out, 0, 1])
    # the unified plane: |m| grows with the angle off axis up to the limit (for a mirror
    # parameter > 1 the plane ends there), so the point outside is the ray just past it
    xi = m.params[0] if m.kind == "mei" else m.params[1]
    d = _lift_unified(sign * (r_lim if k is None else rho[k]), xi)
    t = np.arctan2(abs(d[0]), d[2]) * (1 + 1e-6 if k is None else 1.0)
    return _lift_unified(sign * r_in, xi), np.array([sign * np.sin(t), 0, np.cos(t)])


def _limit_cases():
    out = [_example(n) for n in ("pinhole", "rational", "mei", "brown-fraser", "extended-omni",
                                 "orthographic")]
    # a Kannala-Brandt lens whose θ_d(θ) folds at 74° (test_native_models' folding case)
    out.append(registry.get("kannala-brandt")([300.0, 300.0, 640.0, 512.0, 0.2, -0.3, 0.1, -0.02],
                                              (1280, 1024)))
    return out


LIMITS = _limit_cases()


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("m", LIMITS, ids=[m.kind for m in LIMITS])
def test_monotonic_limit_just_inside_and_outside(m, sign):
    """At the stated limit (first stationary point of the radial map): the point just inside
    projects and its pixel back-projects to it; the point just outside is NaN, and so is the
    pixel 1 % further out than the last one the monotonic branch reaches. The field is taken
    away here so that the model's own limit is what is tested."""
    m = m.copy()
    m.field = lambda: NO_FIELD
    P_in, P_out = _limit_points(m, sign)
    centre = m.project([[0.0, 0.0, 1.0]])[0]
    for _ in _paths():
        q = m.project(np.stack([P_in, P_out]))
        assert np.isfinite(q[0]).all(), "just inside the limit must project"
        assert np.isnan(q[1]).all(), "just outside the limit must be NaN"
        L = m.backproject(q[:1])
        assert np.isfinite(L).all()
        d = P_in / np.linalg.norm(P_in)
        assert np.linalg.norm(L[0, :3] - d) < 1e-7         # 1e-5 from a stationary point
        beyond = centre + 1.01 * (q[0] - centre)
        assert np.isnan(m.backproject(beyond[None])).all()


# -- compiled kernels: the same NaNs -------------------------------------------------------------
@pytest.mark.skipif(not _native.available(), reason="raycal.core._models not built")
@pytest.mark.parametrize("name", ["pinhole", "rational-tilted", "kannala-brandt", "mei"])
def test_native_nan_pattern_at_the_field_edge(name):
    """Pixels on rings just inside and just outside the field's edge, and rays that project
    across it: the kernels give the reference's NaN pattern (and the ring outside is all NaN)."""
    m = _example(name)
    cx, cy, rad = m.field()
    a = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], -1)
    q = np.concatenate([np.array([cx, cy]) + s * rad * ring for s in (0.98, 0.999, 1.001, 1.02)])
    L = m.backproject(q)
    with _native.python_only():
        Lr = m.backproject(q)
    np.testing.assert_array_equal(np.isnan(L), np.isnan(Lr))
    assert np.isnan(L[2 * len(a):]).all()
    P = _sphere(200)
    p = m.project(P)
    with _native.python_only():
        pr = m.project(P)
    np.testing.assert_array_equal(np.isnan(p), np.isnan(pr))
    ok = np.all(np.isfinite(pr), -1)
    assert np.abs(p[ok] - pr[ok]).max() <= 1e-9


# -- the solver and points that enter the domain -------------------------------------------------
class _Clipped(ResidualProblem):
    """y_i = g x_i observed; a residual is NaN while g x_i > 1 (outside the 'domain')."""

    n_global, n_local, n_blocks, dim = 1, 0, 1, 1

    def __init__(self, x, y):
        self.x, self.y = x, y

    def evaluate(self, g, L, jac, blocks=None):
        pred = g[0] * self.x
        r = np.where(pred <= 1.0, self.y - pred, np.nan)[:, None]
        if not jac:
            return [(r, None, None)]
        Jg = np.where(np.isfinite(r), -self.x[:, None], np.nan)[:, :, None]
        return [(r, Jg, np.zeros((len(r), 1, 0)))]


@pytest.mark.parametrize("reject", [False, True])
def test_solver_readmits_points_that_enter_the_domain(reject):
    """Points outside the domain at the start (NaN) are used once the solution brings them in,
    with and without outlier rejection (before, plain least squares dropped them for good)."""
    rng = np.random.default_rng(3)
    x = np.linspace(0.1, 1.0, 40)
    y = 0.5 * x + rng.normal(0, 1e-3, x.size)         # truth g = 0.5: every point inside
    sol = lm.solve(_Clipped(x, y), np.array([1.6]), loss="linear", reject=reject,
                   covariance=False)
    assert sol.inliers[0].all(), f"{(~sol.inliers[0]).sum()} points left out"
    assert sol.n_obs == x.size
    ref = np.sum(x * y) / np.sum(x * x)               # least squares over all points
    assert sol.g[0] == pytest.approx(ref, abs=1e-9)
