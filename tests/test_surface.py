"""The surface model (000 ch. 4) against the thesis's own experiments and Monte Carlo."""
from __future__ import annotations

import numpy as np
import pytest

import raycal
from raycal.errors import InputError
from raycal.geometry import plucker
from raycal.geometry.uncertain_lines import from_reduced, reduced_to_cov
from raycal.models.surface import SurfaceModel, fill_gaps
from raycal.sim import presets


def thesis_square(dd, w=1024, h=768):
    """The thesis's data grid (000 L1742): data points symmetric about the principal point,
    which lies at the centre of a grid cell, ``y = h/2 ± (j + ½) d_d`` inside the image (an even
    number of points per axis): (134, 6)-(890, 762) for d_d = 84. The largest square with sides a
    multiple of d_d gives the same region at d_d = 84 but not at 90 or 72, where it misses the
    thesis's tolerance claims (benchmarks/bench_surface.py, 'Readings of the tolerance claims')."""
    j = int(np.floor((h / 2) / dd - 0.5))
    half = (j + 0.5) * dd
    return (w / 2 - half, h / 2 - half, w / 2 + half, h / 2 + half)


def mean_2sigma(name, dd, n, step=4.0):
    t = presets.camera(name)
    reg = thesis_square(dd)
    m = SurfaceModel.from_model(t, region=reg, spacing=dd, control=(n, n), mask_step=0.0)
    a, _, _ = phi_e(m, t, pixel_grid(reg, step))
    return a.mean() + 2 * a.std()


def pixel_grid(region, step=1.0):
    x0, y0, x1, y1 = region
    X, Y = np.meshgrid(np.arange(np.ceil(x0), x1 + 1e-9, step), np.arange(np.ceil(y0), y1 + 1e-9, step))
    return np.stack([X.ravel(), Y.ravel()], -1)


def phi_e(model, truth, q):
    La, Lt = model.backproject(q), truth.backproject(q)
    ok = np.all(np.isfinite(La), -1) & np.all(np.isfinite(Lt), -1)
    c = np.clip(np.sum(La[ok, :3] * Lt[ok, :3], -1), -1, 1)
    return np.degrees(np.arccos(c)), La[ok], Lt[ok]


def points_at(model, q, dist=10.0):
    """Points ``dist`` m from the caustic centre along the model's rays (000 L2137-2146)."""
    L = model.backproject(q)
    ok = np.all(np.isfinite(L), -1)
    C = model.caustic_centre()
    F, d = plucker.foot_point(L[ok]), L[ok, :3]
    b = np.sum((F - C) * d, -1)
    c = np.sum((F - C) ** 2, -1) - dist ** 2
    return q[ok], F + (-b + np.sqrt(b * b - c))[:, None] * d


def test_pinhole_table_4_2_1_reproduced():
    """d_d = 84, 4×4 control points over (134, 6)-(890, 762): |φ_e| mean 0.0032°, std 0.0010°,
    max 0.0050° (L1760), every pixel."""
    t = presets.camera("thesis-pinhole")
    reg = thesis_square(84)
    assert reg == (134.0, 6.0, 890.0, 762.0)
    m = SurfaceModel.from_model(t, region=reg, spacing=84, control=(4, 4))
    a, _, _ = phi_e(m, t, pixel_grid(reg, 2.0))
    assert round(a.mean(), 4) <= 0.0032 and round(a.std(), 4) == 0.0010 and a.max() <= 0.0050


def test_hypercatadioptric_4x4_matches_thesis_and_reports_d_e():
    """d_d = 84, 4×4: φ_e mean 1.2624°, std 0.7015°, max 2.7209°; d_e mean 0.0261 mm (L1809-1811)."""
    t = presets.camera("thesis-hypercatadioptric")
    reg = thesis_square(84)
    m = SurfaceModel.from_model(t, region=reg, spacing=84, control=(4, 4))
    a, La, Lt = phi_e(m, t, pixel_grid(reg, 2.0))
    np.testing.assert_allclose([a.mean(), a.std(), a.max()], [1.2624, 0.7015, 2.7209], rtol=0.01)
    from raycal.geometry.uncertain_lines import caustic_centre
    Lall = t.backproject(pixel_grid((0, 0, 1023, 767), 8.0))
    Pc, _ = caustic_centre(Lall[np.all(np.isfinite(Lall), -1)])     # over the whole image
    np.testing.assert_allclose(Pc, [0, 0, 0.05128], atol=2e-5)          # (0, 0, 51.28) mm
    foot = lambda L: plucker.foot_point(L) + np.sum((Pc - plucker.foot_point(L)) * L[:, :3], -1)[:, None] * L[:, :3]
    de = np.linalg.norm(foot(La) - foot(Lt), axis=-1) * 1e3
    assert 0.5 * 0.0261 < de.mean() < 2 * 0.0261 and de.max() < 2 * 0.0641


