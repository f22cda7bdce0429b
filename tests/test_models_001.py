"""Model-specific checks for the models of 001 (free-function thesis) §2.4 and chapter 3:
the extended omnidirectional equations against each other and against Mei / cv2.omnidir, the
Eq 3.47 sign question, the generalised angular form's special cases, the AP bases' orthogonality
and term structure, and the safeguarded inversion at the border."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from raycal.models import extended_omni as eo
from raycal.models.registry import get



def _formula(m):
    """The model's formulas beyond its field disc (raycal.models.base): these tests use a
    placeholder image size, and check maths, not the domain."""
    m.field = lambda: (0.0, 0.0, np.inf)
    return m

def _rot(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _dirs(rng, n, max_phi):
    """Unit directions (raycal frame, z forward) with incidence angle up to ``max_phi``."""
    phi = np.arccos(1 - rng.uniform(0, 1, n) * (1 - np.cos(max_phi)))
    th = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.sin(phi) * np.cos(th), np.sin(phi) * np.sin(th), np.cos(phi)], -1)


# ------------------------------------------------------------------------------------------------
# extended omnidirectional model (chapter 3)
# ------------------------------------------------------------------------------------------------
def test_w2c_collinearity_equals_model(rng):
    """Eq 3.7/3.8 in the thesis's photogrammetric frame (camera along −z) is the model's
    projection (APs zero) after the frame change (X, Y, Z) → (X, −Y, −Z)."""
    f, a2, xo, yo = 420.0, 1.3, 640.0, 480.0
    m = get("extended-omni")([f, a2, xo, yo, 0, 0, 0, 0, 0], (1280, 960))
    P = _dirs(rng, 500, np.radians(110)) * rng.uniform(0.5, 20, (500, 1))
    q = m.project(P)
    # object frame = camera frame; rotation into the thesis frame; arbitrary sphere centre
    M = np.diag([1.0, -1.0, -1.0])
    CS = np.array([0.3, -0.2, 1.5])
    Pobj = CS + P                # M maps this object (= raycal camera) frame to the thesis frame
    xy = eo.w2c_collinearity(Pobj, M, CS, f, a2 - f)
    np.testing.assert_allclose(q[:, 0], xo + xy[:, 0], atol=1e-9)
    np.testing.assert_allclose(q[:, 1], yo - xy[:, 1], atol=1e-9)


@pytest.mark.parametrize("R", [1.0, 0.7])
def test_c2w_eq326_inverts_w2c(rng, R):
    """Eq 3.26 with GF of Eq 3.31 recovers the object point on its Z plane, for any pose and
    sphere radius, including rays beyond 90° (a2 > 1)."""
    f, Hv = 380.0, -378.6                          # a' = f + Hv = 1.4
    M = _rot(rng)
    CS = np.array([0.1, 0.4, -0.3])
    dirs = _dirs(rng, 400, np.radians(105))
    # thesis frame: the camera looks along −z
    Pc = dirs * np.array([1, -1, -1]) * rng.uniform(1, 10, (400, 1))
    Pobj = CS + Pc @ M                             # Δ = Mᵀ Pc
    xy = eo.w2c_collinearity(Pobj, M, CS, f, Hv, R=R)
    back = eo.c2w_collinearity(xy[:, 0], xy[:, 1], M, CS, f, Hv, Pobj[:, 2], R=R)
    np.testing.assert_allclose(back, Pobj, atol=1e-8)


def test_gf_rationalised_equals_printed_and_is_regular():
    """Eq 3.30/3.31 as printed equals our rationalised form, which stays finite where the
    printed one is 0/0 ((f + H_v)² = R², the square-root-free case)."""
    f, R = 300.0, 1.0
    dx, dy = np.meshgrid(np.linspace(-500, 500, 21), np.linspace(-400, 400, 17))
    for a in (0.4, 0.9, 1.3, 2.0):
        Hv = a - f
        rho2 = dx ** 2 + dy ** 2
        disc = f * f * R * R - (a * a - R * R) * rho2
        ok = disc >= 0
        printed = (f * R * R - a * np.sqrt(np.where(ok, disc, np.nan))) / (a * a - R * R)
        ours = eo.c2w_gf(dx, dy, f, Hv, R)
        np.testing.assert_allclose(ours[ok], printed[ok], rtol=1e-9, atol=1e-9)
        assert np.all(np.isnan(ours[~ok]))
    gf1 = eo.c2w_gf(dx, dy, f, 1.0 - f, R)         # a = R exactly
    assert np.all(np.isfinite(gf1))
    near = eo.c2w_gf(dx, dy, f, 1.0 + 1e-7 - f, R)
    np.testing.assert_allclose(gf1, near, rtol=1e-5, atol=1e-3)   # GF ~ 1e2, sensitivity 1e-7·f


@pytest.mark.parametrize("a2,max_deg", [(0.0, 80), (0.5, 110), (1.0, 170), (1.6, 125)])
def test_angular_w2c_c2w_inverse(rng, a2, max_deg):
    """Eq 3.42 with Eq 3.43 and with Eq 3.45 inverts Eq 3.39 inside the one-to-one domain."""
    a1 = 350.0
    d = _dirs(rng, 1000, np.radians(max_deg))
    xy = eo.angular_w2c(d, a1, a2)
    r = np.linalg.norm(xy, axis=-1)
    phi = np.arccos(d[:, 2])
    np.testing.assert_allclose(r, eo.angular_radius(phi, a1, a2), rtol=1e-12)
    for form in ("3.43", "3.45"):
        back = eo.angular_c2w(xy[:, 0], xy[:, 1], a1, a2, form=form)
        np.testing.assert_allclose(back, d, atol=1e-9)


def test_angular_special_cases(rng):
    """Eq 3.38 reduces to the classical projections: a2 = 0 perspective a1 tan φ; a2 = 1
    stereographic 2 (a1/2) tan(φ/2); a2 → ∞ with a1 = a2 f orthographic f sin φ; a1 = γ, a2 = ξ is
    Mei's unified model."""
    phi = np.linspace(0, np.radians(80), 50)
    a1 = 400.0
    np.testing.assert_allclose(eo.angular_radius(phi, a1, 0.0), a1 * np.tan(phi), rtol=1e-12)
    ster = _formula(get("stereographic")([a1 / 2, a1 / 2, 0.0, 0.0], (100, 100)))
    d = np.stack([np.sin(phi), 0 * phi, np.cos(phi)], -1)
    np.testing.assert_allclose(eo.angular_radius(phi, a1, 1.0), ster.project(d)[:, 0], rtol=1e-12)
    f = 300.0
    for big in (1e4, 1e6):
        err = np.abs(eo.angular_radius(phi, big * f, big) - f * np.sin(phi)).max()
        assert err <= 1.01 * f / big
    orth = _formula(get("orthographic")([f, f, 0.0, 0.0], (100, 100)))
    np.testing.assert_allclose(eo.angular_radius(phi, 1e9 * f, 1e9), orth.project(d)[:, 0], atol=1e-6)


