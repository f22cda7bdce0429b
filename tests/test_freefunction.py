"""Free-function refinement (001 ch. 4): separable tables, memory (Eq 4.20, Table 7.2), the
U2D→D2U loop (L1391), local distortion fields and refine() on a simulated camera."""
from __future__ import annotations

import numpy as np
import pytest

from raycal import tables as ft
from raycal.calibrate import freefunction as ff
from raycal.calibrate.freefunction import joint as ffj
from raycal.models import registry
from raycal.models.freefunction import FreeFunctionModel


def blob_field(w, h, amp=8.0, size=350.0):
    """Two smooth cone-like y-blobs (001 §7.3 style) plus a gentle x wave."""
    def f(q):
        x, y = q[..., 0], q[..., 1]
        out = np.zeros(q.shape)
        for cx, cy, s in ((0.33 * w, 0.55 * h, 1.0), (0.7 * w, 0.4 * h, -1.0)):
            r = np.hypot(x - cx, y - cy) / (size / 2)
            out[..., 1] += s * amp * np.where(r < 1, (1 - r * r) ** 3, 0.0)
        out[..., 0] += 0.4 * np.sin(x / w * 3) * np.cos(y / h * 2)
        return out
    return f


# -- memory: Eq 4.20 and Table 7.2 -------------------------------------------------------------
@pytest.mark.parametrize("n,kb", [(4, 10.2), (6, 15.4), (8, 20.5), (10, 25.6), (12, 30.7), (14, 35.8), (16, 41)])
def test_table_7_2_memory(n, kb):
    b = ft.table7_2_bytes(1280, n, 4)
    assert round(b / 1000, 1) == pytest.approx(kb, abs=0.05)
    # the same from fitted tables' own memory report
    t = ft.SeparableTables(1280, 960, 4, np.zeros((320, n)), np.zeros((320, n)), np.zeros((240, n)))
    assert t.memory()["lh_bytes"] == b and t.memory()["ops_per_pixel"] == 2 * n


def test_eq_4_20_examples():
    assert ft.eq420_percent(1024, 512, 4) == pytest.approx(0.977, abs=0.001)     # "around 0.97 %"
    assert ft.eq420_percent(1280, 960, 8) == pytest.approx(1.146, abs=0.001)     # "around 1.15 %"
    # 81 KB of device memory (LH) and 112 KB at run time (LH + LV), 32-bit, native resolution
    t = ft.SeparableTables(1280, 960, 1, np.zeros((1280, 8)), np.zeros((1280, 8)), np.zeros((960, 8)), "chebyshev")
    m = t.memory()
    assert m["device_bytes"] == 81920 and m["runtime_bytes"] == 112640


# -- separable fits ------------------------------------------------------------------------------
def test_svd_exact_for_low_rank_and_optimal():
    w, h = 320, 240
    def f(q):
        x, y = q[..., 0] / w, q[..., 1] / h
        return np.stack([np.sin(3 * x) * (1 + y) + x * y ** 2, np.cos(2 * y) * x], -1)   # rank ≤ 3 jointly
    _, _, G = ft.node_grid(w, h, 4)
    F = f(G)
    for n in (3, 4):
        t = ft.fit_separable(F[..., 0], F[..., 1], w, h, 4, n, "svd")
        Fx, Fy = t.node_field()
        assert np.max(np.abs(Fx - F[..., 0])) < 1e-5 and np.max(np.abs(Fy - F[..., 1])) < 1e-5
    # rank-n truncated SVD is the best separable approximation: never worse than the Chebyshev basis
    g = blob_field(w, h, 3.0, 120.0)
    F = g(G)
    for n in (4, 8, 12):
        es = [np.linalg.norm(np.hstack(ft.fit_separable(F[..., 0], F[..., 1], w, h, 4, n, b).node_field())
                             - np.hstack([F[..., 0], F[..., 1]])) for b in ("svd", "chebyshev")]
        assert es[0] <= es[1] + 1e-9


def test_chebyshev_basis_exact_for_polynomials_in_y():
    w, h = 200, 150
    def f(q):
        x, yh = q[..., 0], (2 * q[..., 1] + 1) / h - 1
        return np.stack([np.cos(x / 50) * (1 - 3 * yh ** 4), x / w * yh ** 5], -1)
    t = ft.fit_field(f, w, h, 6, 5, "chebyshev")
    pts = np.stack(np.meshgrid(np.arange(0, w, 7.3), np.arange(0, h, 5.1)), -1).reshape(-1, 2)
    _, _, G = ft.node_grid(w, h, 5)
    assert np.max(np.abs(t(G) - f(G))) < 1e-5                      # exact on the nodes
    assert t.memory()["device_bytes"] == t.memory()["lh_bytes"]     # LV regenerated from the basis
    assert np.all(np.isfinite(t(pts)))