def test_pinhole_6x6_at_90_meets_0001_percent():
    """L1779-1801: mean + 2σ of |φ_e| ≤ 5.7e-4° (0.001 %) with n + 1 = 6 at d_d = 90, and 6 is
    the smallest control grid that does (Fig. 4.2.8)."""
    assert thesis_square(90) == (197.0, 69.0, 827.0, 699.0)
    assert mean_2sigma("thesis-pinhole", 90, 6) <= 5.7e-4
    assert mean_2sigma("thesis-pinhole", 90, 5) > 5.7e-4


def test_hypercatadioptric_8x8_at_72_meets_01_percent():
    """L1813: 8 control points at d_d = 72 meet 0.1 % (0.0573°); 7 do not (Fig. 4.2.11)."""
    assert mean_2sigma("thesis-hypercatadioptric", 72, 8) <= 0.0573
    assert mean_2sigma("thesis-hypercatadioptric", 72, 7) > 0.0573


def test_hypercatadioptric_12x12_at_56_meets_001_not_0001_percent():
    """L1813 claims 12 control points at d_d = 56 meet 0.001 % (5.7e-4°). That does not
    reproduce under any reading tried (benchmark 'Readings'): the construction gives mean + 2σ
    = 5.5e-3°, and even 14×14 (interpolating every data point) gives 2.7e-3°, so d_d = 56
    under-samples this ray field for 0.001 %. 12 is, however, exactly the smallest grid meeting
    0.01 % (5.73e-3°) at d_d = 56 — the thesis's choice matches a ten times looser tolerance."""
    v12 = mean_2sigma("thesis-hypercatadioptric", 56, 12)
    assert 5.7e-4 < v12 <= 5.73e-3
    assert mean_2sigma("thesis-hypercatadioptric", 56, 11) > 5.73e-3


def test_hypercatadioptric_12x12_cannot_reach_0001_percent_at_any_spacing():
    """Why L1813's 0.001 % claim is out of reach, independent of d_d: fitted to the rays at
    every 14th pixel (16 times the data of d_d = 56) over the same region, the 12×12 cubic
    spline is the least-squares best of its space, and its mean + 2σ still exceeds 5.7e-4° by
    about eight times; halving the spacing again changes it by < 1 %. The thesis's construction
    cannot meet the claim with 12 control points (bench_surface 'Approximation limit')."""
    t = presets.camera("thesis-hypercatadioptric")
    reg = thesis_square(56)
    vals = []
    for dd in (14.0, 7.0):
        m = SurfaceModel.from_model(t, region=reg, spacing=dd, control=(12, 12), mask_step=0.0)
        a, _, _ = phi_e(m, t, pixel_grid(reg, 4.0))
        vals.append(a.mean() + 2 * a.std())
    assert vals[0] > 5 * 5.7e-4
    assert abs(vals[1] - vals[0]) < 0.01 * vals[0]


def test_realistic_conic_16x16_within_one_percent():
    """Masked conic, d_d = 30, 16×16: mean + 2σ of |φ_e| over the valid pixels ≤ 0.573° (1 %,
    L1892-1941)."""
    t = presets.camera("thesis-conic-realistic")
    reg = thesis_square(30)
    m = SurfaceModel.from_model(t, region=reg, spacing=30, control=(16, 16))
    assert m.mask is not None
    q = pixel_grid(reg, 2.0)
    a, _, _ = phi_e(m, t, q)
    assert a.mean() + 2 * a.std() <= 0.573
    # the mask follows the camera: masked pixels back-project to NaN
    valid_t = t.valid_pixels(q)
    valid_m = m.valid_pixels(q)
    assert np.mean(valid_t == valid_m) > 0.99