def test_sqrt_free_c2w_sign_verdict(rng):
    """Eq 3.47: exact for a2 = +1 (stereographic) over the full sphere minus the back pole,
    beyond 180°; with a2 = −1 the printed '+1' degenerates to Z_s ≡ R and the corrected '−1'
    inverts that (point-reflected) branch. Eq 3.46's sign: f + H_v = −R_s/cos(α/2)."""
    a1 = 300.0
    for R in (1.0, 0.8):
        d = _dirs(rng, 2000, np.radians(175))          # up to a 350° field of view
        assert (d[:, 2] < 0).mean() > 0.3              # many rays beyond 90°
        xy = eo.angular_w2c(d, a1, 1.0)
        sf = eo.sqrt_free_c2w(xy[:, 0], xy[:, 1], a1, R=R, branch=1)
        closed = eo.angular_c2w(xy[:, 0], xy[:, 1], a1, 1.0, R=R)
        np.testing.assert_allclose(sf, R * d, atol=1e-9 * R)
        np.testing.assert_allclose(sf, closed, atol=1e-9)
        # printed Eq 3.47 evaluated with a2 = −1 (C1 = +1/a1², numerator C1 r² + 1)
        d2 = _dirs(rng, 500, np.radians(170))
        d2 = d2[d2[:, 2] < 0.99]
        xy2 = eo.angular_w2c(d2, a1, -1.0)
        assert np.all(np.sum(xy2 * d2[:, :2], -1) <= 0)        # reflected image
        C1, C2, C3 = eo.c2w_coefficients(a1, -1.0)
        assert C2 == 0.0
        r2 = np.sum(xy2 ** 2, -1)
        printed_Z = R * (C1 * r2 + 1) / (C3 * r2 + 1)
        np.testing.assert_allclose(printed_Z, R, rtol=1e-12)   # spurious root
        fixed = eo.sqrt_free_c2w(xy2[:, 0], xy2[:, 1], a1, R=R, branch=-1)
        np.testing.assert_allclose(fixed, R * d2, atol=1e-9)
    # Eq 3.46 sign: f + H_v = −R_s / cos(α/2); f + H_v = +R_s only at α = 2π
    for alpha in np.radians([190.0, 220.0, 300.0, 359.0]):
        lim = eo.physical_limits(alpha, 1.0)
        np.testing.assert_allclose(lim["a2"], -1.0 / np.cos(alpha / 2), rtol=1e-12)
        # the opening angle is where r(φ) of Eq 3.38 peaks: cos(α/2) = −1/a2
        np.testing.assert_allclose(np.cos(alpha / 2), -1.0 / lim["a2"], rtol=1e-12)
        assert lim["a2"] > 1.0


