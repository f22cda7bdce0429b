"""Generic calibration: the surface model adjusted directly on board views (issue 12)."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import numeric_jacobian

from raycal.calibrate import calibrate
from raycal.calibrate.surface import ba, parse_config
from raycal.calibrate.surface.grid import choose_grid
from raycal.errors import DegenerateError, InputError
from raycal.geometry import so3
from raycal.models.surface import SurfaceModel
from raycal.sim import presets


def _small_problem(central, seed=0):
    """A few views of the thesis pinhole, a 6×6 surface from it, perturbed poses/controls."""
    sim = presets.simulate("thesis-pinhole", views=6, noise=0.0, seed=seed)
    cam = sim.camera
    surf = SurfaceModel.from_model(cam, region=(0.0, 0.0, 1023.0, 767.0), spacing=60.0,
                                   control=(6, 6), mask_step=0.0)
    rng = np.random.default_rng(seed)
    views, R0, t0 = [], [], []
    tg = next(iter(sim.observations.targets.values()))
    from raycal.calibrate.init import plane_frame
    o, Q, _ = plane_frame(tg.points)
    for v, p in zip(sim.observations.views, sim.poses):
        X = sim.observations.object_points(v)
        R = so3.exp(p[:3])
        views.append(((X - o) @ Q[:, :2], np.asarray(v.pixels, float), None))
        R0.append(so3.exp(rng.normal(0, 0.01, 3)) @ R @ Q)
        t0.append(R @ o + p[3:] + rng.normal(0, 0.002, 3))
    if not central:   # a non-central start: small moments
        c = surf.params.reshape(-1, 6).copy()
        c[:, 3:] += rng.normal(0, 1e-3, c[:, 3:].shape)
        surf = surf.with_params(c.ravel())
    return ba.SurfaceBA(surf, views, np.array(R0), np.array(t0), central=central, ref_view=0)


@pytest.mark.parametrize("central", [True, False])
def test_adjustment_jacobian_matches_finite_differences(central):
    prob = _small_problem(central)
    ctrl, R, t = prob.ctrl0, prob.R0, prob.t0
    r, ok, Jl, Jp, Jqi = prob.evaluate(ctrl, R, t, jac=True)
    assert ok.all()
    J = prob.jacobian(Jl, Jp, ok).toarray()
    rng = np.random.default_rng(1)
    cols = np.concatenate([rng.choice(prob.ncf, 25, replace=False),
                           prob.ncf + rng.choice(prob.n - prob.ncf, 15, replace=False)])

    def f(x):
        delta = np.zeros(prob.n)
        delta[cols] = x
        c2, R2, t2 = prob.apply(ctrl, R, t, delta)
        return prob.evaluate(c2, R2, t2, Jqi=Jqi)[0].ravel()

    Jn = numeric_jacobian(f, np.zeros(len(cols)), eps=1e-7)
    scale = np.abs(J[:, cols]).max()
    assert np.max(np.abs(Jn - J[:, cols])) < 1e-5 * scale


def test_residual_is_first_order_reprojection_error():
    """The pixel-equivalent residual equals the forward-projection error for small errors."""
    prob = _small_problem(True)
    surf = prob.surf.with_params(prob.ctrl0.reshape(-1))
    r, ok, _ = prob.evaluate(prob.ctrl0, prob.R0, prob.t0)
    k = 0
    for v in range(prob.V):
        n = prob.sizes[v]
        X = np.concatenate([prob.Xb[k:k + n], np.zeros((n, 1))], 1)
        pred = surf.project(X @ prob.R0[v].T + prob.t0[v])
        e = prob.q[k:k + n] - pred
        fin = np.all(np.isfinite(e), 1)
        assert fin.mean() > 0.9
        # the perturbed start is a few px off; agreement to second order (≪ 1 %)
        assert np.allclose(r[k:k + n][fin], e[fin], atol=0.02 * np.abs(e[fin]).max() + 1e-6)
        k += n


def test_frame_move_keeps_lines():
    rng = np.random.default_rng(3)
    L = rng.normal(size=(5, 6))
    R, t = so3.exp(rng.normal(size=3)), rng.normal(size=3)
    L2 = ba.transform_lines(L, R, t)
    assert np.allclose(L2, L @ ba.line_map(R, t).T)
    # a point on a (valid) line moves with the frame
    d = rng.normal(size=3)
    P = rng.normal(size=3)
    line = np.concatenate([d, np.cross(P, d)])
    m2 = ba.transform_lines(line, R, t)
    assert np.allclose(np.cross(R @ P + t, m2[:3]), m2[3:])


def test_config_parsing_and_refusals():
    assert parse_config({"control": "30x24"})["control"] == (24, 30)
    assert parse_config({"spacing": 28})["spacing"] == 28.0
    with pytest.raises(InputError, match="NUxNV"):
        parse_config({"control": "thirty"})
    with pytest.raises(InputError, match="no setting"):
        parse_config({"degree": 5})
    assert parse_config({"method": "thesis"})["method"] == "thesis"    # built (issue 12)
    with pytest.raises(InputError, match="expected joint or thesis"):
        parse_config({"method": "bogus"})


def test_grid_from_corner_density():
    rng = np.random.default_rng(0)
    q = rng.uniform([100, 50], [900, 700], (4000, 2))
    region, (nv, nu), st = choose_grid(q, (1024, 768))
    # 000 §5.3: at least one data point per control point; the rule keeps 4 corners per cell
    assert 4000 / (nu * nv) >= 4
    assert region[0] < 100 and region[2] > 900
    _, (nv2, nu2), _ = choose_grid(q, (1024, 768), control=(9, 12))
    assert (nv2, nu2) == (9, 12)


def test_fisheye_surface_matches_truth():
    """thesis-fisheye190 (000 §5.1.3.1), 40 views, σ = 0.1 px: the central surface's rays are
    within 0.08° of the truth on average (the issue's target is 0.05° with 114 views; the
    thesis reaches 0.162°, §5.3), and its RMS is that of the noise (√2·0.1 px per point)."""
    sim = presets.simulate("thesis-fisheye190", views=40, noise=0.1, seed=3)
    res = calibrate(sim.observations, "surface", config={"central": "true", "control": "14x11",
                                                         "init": "kannala-brandt"})
    from raycal.analysis.compare import compare
    c = compare(sim.camera, res.model)
    assert res.model.metadata["central"] is True
    assert np.allclose(res.model.ctrl[..., 3:], 0.0)
    assert c["mean_deg"] < 0.08, c
    assert 0.12 < res.rms_px < 0.15
    assert res.model.covariance is not None


def test_large_covariance_round_trips_through_the_sidecar(tmp_path):
    from raycal.io.modelfile import load, save
    m = SurfaceModel.from_model(presets.camera("thesis-pinhole"), region=(0.0, 0.0, 1023.0, 767.0),
                                spacing=40.0, control=(11, 11), mask_step=0.0)
    assert m.n_params > SurfaceModel.COV_JSON_MAX
    rng = np.random.default_rng(0)
    A = rng.normal(size=(m.n_params, 50)) * 1e-4
    C = A @ A.T
    C[3::6] = 0.0
    C[:, 3::6] = 0.0
    m.covariance = C
    save(m, tmp_path / "s.json")
    import json
    assert json.loads((tmp_path / "s.json").read_text())["covariance"] is None
    m2 = load(tmp_path / "s.json")
    assert np.array_equal(m2.covariance, C)


@pytest.mark.parametrize("central", [True, False])
def test_span_assembled_normal_equations_equal_the_sparse_product(central):
    import scipy.sparse as sp
    prob = _small_problem(central)
    r, ok, Jl, Jp, _ = prob.evaluate(prob.ctrl0, prob.R0, prob.t0, jac=True)
    wt = np.where(ok, np.random.default_rng(2).uniform(0.2, 1.0, len(ok)), 0.0)
    J = prob.jacobian(Jl, Jp, ok)
    W = sp.diags(np.repeat(wt, 2))
    H0 = (J.T @ W @ J).toarray()
    g0 = J.T @ (W @ np.nan_to_num(r).ravel())
    H, g = prob.normal_equations(Jl, Jp, r, wt)
    assert np.allclose(H.toarray(), H0, rtol=1e-10, atol=1e-10 * np.abs(H0).max())
    assert np.allclose(g, g0, rtol=1e-10, atol=1e-10 * np.abs(g0).max())


def test_real_catadioptric_all_points_rms_below_parametric(real_data):
    """OCamCalib MiniOmni (Urban's sub-pixel corners, 15 views): the central surface fits every
    corner better than the best parametric model on the same corners (mei, 0.521 px per point in
    BENCHMARKS.md; recomputed here with the same plain least squares)."""
    from raycal import observations
    obs = observations.load(real_data / "ocamcalib" / "MiniOmni" / "urban_subpixel.obs.json")
    mei = calibrate(obs, "mei", loss="linear", reject=False)
    su = calibrate(obs, "surface", loss="linear", reject=False,
                   config={"init": "mei", "central": "true"})
    assert su.n_outliers == 0 and su.views_used == len(obs.views)
    assert su.rms_px < mei.rms_px, (su.rms_px, mei.rms_px)


@pytest.mark.slow
def test_real_catadioptric_few_views_heldout_not_worse_than_parametric(real_data):
    """OCamCalib KaidanOmni (6 views): calibrated on the three even views, evaluated on the odd
    ones (``raycal evaluate``), the surface predicts no worse than the best parametric model
    calibrated and evaluated the same way in this test (scaramuzza, 0.417 px in BENCHMARKS;
    before the start was chosen by prediction and the surface adjusted as a correction of it,
    the surface reached 1.44 px); on all six views its all-points RMS is below every
    parametric start of the same run (plain least squares on the same corners). Central
    surfaces (what ``central=auto`` keeps here, BENCHMARKS; forced to save the non-central
    adjustments' time)."""
    from raycal import observations
    from raycal.analysis.evaluate import evaluate
    from raycal.calibrate.surface import DEFAULT_INIT
    obs = observations.load(real_data / "ocamcalib" / "KaidanOmni" / "urban_subpixel.obs.json")
    V = len(obs.views)
    tr = obs.subset([i for i in range(V) if i % 2 == 0])
    te = obs.subset([i for i in range(V) if i % 2 == 1])
    par = {m: evaluate(calibrate(tr, m).model, te)["rms_px"] for m in DEFAULT_INIT}
    su = calibrate(tr, "surface", config={"central": "true"})
    ev = evaluate(su.model, te)
    # the surface cannot project corners outside its region (the training corners' bounding
    # box): they are counted apart and must stay few
    assert ev["unprojectable"] <= 0.05 * (ev["points"] + ev["unprojectable"]), ev
    assert ev["rms_px"] <= min(par.values()), (ev["rms_px"], par)
    a = calibrate(obs, "surface", loss="linear", reject=False, config={"central": "true"})
    starts = [r["rms_px"] for r in a.info["start"] if "rms_px" in r]
    assert len(starts) == len(DEFAULT_INIT) and a.n_outliers == 0
    assert a.rms_px < min(starts), (a.rms_px, starts)


@pytest.mark.parametrize("extra, needle", [
    (["--config", "method=bogus"], "expected joint or thesis"),
    (["--config", "control=thirty"], "NUxNV"),
    (["--fix", "P0_0_d0"], "cannot be held"),
])
def test_cli_surface_refusals(tmp_path, capsys, extra, needle):
    """Bad surface settings: exit 2, one line, no output file (and before any calibration)."""
    from raycal import observations as ob
    from raycal.cli.main import main
    sim = presets.simulate("thesis-pinhole", views=4, noise=0.1, seed=0)
    obs = tmp_path / "obs.json"
    ob.save(sim.observations, obs)
    out = tmp_path / "m.json"
    assert main(["calibrate", str(obs), "--model", "surface", "-o", str(out), "--json"] + extra) == 2
    err = capsys.readouterr()
    assert err.out == "" and needle in err.err and len(err.err.strip().splitlines()) == 1
    assert not out.exists()


def _axial_scene(rng, n_views=8):
    """An axial camera shaped like a cone mirror seen by a pinhole (viewpoints ≈ 0.1-0.2 m off
    the camera, rays sideways) and board points seen by it, with the true plane-frame poses."""
    from raycal.calibrate.surface.axial import AxialRays
    truth = AxialRays((512.0, 384.0), [2.1, -0.5, 0.05], [0.12, -0.04], 450.0, 0.0, (1024, 768))
    q = np.stack(np.meshgrid(np.arange(40.0, 1000, 9), np.arange(20.0, 760, 9)), -1).reshape(-1, 2)
    L = truth.backproject(q)
    d, F = L[:, :3], np.cross(L[:, :3], L[:, 3:])
    views, Rs, ts = [], [], []
    for k in range(n_views):
        az = 2 * np.pi * k / n_views + rng.normal(0, 0.1)
        el = rng.uniform(-0.4, 0.0)
        # board centre ~0.9 m away sideways (the rays leave at θ ≈ 80–120°), facing the axis
        u = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        c = 0.9 * u + np.array([0, 0, 0.05])
        z = -u + rng.normal(0, 0.15, 3)
        z /= np.linalg.norm(z)
        x = np.cross([0, 0, 1.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z], 1)
        s = ((c - F) @ z) / (d @ z)
        P = F + s[:, None] * d
        Xb = (P - c) @ R
        inside = (s > 0) & (np.abs(Xb[:, 0]) < 0.2) & (np.abs(Xb[:, 1]) < 0.15)
        sel = np.flatnonzero(inside)[:: max(1, int(inside.sum()) // 120)]
        views.append((Xb[sel, :2], q[sel], None))
        Rs.append(R)
        ts.append(c)
    return truth, views, np.array(Rs), np.array(ts)


def test_axial_start_recovers_a_non_central_camera():
    """The axial start (the non-central start of the surface calibration) recovers an axial
    camera and its board poses from a central approximation (z ≡ 0, θ(r) 0.05 rad off) and
    poses 3 cm / 2° off: noise-free data, so residuals and pose errors must vanish."""
    from raycal.calibrate.surface.axial import AxialRays, fit_axial
    rng = np.random.default_rng(5)
    truth, views, R, t = _axial_scene(rng)
    assert all(len(v[1]) > 60 for v in views)
    central = AxialRays(truth.c, truth.a + [0.05, 0.0, 0.0], [0.0, 0.0], truth.rn, 0.0,
                        truth.image_size)
    R0 = np.array([so3.exp(rng.normal(0, 0.02, 3)) @ r for r in R])
    t0 = t + rng.normal(0, 0.03, t.shape)
    rays, Rf, tf, info = fit_axial(views, central, R0, t0, truth.image_size,
                                   centre=truth.c + [2.0, -1.0], offsets=(0.0,))
    assert info["rms_px_start"] > 5.0
    assert info["rms_px"] < 1e-4
    # the degree-5/4 polynomials are weakly determined by 8 boards beyond the truth's degree 2;
    # their slack moves the poses by tens of µm (300× below the 3 cm start error)
    assert np.max(np.abs(tf - t)) < 1e-4
    q = np.concatenate([v[1] for v in views])
    d1, d2 = rays.backproject(q)[:, :3], truth.backproject(q)[:, :3]
    ang = np.degrees(np.arccos(np.clip(np.sum(d1 * d2, 1), -1, 1)))
    # against the 0.05 rad (2.9°) error of the start; the same slack as the poses'
    assert np.median(ang) < 1e-4 and ang.max() < 0.01, (np.median(ang), ang.max())


def test_mirror_image_predicts_the_same_corners():
    """Planar boards determine a camera only up to a reflection (the gauge behind the conic
    catadioptric's 21.8° in BENCHMARKS): the mirrored adjustment has identical residuals, its
    rays are the reflected ones, and a covariance maps consistently."""
    prob = _small_problem(False)
    r0, ok0, _ = prob.evaluate(prob.ctrl0, prob.R0, prob.t0)
    n = prob.nv * prob.nu * 6
    rng = np.random.default_rng(4)
    A = rng.normal(size=(n, 8))
    out = ba.BAResult(ctrl=prob.ctrl0.copy(), R=prob.R0.copy(), t=prob.t0.copy(),
                      active=np.ones(prob.V, bool), residuals=[], inliers=[], sigma0=1.0,
                      sigma_known=False, converged=True, iterations=0, ctrl_cov=A @ A.T,
                      pose_cov=np.broadcast_to(np.eye(6), (prob.V, 6, 6)).copy())
    m = ba.mirror_frame(out)
    assert np.allclose(np.linalg.det(m.R), 1.0)
    r1, ok1, _ = prob.evaluate(m.ctrl, m.R, m.t)
    assert np.array_equal(ok0, ok1) and np.allclose(r1[ok1], r0[ok0], atol=1e-9)
    # the reflected surface's rays are the reflections of the original rays
    s0 = prob.surf.with_params(prob.ctrl0.reshape(-1))
    s1 = prob.surf.with_params(m.ctrl.reshape(-1))
    q = prob.q[:50]
    L0, L1 = s0.backproject(q), s1.backproject(q)
    assert np.allclose(L1[:, :3], L0[:, :3] * [1, 1, -1], atol=1e-12)
    assert np.allclose(L1[:, 3:], -L0[:, 3:] * [1, 1, -1], atol=1e-12)
    # covariance of a linear function of the control points maps with the same matrix
    T = np.diag([1.0, 1, -1, -1, -1, 1])
    assert np.allclose(m.ctrl_cov[:6, :6], T @ (A @ A.T)[:6, :6] @ T.T)


def test_prior_strength_by_evidence_recovers_the_deviation_scale():
    """Empirical Bayes (.shrinkage): deviations drawn as δ ~ N(0, C + τ² I) (C: a spread of
    data variances, some directions far better determined than τ, some far worse) give back τ
    (the maximum-likelihood estimate's relative s.d. is about √(2/n_eff)/2 ≈ 5 % here:
    4 σ allowed), for τ² inside the data variances' range and near its top; no deviation at
    all gives τ = 0."""
    from raycal.calibrate.surface.shrinkage import evidence_tau2
    rng = np.random.default_rng(3)
    n = 400
    U = np.linalg.qr(rng.normal(size=(n, n)))[0]
    c = 10.0 ** rng.uniform(-4, 2, n)
    C = (U * c) @ U.T
    for tau in (0.3, 3.0):
        d = U @ (rng.normal(size=n) * np.sqrt(c + tau ** 2))
        t2, info = evidence_tau2(d, C)
        assert abs(np.sqrt(t2) / tau - 1) < 0.2, (tau, np.sqrt(t2))
        assert 0 < info["data_dims"] < n
    assert evidence_tau2(np.zeros(n), C)[0] == 0.0


def test_one_standard_error_rule_ties():
    """Candidates within one standard error of the best (paired per-fold differences) are tied,
    a clearly worse one is not."""
    from raycal.calibrate.surface.start import tied_with_best
    f = lambda *m: {"folds": [{"mse_px2": x} for x in m]}   # noqa: E731
    cvs = [f(0.11, 0.07, 0.12), f(0.14, 0.08, 0.10), f(0.51, 0.43, 0.26)]
    assert tied_with_best(cvs) == [0, 1]
    assert tied_with_best([f(0.1, 0.1, 0.1), f(0.2, 0.21, 0.19)]) == [0]


def test_start_skip_bound_never_drops_a_tie():
    """A start skipped by :func:`cannot_tie` (per-fold lower bounds of its cross-validated
    error) is never one the one-standard-error rule would tie, whatever its actual excess over
    the bound (any ``o ≥ 0`` per fold: the derivation in ``start.cannot_tie``); and a bound
    that overlaps the best is not skipped."""
    from raycal.calibrate.surface.start import cannot_tie, tied_with_best
    f = lambda m: {"folds": [{"mse_px2": x} for x in m]}   # noqa: E731
    rng = np.random.default_rng(0)
    skipped = 0
    for _ in range(4000):
        k = int(rng.integers(2, 6))
        best = rng.uniform(0.01, 0.03, k)
        lower = best + rng.normal(0.002, 0.004, k)
        o = rng.exponential(0.003, k) * (rng.uniform(size=k) < 0.5)
        if cannot_tie(lower, best):
            skipped += 1
            assert tied_with_best([f(best), f(lower + o)]) == [0]
    assert skipped > 1000          # the bound does skip (not a test that cannot fail)
    assert not cannot_tie([0.0199, 0.0195, 0.0205], [0.0198, 0.0196, 0.0204])


def test_tangent_covariance_equals_the_block_diagonal_product():
    """The shrinkage's tangent-plane covariance (blockwise) is ``Bdᵀ C Bd`` with the dense
    block-diagonal ``Bd`` it replaces."""
    from raycal.calibrate.surface.shrinkage import _tangent_basis, tangent_covariance
    rng = np.random.default_rng(2)
    m = 7
    A = rng.normal(size=(3 * m, 3 * m))
    C = A @ A.T
    B = _tangent_basis(rng.normal(size=(m, 3)))
    Bd = np.zeros((3 * m, 2 * m))
    for k in range(m):
        Bd[3 * k:3 * k + 3, 2 * k:2 * k + 2] = B[k]
    assert np.allclose(tangent_covariance(C, B), Bd.T @ C @ Bd, rtol=1e-12, atol=1e-12)


def test_a_surface_that_does_not_fit_is_refused_not_returned():
    """A clearly broken surface fit is refused as the parametric ones are (issue 11: "refuse to
    write a model whose fit is clearly broken"; :func:`raycal.calibrate.quality.fit_failure`):
    a central surface on a coarse grid cannot hold the non-central conic catadioptric camera
    (000 §5.1.3.2; 12 views, σ = 0.1 px: its RMS is tens of the noise). Without ``force`` the
    pipeline raises; with it the fit is kept and the reason is in the model's metadata."""
    sim = presets.simulate("thesis-conic-catadioptric", views=12, noise=0.1, seed=0)
    cfg = {"central": "true", "control": "8x6", "init": "scaramuzza", "mirror": "true"}
    with pytest.raises(DegenerateError, match="does not fit these data"):
        calibrate(sim.observations, "surface", config=cfg)
    res = calibrate(sim.observations, "surface", config=cfg, force=True)
    # the noise gives √2·0.1 px per point: the fit is more than 10× that
    assert res.rms_px > 10 * np.sqrt(2) * 0.1
    assert res.fit_failure and res.model.metadata["fit_failure"] == res.fit_failure


@pytest.mark.parametrize("fail_from", [2, 1])
def test_a_failed_noncentral_candidate_is_dropped_not_fatal(monkeypatch, fail_from):
    """A non-central candidate whose adjustment fails (outlier rejection empties the reference
    view: conic seed 1 at 86 views, the central adjustment's re-run held toward its central
    start, BENCHMARKS stop 18) is dropped and reported, not raised: the pipeline goes on with
    the other candidates, and with none left it returns the central surface and says why.
    ``fail_from``: the central adjustment's non-central runs fail from the 2nd (the prior
    re-run, seed 1's case) or from the 1st. Injected failures on the 12-view conic
    catadioptric on the coarse 8x6 grid, where the axial start cannot be represented either
    (its fit is kept with ``force``: tests the control flow, not the accuracy — that is the
    86-view benchmark's)."""
    import sys
    from raycal.calibrate import surface as surf_mod
    run_ba = surf_mod._run_ba
    calls = []

    def failing(*a, **kw):
        if sys._getframe(1).f_code.co_name == "calibrate_surface" and a[5] is False:
            calls.append(1)
            if len(calls) >= fail_from:
                raise DegenerateError("surface calibration: the reference view lost its points "
                                      "in outlier rejection (injected)")
        return run_ba(*a, **kw)

    monkeypatch.setattr(surf_mod, "_run_ba", failing)
    sim = presets.simulate("thesis-conic-catadioptric", views=12, noise=0.1, seed=0)
    cfg = {"control": "8x6", "init": "scaramuzza", "mirror": "true"}
    res = calibrate(sim.observations, "surface", config=cfg, force=True)
    ncs = res.info["noncentral_start"]
    assert len(calls) == fail_from
    assert "injected" in ncs["failed"]["central adjustment"]
    # the axial start fails on this grid too: no candidate is left
    assert ncs["candidates"] == [] and res.model.metadata["central"]
    assert res.info["central_test"]["note"] == "no non-central adjustment succeeded: central"


@pytest.mark.parametrize("ratio, tried", [(2.0, True), (np.inf, False)])
def test_a_central_misfit_asks_for_the_axial_start(monkeypatch, ratio, tried):
    """``axial=auto`` tries the axial start where the central surface misfits (its RMS above
    ``AXIAL_MISFIT_RATIO`` × the detections' scatter), even where the non-central adjustment
    from the central one does not pass Schwarz's criterion (stuck at its central start: conic
    seed 3 at 86 views ended as a 0.51 px central surface, BENCHMARKS stop 18). The 12-view
    conic catadioptric (000 §5.1.3.2) on the coarse 8x6 grid, whose central surface misses by
    about 9× the detections' scatter (measured 9.25); the criterion is made to refuse, and the axial start is recorded, not
    run (the gate is tested, not the axial path)."""
    from raycal.calibrate import surface as surf_mod
    tried_axial = []
    monkeypatch.setattr(surf_mod, "AXIAL_MISFIT_RATIO", ratio)
    monkeypatch.setattr(surf_mod, "_central_test", lambda *a: ({"note": "refused (test)"}, False))
    monkeypatch.setattr(surf_mod, "_axial_candidate", lambda *a: tried_axial.append(1))
    sim = presets.simulate("thesis-conic-catadioptric", views=12, noise=0.1, seed=0)
    cfg = {"control": "8x6", "init": "scaramuzza", "mirror": "true"}
    res = calibrate(sim.observations, "surface", config=cfg, force=True)
    # well above the default ratio: with the ratio at infinity only the ratio holds it back
    assert res.info["noncentral_start"]["central_misfit_ratio"] > 4
    assert bool(tried_axial) == tried
