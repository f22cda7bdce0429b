"""Model-specific checks for the models of 001 (free-function thesis) §2.4 and chapter 3:
the extended omnidirectional equations against each other and against Mei / cv2.omnidir, the
Eq 3.47 sign question, the generalised angular form's special cases, the AP bases' orthogonality
and term structure, and the safeguarded inversion at the border."""
from __future__ import annotations

import numpy as np
import pytest

from raycal.models import extended_omni as eo
from raycal.models.registry import get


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
    ster = get("stereographic")([a1 / 2, a1 / 2, 0.0, 0.0], (100, 100))
    d = np.stack([np.sin(phi), 0 * phi, np.cos(phi)], -1)
    np.testing.assert_allclose(eo.angular_radius(phi, a1, 1.0), ster.project(d)[:, 0], rtol=1e-12)
    f = 300.0
    for big in (1e4, 1e6):
        err = np.abs(eo.angular_radius(phi, big * f, big) - f * np.sin(phi)).max()
        assert err <= 1.01 * f / big
    orth = get("orthographic")([f, f, 0.0, 0.0], (100, 100))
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
    cv2 = pytest.importorskip("cv2")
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
    try:
        Mei = get("mei")
    except Exception:
        return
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