def test_extended_omni_equals_cv2_omnidir(rng):
    """With A3 = 0 the model is cv2.omnidir (Mei) with D = (A1, A2, B2, B1): 10,000 points."""
    p = [510.0, 1.25, 642.5, 481.0, -0.21, 0.045, 0.0, 3e-4, -2e-4]
    m = get("extended-omni")(p, (1280, 960))
    P = _dirs(rng, 10000, np.radians(105)) * rng.uniform(0.5, 30, (10000, 1))
    q = m.project(P)
    ok = np.all(np.isfinite(q), -1)
    assert ok.mean() > 0.95
    mei = m.to_mei()
    K = np.array(mei["K"])
    D = np.array(mei["D"], dtype=np.float64).reshape(1, 4)
    qc, _ = cv2.omnidir.projectPoints(P[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K,
                                      mei["xi"], D)
    assert np.abs(qc.reshape(-1, 2) - q[ok]).max() <= 1e-6
    # and raycal's own mei model (if built) agrees exactly
    Mei = get("mei")
    mm = Mei([p[1], p[0], p[0], 0.0, p[2], p[3], p[4], p[5], p[8], p[7]], (1280, 960))
    np.testing.assert_allclose(mm.project(P[ok]), q[ok], atol=1e-9)


def test_extended_omni_zero_extension_is_unified(rng):
    """APs zero: pixel = (xo, yo) + a1 X_s/(a2 + Z_s) (Eq 3.39) and back projection is the
    closed form Eq 3.42/3.45 (no iteration needed, identical rays)."""
    m = get("extended-omni")([450.0, 1.4, 640.0, 480.0, 0, 0, 0, 0, 0], (1280, 960))
    d = _dirs(rng, 300, np.radians(120))
    np.testing.assert_allclose(m.project(d), eo.angular_w2c(d, 450.0, 1.4) + [640.0, 480.0],
                               atol=1e-9)
    q = m.project(d)
    back = eo.angular_c2w(q[:, 0] - 640.0, q[:, 1] - 480.0, 450.0, 1.4)
    np.testing.assert_allclose(m.backproject(q)[:, :3], back, atol=1e-12)


def test_extended_omni_valid_domain_beyond_180(rng):
    """a2 > 1: rays up to φ_max = arccos(−1/a2) project, beyond it they are NaN (r(φ) folds)."""
    a2 = 1.5
    m = get("extended-omni")([300.0, a2, 640.0, 480.0, 0, 0, 0, 0, 0], (1280, 960))
    phi_max = np.arccos(-1 / a2)
    phis = np.array([0.5, 0.99, 1.01, 1.3]) * phi_max
    d = np.stack([np.sin(phis), 0 * phis, np.cos(phis)], -1)
    q = m.project(d)
    assert np.all(np.isfinite(q[:2])) and np.all(np.isnan(q[2:]))
    assert np.degrees(2 * phis[1]) > 180


# ------------------------------------------------------------------------------------------------
# angular projections
# ------------------------------------------------------------------------------------------------
def test_angular_closed_forms_and_fov(rng):
    """Each classical projection follows its r(θ), back-projects in closed form, and the
    equidistant/stereographic/equisolid ones keep working beyond 90° (FoV > 180°)."""
    f = 300.0
    t = np.radians(np.linspace(0.5, 175, 80))
    d = np.stack([np.sin(t), 0 * t, np.cos(t)], -1)
    cases = {"equidistant": f * t, "stereographic": 2 * f * np.tan(t / 2),
             "equisolid": 2 * f * np.sin(t / 2)}
    for name, r in cases.items():
        m = _formula(get(name)([f, f, 0.0, 0.0], (100, 100)))
        np.testing.assert_allclose(m.project(d)[:, 0], r, rtol=1e-12)
        np.testing.assert_allclose(m.backproject(np.stack([r, 0 * r], -1))[:, :3], d, atol=1e-12)
    orth = _formula(get("orthographic")([f, f, 0.0, 0.0], (100, 100)))
    q = orth.project(d)
    assert np.all(np.isfinite(q[t < np.pi / 2])) and np.all(np.isnan(q[t >= np.pi / 2]))
    assert np.isnan(orth.backproject([[1.01 * f, 0.0]])).all()


def test_modified_orthogonal_special_cases(rng):
    """c sin(α θ): α = 1 is orthographic, α = ½ with c = 2f equisolid; the extension is inverted
    by the bracketed Newton exactly, and beyond its fold the pixels are NaN."""
    d = _dirs(rng, 500, np.radians(85))
    f = 400.0
    mo = _formula(get("modified-orthogonal")([f, 1.0, 10.0, 20.0, 1.0, 0.0, 0.0], (100, 100)))
    orth = _formula(get("orthographic")([f, f, 10.0, 20.0], (100, 100)))
    np.testing.assert_allclose(mo.project(d), orth.project(d), atol=1e-9)
    mo2 = _formula(get("modified-orthogonal")([2 * f, 1.0, 10.0, 20.0, 0.5, 0.0, 0.0], (100, 100)))
    eqs = _formula(get("equisolid")([f, f, 10.0, 20.0], (100, 100)))
    np.testing.assert_allclose(mo2.project(d), eqs.project(d), atol=1e-9)
    # folding extension: r'(θ) = 0 inside (0, π)
    m = _formula(get("modified-orthogonal")([600.0, 1.0, 0.0, 0.0, 0.5, 3.0, -0.8], (100, 100)))
    tmax = m.theta_max
    assert 0.5 < tmax < np.pi
    rmax = m._radial(np.array([tmax]), False)[0][0]
    r = np.linspace(0, 0.999 * rmax, 300)
    L = m.backproject(np.stack([r, 0 * r], -1))
    np.testing.assert_allclose(m.project(L[:, :3])[:, 0], r, atol=1e-9)
    assert np.isnan(m.backproject([[1.001 * rmax, 0.0]])).all()


# ------------------------------------------------------------------------------------------------
# distortion (AP) models of §2.4.3
# ------------------------------------------------------------------------------------------------
def test_brown_fraser_equals_opencv(rng):
    """Brown–Fraser with C2 = 0 is OpenCV's 5-coefficient model (k = A, p1 = B2, p2 = B1)."""
    Cy, Sxy, xh, yh, A1, A2, A3, B1, B2 = 980.0, 1.003, 641.0, 479.0, -0.3, 0.11, -0.02, 5e-4, -4e-4
    m = get("brown-fraser")([Cy, Sxy, xh, yh, A1, A2, A3, B1, B2, 0.0], (1280, 960))
    P = np.concatenate([rng.uniform(-0.6, 0.6, (10000, 2)), np.ones((10000, 1))], -1)
    P *= rng.uniform(1, 10, (10000, 1))
    q = m.project(P)
    ok = np.all(np.isfinite(q), -1)
    assert ok.mean() > 0.99
    K = np.array([[Sxy * Cy, 0, xh], [0, Cy, yh], [0, 0, 1.0]])
    qc, _ = cv2.projectPoints(P[ok], np.zeros(3), np.zeros(3), K, np.array([A1, A2, B2, B1, A3]))
    assert np.abs(qc.reshape(-1, 2) - q[ok]).max() <= 1e-6


def test_brown_fryer_is_rescaled_brown_fraser(rng):
    """Balancing at ρ0 only rescales: Fryer(Cy, A, B) = Fraser(Cy (1 − K0), A/(1 − K0), B/(1 − K0))."""
    p = [1000.0, 1.001, 640.0, 480.0, -0.25, 0.08, -0.01, 3e-4, -2e-4]
    rho0 = 0.4
    fr = get("brown-fryer")(p, (1280, 960), config={"rho0": rho0})
    s0 = rho0 ** 2
    k0 = p[4] * s0 + p[5] * s0 ** 2 + p[6] * s0 ** 3
    g = 1 - k0
    bf = get("brown-fraser")([p[0] * g, p[1], p[2], p[3]] + [v / g for v in p[4:9]] + [0.0],
                             (1280, 960))
    P = np.concatenate([rng.uniform(-0.5, 0.5, (2000, 2)), np.ones((2000, 1))], -1)
    np.testing.assert_allclose(fr.project(P), bf.project(P), atol=1e-9)
    # the balanced radial correction vanishes at ρ0
    ring = np.array([[rho0, 0.0, 1.0], [0.0, rho0, 1.0]])
    q = get("brown-fryer")(p[:7] + [0.0, 0.0], (1280, 960), config={"rho0": rho0}).project(ring)
    np.testing.assert_allclose(q, [[640.0 + 1.001 * 1000 * rho0, 480.0], [640.0, 480.0 + 1000 * rho0]],
                               atol=1e-9)


def test_border_inversion_never_silently_wrong(rng):
    """Strong barrel distortion whose radial map folds inside the image: every pixel either
    back-projects to a ray that re-projects onto it (≤ 1e-9 px) or is NaN; pixels beyond the fold
    are NaN, where cv2.undistortPoints returns a wrong ray."""
    p = [900.0, 1.0, 640.0, 480.0, -0.55, 0.0, 0.0, 0.0, 0.0, 0.0]
    m = get("brown-fraser")(p, (1280, 960))
    s_lim = m.s_limit
    rd_max = np.sqrt(s_lim) * (1 - 0.55 * s_lim) * 900.0
    assert rd_max < 600                                   # fold inside the image
    x, y = np.meshgrid(np.linspace(-0.5, 1279.5, 81), np.linspace(-0.5, 959.5, 61))
    q = np.stack([x.ravel(), y.ravel()], -1)
    L = m.backproject(q)
    ok = np.all(np.isfinite(L), -1)
    rad = np.hypot(q[:, 0] - 640, q[:, 1] - 480)
    assert np.all(~ok[rad > rd_max * 1.0001]) and np.all(ok[rad < rd_max * 0.999])
    np.testing.assert_allclose(m.project(L[ok, :3]), q[ok], atol=1e-9)
    corner = np.array([[[1279.0, 959.0]]])
    K = np.array([[900.0, 0, 640.0], [0, 900.0, 480.0], [0, 0, 1]])
    und = cv2.undistortPoints(corner, K, np.array([-0.55, 0, 0, 0, 0.0])).reshape(1, 2)
    reproj = m.project(np.array([[und[0, 0], und[0, 1], 1.0]]))
    assert not np.allclose(reproj, corner[0], atol=1e-3)     # OpenCV's answer is wrong there


def test_tschebycheff_matrices_match_eq_2_23():
    """Order 3: the a/b coefficient matrices built from P_i are those printed in Eq 2.23,
    indexed [x-degree][y-degree]."""
    from raycal.models.tschebycheff import tschebycheff_terms
    terms, n = tschebycheff_terms(3)
    assert n == 13
    P = np.arange(1.0, 14.0)                 # P_i = i + 1, all distinct
    a = np.zeros((4, 4))
    b = np.zeros((4, 4))
    for j, axis, i, k, sign in terms:
        (a if axis == 0 else b)[i, k] += sign * P[j]
    P0, P1, P2, P3, P4, P5, P6, P7, P8, P9, P10, P11, P12 = P
    np.testing.assert_array_equal(a, [[0, P0, P4, P11], [0, P3, P9, 0], [P1, P7, 0, 0], [P5, 0, 0, 0]])
    np.testing.assert_array_equal(b, [[0, 0, -P3, P12], [P0, -P1, P10, 0], [P2, P8, 0, 0], [P6, 0, 0, 0]])
    assert get("tschebycheff").example_model().n_params == 17


def _design(model, q):
    """Pixel Jacobian w.r.t. all parameters at the undistorted points of a planar grid."""
    L = model.backproject(q)
    _, _, Jt = model.project(L[:, :3], jacobians=True)
    return Jt.reshape(-1, model.n_params)


def test_tschebycheff_reading_is_not_degenerate():
    """With the [x-degree][y-degree] reading the 17 parameters are identifiable from one
    fronto-parallel view (full rank); the transposed reading makes P0 a pure scale, exactly
    degenerate with C_y and S_xy."""
    m = get("tschebycheff").example_model()
    x, y = np.meshgrid(np.linspace(0, 1279, 15), np.linspace(0, 959, 11))
    q = np.stack([x.ravel(), y.ravel()], -1)
    A = _design(m, q)
    A = A / np.linalg.norm(A, axis=0)
    sv = np.linalg.svd(A, compute_uv=False)
    assert sv[-1] / sv[0] > 1e-4
    # transposed reading of P0 (dx ∝ T1(ξ), dy ∝ T1(η)) lies in the span of the C_y, S_xy, x_h,
    # y_h columns (at zero distortion, where those columns are exact)
    m = m.with_params(np.r_[m.params[:4], np.zeros(13)])
    L = m.backproject(q)
    u = np.stack([m.params[0] * m.params[1] * L[:, 0] / L[:, 2] + m.params[2],
                  m.params[0] * L[:, 1] / L[:, 2] + m.params[3]], -1)
    xi, eta = m.normalised(u)
    col = np.stack([xi, eta], -1).reshape(-1)
    B = _design(m, q)[:, :4]
    res = col - B @ np.linalg.lstsq(B, col, rcond=None)[0]
    assert np.linalg.norm(res) < 1e-9 * np.linalg.norm(col)


def _gram(model, xi, eta, w):
    x0, y0, bx, by = model._norm
    u = np.stack([xi * bx + x0, eta * by + y0], -1)
    Phi = model.basis(u)                                # (N, 2, n_ap)
    return np.einsum("nai,naj,n->ij", Phi, Phi, w)


def test_bases_are_orthogonal():
    """The AP bases are orthogonal over the normalised image: Chebyshev (weight 1/√(1−ξ²)) via
    Gauss–Chebyshev nodes, Legendre via Gauss–Legendre nodes, Fourier on a uniform periodic grid."""
    n = 12
    xc = np.cos((2 * np.arange(n) + 1) * np.pi / (2 * n))
    XI, ETA = np.meshgrid(xc, xc)
    for name in ("tschebycheff",):
        m = get(name).example_model()
        G = _gram(m, XI.ravel(), ETA.ravel(), np.ones(XI.size))
        off = G - np.diag(np.diag(G))
        assert np.abs(off).max() < 1e-10 * np.abs(np.diag(G)).max()
    xl, wl = np.polynomial.legendre.leggauss(n)
    XI, ETA = np.meshgrid(xl, xl)
    W = np.outer(wl, wl).ravel()
    m = get("legendre").example_model()
    G = _gram(m, XI.ravel(), ETA.ravel(), W)
    # coupled columns (a1..a4) share no (axis, m, n) term, so G is diagonal as well
    off = G - np.diag(np.diag(G))
    assert np.abs(off).max() < 1e-10 * np.abs(np.diag(G)).max()
    g = np.linspace(-1, 1, 32, endpoint=False)
    XI, ETA = np.meshgrid(g, g)
    for cfg in ({"M": 1, "N": 1}, {"M": 2, "N": 2}):
        m = get("fourier")(np.r_[1000.0, 1.0, 640.0, 480.0, np.zeros(16 if cfg["M"] == 1 else 48)],
                           (1280, 960), config=cfg)
        G = _gram(m, XI.ravel(), ETA.ravel(), np.ones(XI.size))
        off = G - np.diag(np.diag(G))
        assert np.abs(off).max() < 1e-9 * np.abs(np.diag(G)).max()


def test_legendre_and_fourier_parameter_sets():
    """Counts and order of the published sets: Legendre 34 (Mx = 4, Ny = 3) with the coupling
    printed in Eq 2.31; Fourier 16 (M = N = 1, Eq 2.34 order) and 48 (M = N = 2)."""
    from raycal.models.fourier import fourier_pairs
    from raycal.models.legendre import legendre_terms
    terms, n = legendre_terms(4, 3)
    assert n == 34
    dy = [(j + 1, mm, nn, s) for j, axis, mm, nn, s in terms if axis == 1][:7]
    # Δy = a2 P10 − a1 P01 + a20 P20 − a3 P11 − a4 P02 + a21 P30 + a22 P21 + …
    assert dy == [(2, 1, 0, 1.0), (1, 0, 1, -1.0), (20, 2, 0, 1.0), (3, 1, 1, -1.0),
                  (4, 0, 2, -1.0), (21, 3, 0, 1.0), (22, 2, 1, 1.0)]
    assert get("legendre").example_model().n_params == 37
    assert fourier_pairs(1, 1) == [(1, 0), (0, 1), (1, -1), (1, 1)]
    assert 4 * len(fourier_pairs(2, 2)) == 48


# ------------------------------------------------------------------------------------------------
# scaramuzza extras (the published-residual test is tests/test_scaramuzza_reference.py)
# ------------------------------------------------------------------------------------------------
def test_scaramuzza_ocamcalib_conversion_and_inverse_poly(rng):
    from raycal.models.scaramuzza import Scaramuzza, from_ocamcalib
    m = Scaramuzza.example_model()
    oc = m.to_ocamcalib()
    m2 = from_ocamcalib(oc["ss"], oc["xc"], oc["yc"], oc["c"], oc["d"], oc["e"], m.image_size)
    np.testing.assert_allclose(m2.params, m.params, rtol=1e-13)
    assert oc["xc"] == m.params[1] + 1 and oc["yc"] == m.params[0] + 1      # xc is the row
    with pytest.raises(Exception):
        from_ocamcalib([-200.0, 0.1, 1e-3], 240, 380, 1, 0, 0, (748, 480))   # a1 must be 0
    fast = Scaramuzza(m.params, m.image_size, config=dict(m.config, projection="inverse-poly"))
    rep = fast.inverse_poly_report
    assert rep["max_err_px"] <= 1e-6 and rep["psi_max_deg"] > 90
    d = _dirs(rng, 3000, np.radians(rep["psi_max_deg"] * 0.999))
    err = np.linalg.norm(fast.project(d) - m.project(d), axis=-1)
    assert np.nanmax(err) <= rep["max_err_px"] * 1.5


def test_scaramuzza_root_selection_on_folding_polynomial(rng):
    """When ψ(ρ) = atan2(ρ, −f(ρ)) folds inside the image, the projection takes the one root in
    [0, ρ_lim] even where f(ρ) = mρ has further positive roots beyond the fold (OCamCalib's
    uniqueness rule would return NaN there); rays beyond the fold angle are NaN."""
    from raycal.models.scaramuzza import Scaramuzza
    m = Scaramuzza([320.0, 240.0, 1.0, 0.0, 0.0, -200.0, 150.0, 0.0, -120.0], (640, 480),
                   config={"rho_scale": 400.0})
    rl = m.rho_lim
    ss = m.ss
    hval = np.polynomial.polynomial.polyval(rl, [-ss[0]] + [(k - 1) * ss[k] for k in range(1, 5)])
    assert rl < 400 and abs(hval) < 1e-6 * 200      # the fold, inside the image
    rho = np.linspace(1.0, 0.999 * rl, 200)
    q = np.stack([320.0 + rho, 240.0 + 0 * rho], -1)
    d = m.unproject(q)
    np.testing.assert_allclose(m.project(d * 5.0), q, atol=1e-9)
    # several positive real roots exist for these rays
    nroots = []
    for dk in d[::20]:
        mm = dk[2] / np.hypot(dk[0], dk[1])
        r = np.roots([ss[4], ss[3], ss[2], mm, ss[0]])
        nroots.append(np.sum((np.abs(r.imag) < 1e-9) & (r.real > 0)))
    assert max(nroots) >= 2
    # rays beyond the fold angle do not project; pixels beyond ρ_lim do not back-project
    psi_max = np.arctan2(rl, -m._f(rl))
    beyond = np.array([[np.sin(psi_max + 0.05), 0.0, np.cos(psi_max + 0.05)]])
    assert np.isnan(m.project(beyond)).all()
    assert np.isnan(m.backproject([[320.0 + 1.01 * rl, 240.0]])).all()


def test_extended_omni_from_physical_limits(rng):
    """Eq 3.32–3.36: a camera built from an opening angle α (f = f_max, H_v = R_s cos(π − α/2))
    sees exactly up to α/2 off-axis: the radius peaks there, and rays beyond are NaN."""
    alpha = np.radians(230.0)
    Rs, S0 = 1.0, 250.0
    lim = eo.physical_limits(alpha, Rs)
    m = get("extended-omni").from_physical(lim["f_max"], lim["Hv"], (1280, 960), 640.0, 480.0,
                                           Rs=Rs, S0=S0)
    assert m.params[1] == pytest.approx(-1 / np.cos(alpha / 2))
    phi = np.array([0.9, 0.999, 1.001]) * alpha / 2
    d = np.stack([np.sin(phi), 0 * phi, np.cos(phi)], -1)
    q = m.project(d)
    assert np.all(np.isfinite(q[:2])) and np.isnan(q[2]).all()
    r = eo.angular_radius(np.linspace(0, alpha / 2, 2001), m.params[0], m.params[1])
    assert np.argmax(r) == len(r) - 1 and np.all(np.diff(r) > 0)