@pytest.mark.parametrize("name", ["thesis-pinhole", "thesis-hypercatadioptric"])
def test_forward_projection_round_trip(name):
    """d_d = 42, 8×8 (L2148): back-project, point at 10 m, forward-project: ≤ 1e-6 px, no failures."""
    t = presets.camera(name)
    reg = thesis_square(42)
    m = SurfaceModel.from_model(t, region=reg, spacing=42, control=(8, 8))
    q, P = points_at(m, pixel_grid(reg, 7.0))
    q2 = m.project(P)
    err = np.linalg.norm(q2 - q, axis=-1)
    assert np.all(np.isfinite(err)) and err.max() <= 1e-6
    # the wrong-direction guard (L2148): a point behind the ray's foot point lies on the same
    # line, but the pixel must not be returned for it
    L = m.backproject(q)
    back = plucker.foot_point(L) - 10.0 * L[:, :3]
    q3 = m.project(back)
    assert np.all(~(np.linalg.norm(q3 - q, axis=-1) < 1.0))


def test_conic_forward_projection_failures_below_one_percent():
    """Conic (L2166): thesis 3.2 % failures at 12×12; here at 40×40 control points, a failure is
    a pixel not among the solutions found to 1e-3 px."""
    t = presets.camera("thesis-conic")
    reg = thesis_square(4)
    m = SurfaceModel.from_model(t, region=reg, spacing=8, control=(40, 40))
    q, P = points_at(m, pixel_grid(reg, 9.0))
    qa, ns = m.project_all(P)
    err = np.nanmin(np.linalg.norm(qa - q[:, None], axis=-1), axis=1)
    fail = ~(err <= 1e-3)
    assert fail.mean() < 0.01
    assert (ns > 1).any()          # folds of the surface near the mirror tip are reported


def _uncertain_pinhole(sigma_r=1e-4, shape=(9, 10), control=(5, 5)):
    t = presets.camera("thesis-pinhole")
    reg = (100.0, 50.0, 910.0, 770.0)
    xs = np.linspace(reg[0], reg[2], shape[1])
    ys = np.linspace(reg[1], reg[3], shape[0])
    X, Y = np.meshgrid(xs, ys)
    L = t.backproject(np.stack([X, Y], -1))
    # non-central data: shift each ray by a few mm so that m != 0 (the uncertain-ray case)
    L = plucker.transform(L, np.eye(3), np.array([0.003, -0.002, 0.001]))
    Cr = np.diag([1.0, 0.5, 2.0, 1.5]) * sigma_r ** 2
    C6 = reduced_to_cov(L, np.broadcast_to(Cr, shape + (4, 4)))
    m = SurfaceModel.from_rays(L, t.image_size, reg, control, cov=C6)
    return m, L, Cr


def test_backprojected_ray_covariance_against_monte_carlo():
    """Uncertain rays on the grid (6×6 covariances) → Σ of every back-projected ray, through the
    constraint correction, vs 10,000 Monte Carlo refits (covError ≤ 3 %)."""
    from raycal.core import _spline
    rng = np.random.default_rng(5)
    m, L, Cr = _uncertain_pinhole()
    q = np.array([[130.0, 80.0], [505.5, 410.2], [880.0, 700.0], [300.0, 650.0]])
    Lq, Cq = m.backproject_cov(q)
    runs = 10000
    chol = np.linalg.cholesky(Cr)
    s = m.surface()
    uv = np.ascontiguousarray(m.to_uv(q))
    out = np.empty((runs, len(q), 6))
    for r0 in range(0, runs, 2500):
        Ln = from_reduced(np.broadcast_to(L, (2500,) + L.shape),
                          rng.normal(size=(2500,) + L.shape[:2] + (4,)) @ chol.T)
        ctrl = np.einsum("ja,rabd,ib->rjid", s.A_Iv, Ln, s.A_Iu)
        for r in range(2500):
            out[r0 + r] = _spline.backproject(np.ascontiguousarray(ctrl[r]), m._knots_u, m._knots_v,
                                              3, m.config["rho"], uv, False)[0]
    D = out - out.mean(0)
    C_mc = np.einsum("rnk,rnl->nkl", D, D) / runs
    err = np.linalg.norm(Cq - C_mc, axis=(1, 2)) / np.linalg.norm(C_mc, axis=(1, 2))
    assert err.mean() <= 0.03, err
    np.testing.assert_allclose(out.mean(0), Lq, atol=1e-5)
    # control-point covariance blocks and the literal (4.2.20)-(4.2.24) agree with the fast form
    SS = s.point_cov(uv[:2, 0], uv[:2, 1])
    C_lit = np.stack([s.point_cov_active(uv[k:k + 1, 0], uv[k:k + 1, 1])[0] for k in range(2)])
    np.testing.assert_allclose(SS, C_lit, rtol=1e-8, atol=1e-20)