def test_tables_jacobian_matches_finite_differences(rng):
    w, h = 160, 120
    t = ft.fit_field(blob_field(w, h, 2.0, 60.0), w, h, 6, 4, "svd")
    q = rng.uniform([3, 3], [w - 4, h - 4], (20, 2))
    D, J = t(q, jacobian=True)
    eps = 1e-5
    for k in range(2):
        dq = np.zeros(2); dq[k] = eps
        Jn = (t(q + dq) - t(q - dq)) / (2 * eps)
        np.testing.assert_allclose(J[:, :, k], Jn, atol=1e-6)


def test_u2d_d2u_closed_loop_whole_image():
    """001 L1391: undistortion to 0.01–0.02 px; the closed loop u → U2D → D2U stays ≤ 0.02 px over
    every pixel of a 1280×960 image with 8 px blobs (n = 16, step 4)."""
    w, h = 1280, 960
    f = blob_field(w, h)
    u2d = ft.fit_field(f, w, h, 16, 4, "svd")
    d2u = ft.d2u_tables(u2d)
    pts = ft.check_grid(w, h, 1.0)           # every pixel centre and the borders
    loop = ft.closed_loop_error(u2d, d2u, pts[::3])
    assert loop["max"] <= 0.02, loop
    fit = ft.fit_errors(u2d, f, pts[::7])
    assert fit["max"] < 0.05 and fit["rmse_y"] < 0.005


def test_choose_tables_least_memory():
    w, h = 400, 300
    f = blob_field(w, h, 3.0, 120.0)
    t, info, tried = ft.choose_tables(f, w, h, threshold_px=0.02)
    assert info["met"] and info["max_px"] <= 0.02
    # every cheaper candidate tried before failed the threshold
    assert all(c["max_px"] > 0.02 for c in tried[:-1])
    assert all(c["bytes"] <= tried[-1]["bytes"] for c in tried)


# -- local distortion field ------------------------------------------------------------------------
def _samples(rng, w, h, n, f, sigma):
    P = rng.uniform([0, 0], [w, h], (n, 2))
    return P, f(P) + rng.normal(0, sigma, (n, 2))


def test_gaussian_pulses_normalisation(rng):
    w, h = 600, 400
    P = np.stack(np.meshgrid(np.arange(0, w, 15.0), np.arange(0, h, 15.0)), -1).reshape(-1, 2)
    r = np.tile([0.7, -0.3], (len(P), 1))
    g = ff.gaussian_pulses(P, r)                        # thesis defaults: domain 300, factor 1/5
    assert g.params["sigma"] == pytest.approx(60.0)
    inner = g(np.array([[300.0, 200.0]]))[0]
    # dense data: the weighted local mean, shrunk by λ/(Σw g + λ) (≪ 1 %)
    np.testing.assert_allclose(inner, [0.7, -0.3], rtol=0.01)
    far = g(np.array([[w + 160.0, 200.0]]))[0]           # beyond the 300 px window: exactly zero
    assert np.all(far == 0.0)
    np.testing.assert_allclose(g.grid(np.array([300.0, 10.0]), np.array([200.0]))[0],
                               g(np.array([[300.0, 200.0], [10.0, 200.0]])), rtol=1e-12)