def test_unscented_forward_projection_against_monte_carlo():
    """UT with κ = 0 (W0 = 0, Wi = 1/6, L2187) vs 10,000-sample MC: r_σ (4.3.10) in [0.9, 1.1]
    over the image, hypercatadioptric camera."""
    rng = np.random.default_rng(6)
    t = presets.camera("thesis-hypercatadioptric")
    reg = thesis_square(42)
    m = SurfaceModel.from_model(t, region=reg, spacing=42, control=(8, 8))
    x0, y0, x1, y1 = reg
    q, P = points_at(m, pixel_grid((x0 + 40, y0 + 40, x1 - 40, y1 - 40), 100.0), dist=1.0)
    S = np.diag([4e-6, 9e-6, 1e-6])                 # σ = 2, 3, 1 mm at 1 m
    qm, Cut = m.project_cov(P, S)
    runs = 10000
    samp = P[:, None, :] + rng.normal(size=(len(P), runs, 3)) @ np.linalg.cholesky(S).T
    qs = m.project(samp.reshape(-1, 3)).reshape(len(P), runs, 2)
    D = qs - qm[:, None, :]                          # about the projected mean, as (4.3.9)
    C_mc = np.einsum("nrk,nrl->nkl", D, D) / runs
    s_ut = np.sqrt(np.linalg.eigvalsh(Cut))
    s_mc = np.sqrt(np.linalg.eigvalsh(C_mc))
    r_sigma = np.mean(np.minimum(s_ut, s_mc) / np.maximum(s_ut, s_mc), -1)
    assert r_sigma.min() >= 0.9 and r_sigma.max() <= 1.1


def test_gap_filling_rules():
    """(4.2.5) extrapolation along x and (4.2.6) interpolation are exact on linear data; covariances
    follow the same combinations; rows without data are filled along columns."""
    x = np.arange(8.0)
    Q = np.stack(np.broadcast_arrays(2 * x + 1, -x, 0 * x + 3), -1)[None].repeat(3, 0).copy()
    ok = np.ones((3, 8), bool)
    ok[0, :2] = ok[0, 6:] = False
    ok[1, 3:5] = False
    ok[2] = False
    cov = np.broadcast_to(np.eye(3), (3, 8, 3, 3)).copy()
    F, C = fill_gaps(np.where(ok[..., None], Q, np.nan), ok, cov)
    np.testing.assert_allclose(F, Q, atol=1e-12)
    np.testing.assert_allclose(C[0, 0], (1 + 2) ** 2 * np.eye(3) + 2 ** 2 * np.eye(3))
    np.testing.assert_allclose(C[1, 3], (2 / 3) ** 2 * np.eye(3) + (1 / 3) ** 2 * np.eye(3))
    with pytest.raises(InputError):
        fill_gaps(Q, np.zeros((3, 8), bool))