def test_local_field_choice_by_held_out_error(rng):
    w, h = 640, 480
    f = blob_field(w, h, 3.0, 200.0)
    P, r = _samples(rng, w, h, 600, f, 0.1)
    groups = np.arange(len(P)) // 50
    lf = ff.fit_local_field(P, r, (w, h), sigma2=np.full(len(P), 0.01), groups=groups)
    assert lf.method != "zero"
    Q = rng.uniform([50, 50], [w - 50, h - 50], (400, 2))
    err = np.sqrt(np.mean(np.sum((lf(Q) - f(Q)) ** 2, 1)))
    base = np.sqrt(np.mean(np.sum(f(Q) ** 2, 1)))
    assert err < 0.25 * base
    # pure noise: nothing systematic to model → the zero field (never worse than no refinement)
    P2, r2 = _samples(rng, w, h, 400, lambda q: np.zeros(q.shape), 0.2)
    lf2 = ff.fit_local_field(P2, r2, (w, h), groups=np.arange(400) // 40)
    assert lf2.method == "zero" or np.sqrt(np.mean(lf2(P2) ** 2)) < 0.05


def test_gp_field_recovers_smooth_field(rng):
    w, h = 640, 480
    f = blob_field(w, h, 2.0, 250.0)
    P, r = _samples(rng, w, h, 700, f, 0.15)
    # length scale half the blobs' radius (125 px)
    g = ff.gp_field(P, r, sigma2=np.full(len(P), 0.15 ** 2), length=60.0)
    Q = rng.uniform([40, 40], [w - 40, h - 40], (300, 2))
    e = g(Q) - f(Q)
    assert np.sqrt(np.mean(e ** 2)) < 0.075                # below half the 0.15 px noise


def test_local_outliers_keeps_systematic_drops_gross(rng):
    w, h = 640, 480
    f = blob_field(w, h, 8.0, 300.0)
    P, r = _samples(rng, w, h, 800, f, 0.1)
    bad = rng.choice(800, 10, replace=False)
    r[bad] += rng.normal(0, 15, (10, 2))
    flags = ff.local_outliers(P, r)
    assert set(bad) <= set(np.flatnonzero(flags))
    assert flags.sum() <= 25                                 # the blobs themselves survive


# -- refine on a simulated camera -----------------------------------------------------------------
def test_refine_lowers_held_out_error():
    """Truth: a pinhole camera + 4 px local y-blobs. The initial model is the true pinhole (as an
    ideal calibration would give); refine() must find the blobs from the residuals and bring the
    RMS on NEW views (poses re-estimated from their own points) to the noise level."""
    from raycal.calibrate.pose import estimate_pose
    from raycal.calibrate.result import CalibrationResult
    from raycal.calibrate.synthetic import simulate_views
    from raycal.geometry import so3

    base = registry.get("pinhole").example_model()
    w, h = base.image_size
    truth = FreeFunctionModel.wrap(base, ft.fit_field(blob_field(w, h, 4.0, 350.0), w, h, 16, 8, "svd"))
    obs, poses = simulate_views(truth, n_views=10, cols=15, rows=10, spacing=0.025, sigma_px=0.1, seed=3)
    res_list, inl = [], []
    for v, p in zip(obs.views, poses):
        X = obs.object_points(v)
        res_list.append(np.asarray(v.pixels) - base.project(so3.transform(p[:3], p[3:], X)))
        inl.append(np.ones(len(X), bool))
    rms0 = float(np.sqrt(np.mean(np.concatenate([np.sum(r ** 2, 1) for r in res_list]))))
    res = CalibrationResult(model=base, poses=np.array(poses), residuals=res_list, inliers=inl,
                            rms_px=rms0, n_points=sum(map(len, inl)), n_outliers=0, converged=True,
                            sigma0=1.0, view_rms=np.zeros(len(inl)))
    # (the held-out choice of the field scale and the table search are exercised in the benchmark)
    out = ff.refine(res, obs, guard=False, n=16, step=8)
    m = out.model
    assert m.kind == "pinhole+ff" and isinstance(m, FreeFunctionModel)
    assert out.rms_px < 0.2 < rms0
    test_obs, _ = simulate_views(truth, n_views=4, cols=15, rows=10, spacing=0.025, sigma_px=0.1, seed=11)
    def held_out(model):
        e = np.concatenate([estimate_pose(model, test_obs.object_points(v), v.pixels)[2] for v in test_obs.views])
        return float(np.sqrt(np.mean(np.sum(e ** 2, 1))))
    before, after = held_out(base), held_out(m)
    assert after < 0.2 and after < 0.5 * before, (before, after)


def test_ff_model_file_roundtrip(tmp_path):
    import raycal
    m = FreeFunctionModel.example_model()
    raycal.save(m, tmp_path / "m.json")
    m2 = raycal.load(tmp_path / "m.json")
    assert m2.kind == "pinhole+ff" and registry.get("pinhole+ff") is FreeFunctionModel
    q = np.array([[100.0, 200.0], [640.0, 400.0]])
    np.testing.assert_array_equal(m2.backproject(q), m.backproject(q))
    P = np.array([[0.1, -0.2, 1.0]])
    u = m.base.project(P)
    np.testing.assert_allclose(m.project(P), u + m.u2d(u), atol=1e-12)


def test_joint_field_converges_on_blob_camera():
    """001 §7.3 blob camera (thesis-mpc-blobs: Tschebycheff + 350 px / 8 px y-blobs), Tschebycheff
    calibrated on 70 % of the points: the joint field + pose fit must iterate to convergence —
    its noise estimate reaches the true 0.01 px noise (a stopped-early fit reads its own misfit
    as noise and shrinks the field) and held-out points of the same views fall to 0.03 px y-RMSE
    (Tschebycheff alone: > 1 px)."""
    from raycal.calibrate import calibrate
    from raycal.calibrate.pose import refine_pose
    from raycal.geometry import so3
    from raycal.observations import Observations, View
    from raycal.sim import presets
    sim = presets.simulate("thesis-mpc-blobs", views=40, noise=0.01, seed=0)
    rng = np.random.default_rng(1)
    tr, te = [], []
    for v in sim.observations.views:
        m = rng.random(v.n) < 0.3
        tr.append(View(v.image, v.target, v.ids[~m], v.pixels[~m], None, dict(v.extra)))
        te.append((sim.observations.object_points(v)[m], v.pixels[m]))
    o = sim.observations
    train = Observations(o.image_size, o.targets, tr, o.units, o.source, dict(o.extra))
    # Tschebycheff alone leaves the blobs (0.8 px per coordinate, 36× the corners' scatter): a
    # broken fit on its own (refused unless forced), the start of the refinement here. The
    # simulated board is flat and the held-out points below are of the flat board: no warp
    # (with auto, the sag would absorb part of the blobs and the field would see warped points)
    res = calibrate(train, "tschebycheff", loss="linear", reject=False, force=True, warp="none")
    data = ff.view_arrays(train, res)
    poses = np.array(res.poses)
    for i, (X, q, cov) in enumerate(data):
        poses[i] = refine_pose(res.model, X, q, poses[i, :3], poses[i, 3:], cov, robust=True).g
    w, h = res.model.image_size
    f, P = ff.joint_field(res.model, data, poses, (w, h), spacing=min(w, h) / 16)
    assert 0.5e-4 < f.params["noise2"] < 2e-4, f.params["noise2"]
    E, E0 = [], []
    for i, (X, q) in enumerate(te):
        u = res.model.project(so3.transform(P[i, :3], P[i, 3:], X))
        E.append(q - u - f(u))
        E0.append(q - res.model.project(so3.transform(res.poses[i, :3], res.poses[i, 3:], X)))
    E, E0 = np.concatenate(E), np.concatenate(E0)
    assert np.sqrt(np.mean(E0[:, 1] ** 2)) > 1.0
    assert np.sqrt(np.mean(E[:, 1] ** 2)) <= 0.03, np.sqrt(np.mean(E[:, 1] ** 2))


def test_joint_step_structured_equals_dense_normal_equations(rng):
    """The structured Gauss–Newton step (field block factorised once, poses from their Schur
    complement) solves the same damped normal equations as the dense assembly."""
    N, V, F = 300, 5, 40
    own = np.sort(rng.integers(0, V - 1, N))          # the last view has no points: δpose = 0
    A = rng.normal(size=(N, 2, 6))
    B = rng.normal(size=(N, F))
    r = rng.normal(size=(N, 2))
    reg_f = np.r_[np.full(F - 5, 0.3), np.zeros(5)] + 1e-12
    damp = 0.05 * rng.random((V, 6)) + 1e-12
    dp, c = ffj.normal_solve(A, own, V, B, r, reg_f, damp)
    dp0, c0 = ffj.normal_solve_dense(A, own, V, B, r, reg_f, damp)
    np.testing.assert_allclose(dp, dp0, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(c, c0, rtol=1e-9, atol=1e-12)
    assert np.all(dp[V - 1] == 0.0)


def test_stacked_pose_jacobians_match_finite_differences(rng):
    from raycal.geometry import so3
    m = registry.get("tschebycheff").example_model()
    poses = np.array([[0.1, -0.2, 0.05, 0.02, -0.01, 1.2], [-0.3, 0.1, 0.2, -0.05, 0.03, 0.9]])
    X = np.c_[rng.uniform(-0.15, 0.15, (40, 2)), np.zeros(40)]
    own = np.repeat([0, 1], 20)
    u, J = ffj.pose_jacobians_stacked(m, poses, X, own)
    assert np.all(np.isfinite(J)) and np.all(np.isfinite(u))
    eps = 1e-6
    for k in range(2):
        Xk = X[own == k]
        np.testing.assert_allclose(u[own == k], m.project(so3.transform(poses[k, :3], poses[k, 3:], Xk)), atol=1e-12)
        for j in range(6):
            d = np.zeros(6); d[j] = eps
            up = m.project(so3.transform(*np.split(poses[k] + d, [3]), Xk))
            um = m.project(so3.transform(*np.split(poses[k] - d, [3]), Xk))
            np.testing.assert_allclose(J[own == k, :, j], (up - um) / (2 * eps), rtol=1e-6, atol=1e-4)