class _MirrorSymmetric(raycal.models.base.CameraModel):
    """A non-injective central camera: pixels x and 2·cx − x see the same ray."""

    def __init__(self):
        super().__init__([], (400, 300))

    def backproject(self, pixels, jacobians=False):
        q = np.asarray(pixels, float)
        d = np.stack([np.abs(q[..., 0] - 200) / 250 + 0.1, (q[..., 1] - 150) / 250,
                      np.ones(q.shape[:-1])], -1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return np.concatenate([d, 0 * d], -1)


def test_multiple_solutions_detected_for_non_injective_camera():
    m = SurfaceModel.from_model(_MirrorSymmetric(), region=(210.0, 10.0, 390.0, 290.0), spacing=10,
                                control=(6, 6), mask_step=0)
    # a second copy on the left half: one model over the whole image is a fold at x = 200
    m2 = SurfaceModel.from_model(_MirrorSymmetric(), region=(10.0, 10.0, 390.0, 290.0), spacing=5,
                                 control=(6, 40), mask_step=0)
    q = np.array([[300.0, 100.0], [350.0, 200.0], [260.0, 50.0]])
    L = m.backproject(q)
    P = 5 * L[:, :3]
    qa, ns = m2.project_all(P)
    assert np.all(ns >= 2)
    for k in range(3):
        found = qa[k][np.all(np.isfinite(qa[k]), -1)]
        assert np.min(np.abs(found[:, 0] - q[k, 0])) < 0.05
        assert np.min(np.abs(found[:, 0] - (400 - q[k, 0]))) < 0.05


def test_uncertain_model_file_round_trip(tmp_path):
    m, _, _ = _uncertain_pinhole()
    raycal.save(m, tmp_path / "s.json")
    m2 = raycal.load(tmp_path / "s.json")
    q = np.array([[200.0, 300.0], [700.0, 100.0]])
    for a, b in zip(m.backproject_cov(q), m2.backproject_cov(q)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(m.project(5 * m.backproject(q)[:, :3]), m2.project(5 * m2.backproject(q)[:, :3]))


def test_masked_model_file_round_trip(tmp_path):
    t = presets.camera("thesis-conic-realistic")
    m = SurfaceModel.from_model(t, region=thesis_square(48), spacing=48, control=(8, 8), mask_step=4)
    raycal.save(m, tmp_path / "c.json")
    m2 = raycal.load(tmp_path / "c.json")
    np.testing.assert_array_equal(m2.mask, m.mask)
    q = pixel_grid(thesis_square(48), 37.0)
    np.testing.assert_array_equal(m2.backproject(q), m.backproject(q))


def test_bad_input():
    t = presets.camera("thesis-pinhole")
    with pytest.raises(InputError):
        SurfaceModel.from_model(t, region=(0, 0, 100, 100), spacing=50, control=(6, 6))
    with pytest.raises(InputError):
        SurfaceModel.from_rays(np.zeros((5, 5, 5)), (10, 10), (0, 0, 4, 4), (4, 4))
    with pytest.raises(InputError):
        SurfaceModel.from_rays(np.full((5, 5, 6), np.nan), (10, 10), (0, 0, 4, 4), (4, 4))


def _python_backproject(m, q):
    """The NumPy reference of SurfaceModel.backproject: (4.2.1)-(4.2.2), the domain and mask
    test, the spline by design matrices, the metric constraint correction."""
    uv = m.to_uv(q)
    ok = m._valid_uv(uv)
    out = np.full((len(q), 6), np.nan)
    if ok.any():
        uvc = np.clip(uv[ok], 0.0, 1.0)
        S = m.surface()(uvc[:, 0], uvc[:, 1])
        out[ok] = plucker.nearest_valid(S, float(m.config["rho"]))
    return out


@pytest.mark.parametrize("masked", [False, True])
def test_cpp_backprojection_matches_python_reference(masked, rng):
    """The one-pass C++ back projection (per-span power-basis table) equals the NumPy reference
    to 1e-12 everywhere, including region borders, knots, the mask and invalid input."""
    if masked:
        t = presets.camera("thesis-conic-realistic")
        m = SurfaceModel.from_model(t, region=thesis_square(48), spacing=48, control=(14, 11),
                                    mask_step=6.0)
        assert m.mask is not None
    else:
        m = SurfaceModel.example_model()
    x0, y0, x1, y1 = m.region
    q = np.concatenate([
        np.stack([rng.uniform(x0 - 20, x1 + 20, 20000), rng.uniform(y0 - 20, y1 + 20, 20000)], -1),
        m.to_pixels(np.stack(np.meshgrid(m._knots_u, m._knots_v), -1).reshape(-1, 2)),   # knots
        [[x0, y0], [x1, y1], [x0, y1], [x1, y0], [np.nan, y0], [np.inf, 1.0]],
    ])
    L = m.backproject(q)
    R = _python_backproject(m, q)
    np.testing.assert_array_equal(np.isnan(L), np.isnan(R))
    assert np.isfinite(L).any(axis=-1).sum() > 15000 * (0.5 if masked else 0.9)
    np.testing.assert_allclose(L, R, atol=1e-12, rtol=0)
    # the Jacobian path (the per-query Cox-de Boor evaluator) agrees too
    Lj = m.backproject(q[-600:], jacobians=True)[0]
    np.testing.assert_allclose(Lj, R[-600:], atol=1e-12, rtol=0)
