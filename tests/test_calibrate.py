"""End-to-end calibration: generic wide-angle initialisation, pose of rays beyond 90°, planar
and 3-D targets, fixed parameters, per-point covariances, degeneracy errors, a reduced Monte
Carlo check of the predicted covariance, and the published OCamCalib corners."""
from __future__ import annotations

import numpy as np
import pytest

from raycal.calibrate import calibrate
from raycal.calibrate.init import generic_init
from raycal.calibrate.pose import estimate_pose
from raycal.calibrate.synthetic import simulate_views
from raycal.errors import DegenerateError, InputError
from raycal.geometry import so3
from raycal.models import registry
from raycal.observations import Observations, Target, View


def kb190():
    # equidistant-like fisheye: 195° across the 1024 px width
    return registry.get("kannala-brandt")([300.0, 300.5, 511.2, 383.7, 0.012, -0.004, 0.0008, -5e-5],
                                          (1024, 768))


def mei_truth():
    cls = registry.get("mei")
    names = cls.param_names
    vals = {"xi": 0.9, "fx": 560.0, "fy": 561.0, "s": 0.0, "cx": 640.5, "cy": 400.2, "k1": -0.12,
            "k2": 0.03, "p1": 2e-4, "p2": -1e-4}
    return cls([vals[n] for n in names], (1280, 800))


def test_generic_init_wide_fisheye_recovers_focal_and_poses():
    truth = kb190()
    obs, P = simulate_views(truth, n_views=10, sigma_px=0.1, seed=3)
    poly, P0 = generic_init([(obs.object_points(v), v.pixels) for v in obs.views], obs.image_size)
    assert abs(poly.c[0] - 511.2) < 3 and abs(poly.c[1] - 383.7) < 3
    # rays beyond 90° are in the data
    d = poly.rays(np.concatenate([v.pixels for v in obs.views]))
    assert np.degrees(np.arccos(d[:, 2].min())) > 90
    for p, pt in zip(P0, P):
        dR = so3.log(so3.exp(p[:3]) @ so3.exp(pt[:3]).T)
        assert np.degrees(np.linalg.norm(dR)) < 3
        assert np.linalg.norm(p[3:] - pt[3:]) < 0.05 * np.linalg.norm(pt[3:])


def test_pose_of_view_beyond_90_degrees():
    truth = kb190()
    obs, P = simulate_views(truth, n_views=40, sigma_px=0.1, seed=5)
    worst = []
    for v, p in zip(obs.views, P):
        X = obs.object_points(v)
        Y = so3.transform(p[:3], p[3:], X)
        ang = np.degrees(np.arctan2(np.linalg.norm(Y[:, :2], axis=1), Y[:, 2]))
        worst.append(ang.max())
    i = int(np.argmax(worst))
    assert worst[i] > 90
    v = obs.views[i]
    pose, inl, r = estimate_pose(truth, obs.object_points(v), v.pixels)
    assert np.degrees(np.linalg.norm(so3.log(so3.exp(pose[:3]) @ so3.exp(P[i][:3]).T))) < 0.5
    assert np.sqrt(np.mean(np.sum(r[inl] ** 2, 1))) < 0.25


def test_pose_with_a_third_gross_outliers():
    """30 % of a view's points replaced by uniform random pixels: the robust pose equals the pose
    from the untouched points alone (0.05°, 0.1 % of the distance) and flags the replaced points. (Sigma clipping from the RMS of all points
    used to keep them — the outliers inflate the RMS — and the final least-squares polish then
    pulled the pose 30–80° away.)"""
    truth = kb190()
    obs, P = simulate_views(truth, n_views=6, sigma_px=0.1, seed=7)
    rng = np.random.default_rng(0)
    w, h = obs.image_size
    for v, p in zip(obs.views, P):
        q = v.pixels.copy()
        bad = rng.random(len(q)) < 0.3
        q[bad] = rng.uniform([0, 0], [w - 1, h - 1], (bad.sum(), 2))
        X = obs.object_points(v)
        pose, inl, _ = estimate_pose(truth, X, q)
        clean, _, _ = estimate_pose(truth, X[~bad], q[~bad])      # the same view without them
        assert np.degrees(np.linalg.norm(so3.log(so3.exp(pose[:3]) @ so3.exp(clean[:3]).T))) < 0.05
        assert np.linalg.norm(pose[3:] - clean[3:]) < 1e-3 * np.linalg.norm(clean[3:])
        far = np.linalg.norm(q - v.pixels, axis=1) > 5.0
        assert not np.any(inl & far)


@pytest.mark.parametrize("make", [kb190, mei_truth])
def test_calibrate_recovers_truth(make):
    truth = make()
    obs, P = simulate_views(truth, n_views=14, sigma_px=0.1, seed=11)
    res = calibrate(obs, truth.kind)
    assert res.converged
    assert 0.1 < res.rms_px < 0.16                        # √2 σ for 2-D noise of σ = 0.1 px
    assert 0.085 < res.sigma0 < 0.115
    sd = np.sqrt(np.diag(res.model.covariance))
    free = sd > 0
    z = (res.model.params - truth.params)[free] / sd[free]
    assert np.all(np.abs(z) < 4.5), z
    assert res.n_outliers <= 2


def test_outliers_and_known_sigma():
    truth = kb190()
    obs, _ = simulate_views(truth, n_views=10, sigma_px=0.2, seed=2, give_sigma=True)
    obs.views[1].pixels[5] += [15.0, -9.0]
    obs.views[4].pixels[0] += [-30.0, 2.0]
    res = calibrate(obs, "kannala-brandt")
    assert not res.inliers[1][5] and not res.inliers[4][0]
    assert res.sigma_known and 0.85 < res.sigma0 < 1.15     # σ given: σ0 ≈ 1
    assert res.rms_px < 0.35                                # simulation truth: √2 · 0.2 px = 0.28


def test_fixed_parameters_stay():
    truth = kb190()
    obs, _ = simulate_views(truth, n_views=8, sigma_px=0.1, seed=4)
    start = truth.with_params(truth.params * np.array([1.01, 0.99, 1, 1, 1, 1, 1, 1]))
    res = calibrate(obs, start, fixed=("k3", "k4"))
    assert res.model.params[6] == start.params[6] and res.model.params[7] == start.params[7]
    i = list(res.model.names()).index("k4")
    assert res.model.covariance[i, i] == 0
    with pytest.raises(InputError, match="not parameters"):
        calibrate(obs, "kannala-brandt", fixed=("nope",))


def test_cube_target_non_planar():
    truth = mei_truth()
    rng = np.random.default_rng(0)
    # three faces of a cube (0.3 m), 5×5 points each
    g = np.linspace(0.03, 0.27, 5)
    A, B = np.meshgrid(g, g)
    a, b = A.ravel(), B.ravel()
    z = np.zeros_like(a)
    pts = np.concatenate([np.stack([a, b, z], 1), np.stack([a, z, b], 1), np.stack([z, a, b], 1)])
    tgt = Target("cube", "points", np.arange(len(pts)), pts)
    views, Ps = [], []
    while len(views) < 8:
        rv = rng.normal(size=3)
        R = so3.exp(rv)
        # look at the cube corner from the octant of (1,1,1)
        c = np.array([0.15, 0.15, 0.15])
        dirc = np.array([1.0, 1.0, 1.0]) / np.sqrt(3) + rng.normal(0, 0.2, 3)
        cam = c + rng.uniform(0.6, 1.0) * dirc / np.linalg.norm(dirc)
        zc = (c - cam) / np.linalg.norm(c - cam)
        xc = np.cross([0, 0, 1.0], zc); xc /= np.linalg.norm(xc)
        yc = np.cross(zc, xc)
        Rw = np.stack([xc, yc, zc])                 # rows: camera axes in the object frame
        off = so3.exp(rng.normal(0, 0.5, 3) * np.array([0.6, 0.6, 0.1]))
        R = off @ Rw
        t = -R @ cam
        uv = truth.project(pts @ R.T + t)
        ok = np.all(np.isfinite(uv), 1) & truth.in_image(uv, margin=-2)
        if ok.sum() < 40:
            continue
        views.append(View(f"v{len(views)}", "cube", tgt.ids[ok], uv[ok] + rng.normal(0, 0.1, (ok.sum(), 2))))
        Ps.append(np.r_[so3.log(R), t])
    obs = Observations(truth.image_size, {"cube": tgt}, views)
    assert not tgt.planar
    res = calibrate(obs, "mei")
    assert res.rms_px < 0.2
    sd = np.sqrt(np.diag(res.model.covariance))
    free = sd > 0
    z = (res.model.params - truth.params)[free] / sd[free]
    assert np.all(np.abs(z) < 4.5), z


def test_degenerate_inputs():
    truth = kb190()
    obs, _ = simulate_views(truth, n_views=2, sigma_px=0.1, seed=1)
    with pytest.raises(DegenerateError, match="at least 3"):
        calibrate(obs, "kannala-brandt")
    # parallel boards: same orientation, different positions
    pin = registry.get("pinhole")([600.0, 600.0, 320.0, 240.0, 0, 0, 0, 0, 0], (640, 480))
    from raycal.observations import chessboard_target
    tgt = chessboard_target(8, 6, 0.03)
    views = []
    for k, t in enumerate([[-0.1, -0.05, 0.6], [0.0, -0.05, 0.7], [-0.05, 0.0, 0.8], [0.0, 0.0, 0.65]]):
        uv = pin.project(tgt.points @ so3.exp(np.array([0.3, 0.2, 0.1])).T + np.array(t))
        views.append(View(f"v{k}", "board", tgt.ids, uv + 0.05 * np.random.default_rng(k).normal(size=uv.shape)))
    with pytest.raises(DegenerateError, match="parallel"):
        calibrate(Observations((640, 480), {"board": tgt}, views), "pinhole")


def test_unknown_models():
    truth = kb190()
    obs, _ = simulate_views(truth, n_views=4, sigma_px=0.1, seed=1)
    with pytest.raises(InputError, match="unknown model"):
        calibrate(obs, "no-such-model")
    with pytest.raises(InputError, match="unknown model"):
        calibrate(obs, "no-such-model+ff")


def test_reduced_monte_carlo_coverage_and_trace_ratio():
    """A 20-seed version of benchmarks/bench_calibrate_mc.py (KB 195°, σ = 0.1 px)."""
    truth = kb190()
    est, covs = [], []
    for seed in range(20):
        obs, _ = simulate_views(truth, n_views=8, sigma_px=0.1, seed=100 + seed)
        res = calibrate(obs, truth, search_centre=False)
        est.append(res.model.params)
        covs.append(res.model.covariance)
    est, covs = np.array(est), np.array(covs)
    z = (est - truth.params) / np.sqrt(np.einsum("sii->si", covs))
    assert np.mean(np.abs(z) < 3) >= 0.95
    # projection of fixed rays: predicted vs empirical spread
    q = np.stack(np.meshgrid(np.linspace(100, 920, 5), np.linspace(80, 680, 4)), -1).reshape(-1, 2)
    P = truth.backproject(q)[:, :3]
    proj, pred = [], []
    for p, C in zip(est, covs):
        m = truth.with_params(p, covariance=C)
        uv, Cq = m.project_cov(P)
        proj.append(uv)
        pred.append(Cq)
    proj = np.array(proj)
    emp = np.trace(np.mean([np.cov(proj[:, i].T) for i in range(len(q))], axis=0))
    prd = np.trace(np.mean(np.array(pred), axis=(0, 1)))
    assert 0.6 < prd / emp < 1.6, prd / emp       # 20 seeds: the ratio's own spread is ~±25 %


# the parametric-calibration issue's targets on these corners (tighter than the published
# figures where it set one: Fisheye2 0.094 vs 0.1155, Ladybug 0.359 vs 0.3962)
@pytest.mark.parametrize("cam,model,target", [
    ("Fisheye2", "rational-tilted", 0.094), ("KaidanOmni", "kannala-brandt", 0.313),
    ("MiniOmni", "mei", 0.5355), ("Ladybug", "rational-tilted", 0.359)])
def test_ocamcalib_published_corners(real_data, cam, model, target):
    """Plain least squares over all published corners, as the published RMS is defined: at
    least as good as the published Improved-OCamCalib result on the same corners (Urban et al.
    2015, ``reference.json`` ``urban_subpixel``: 0.1155 / 0.3129 / 0.5355 / 0.3962 px)."""
    import json

    from raycal import observations
    d = real_data / "ocamcalib" / cam
    obs = observations.load(d / "urban_subpixel.obs.json")
    published = json.loads((d / "reference.json").read_text())["results"]["urban_subpixel"]
    assert published["n_points"] == obs.n_points
    res = calibrate(obs, model, loss="linear", reject=False)
    assert res.n_outliers == 0
    assert res.rms_px <= published["rms_per_point_px"], (res.rms_px, published["rms_per_point_px"])
    assert res.rms_px <= target, (res.rms_px, target)


def test_opencv_left_images_raycal_detection_pinhole(real_data):
    """OpenCV's stereo sample (left camera, the 6 views in the repository): raycal's own
    detection + raycal pinhole reach at least what OpenCV reaches on the same images (run here:
    findChessboardCorners + cornerSubPix + calibrateCamera with the same 5 coefficients)."""
    import cv2

    from raycal.detect import detect_images
    from raycal.targets import chessboard
    paths = sorted((real_data / "opencv_samples").glob("left*.jpg"))
    assert len(paths) == 6
    obs = detect_images(paths, chessboard(9, 6, 0.025))
    assert len(obs.views) == len(paths)
    res = calibrate(obs, "pinhole")
    assert res.n_outliers == 0
    grid = np.zeros((54, 3), np.float32)
    grid[:, :2] = 0.025 * np.mgrid[0:9, 0:6].T.reshape(-1, 2)
    corners = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        ok, c = cv2.findChessboardCorners(img, (9, 6))
        assert ok, p.name
        corners.append(cv2.cornerSubPix(img, c, (11, 11), (-1, -1),
                                        (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-3)))
    opencv_rms = cv2.calibrateCamera([grid] * len(paths), corners, obs.image_size, None, None)[0]
    assert res.rms_px <= opencv_rms, (res.rms_px, opencv_rms)
    # and at least OpenCV's published figure for its sample (0.3926 px, 5 coefficients on its
    # own corners of all 13 left images)
    assert res.rms_px <= 0.3926, res.rms_px
    # the detector's covariances are used as weights; the variance-factor test reports if
    # they disagree with the residuals (the covariance is then rescaled, never left optimistic)
    assert res.model.covariance is not None


def test_batched_planar_initialisation_equals_per_view():
    """The all-views-at-once stages 1–2 (planar targets) give the per-view code's polynomial,
    poses and cost (to round-off) at any centre, and the same centre from the grid search."""
    from raycal.calibrate import init as I
    truth = kb190()
    obs, _ = simulate_views(truth, n_views=8, sigma_px=0.1, seed=7)
    views = [(obs.object_points(v), np.asarray(v.pixels, float)) for v in obs.views]
    w, h = obs.image_size
    N = 0.5 * np.hypot(w, h)
    pfs = [I.plane_frame(X) for X, _ in views]
    pk = I._PlanarPack(views, pfs)
    for c in ([511.5, 383.5], [470.0, 410.0], [560.0, 350.0]):
        a = I._fit_at_centre(views, np.array(c), N, pfs)
        b = I._fit_at_centre_planar(pk, np.array(c), N)
        np.testing.assert_allclose(b[0].a, a[0].a, rtol=1e-9)
        for (Ra, ta), (Rb, tb) in zip(a[1], b[1]):
            np.testing.assert_allclose(Rb, Ra, atol=1e-11)
            np.testing.assert_allclose(tb, ta, atol=1e-11 * np.linalg.norm(ta))
        assert abs(b[2] - a[2]) <= 1e-9 * a[2]


def _centre_grid_case():
    """Six views of the 190° fisheye packed for the planar centre search, four centres (one far
    outside the image, where the fit has no solution) and the normalising length."""
    from raycal.calibrate import init as I
    obs, _ = simulate_views(kb190(), n_views=6, sigma_px=0.1, seed=3)
    views = [(obs.object_points(v), np.asarray(v.pixels, float)) for v in obs.views]
    pk = I._PlanarPack(views, [I.plane_frame(X) for X, _ in views])
    cs = [np.array(c) for c in ([511.5, 383.5], [470.0, 410.0], [560.0, 350.0], [-5e4, -5e4])]
    return pk, cs, 0.5 * np.hypot(*obs.image_size)


def test_centre_grid_in_one_pass_equals_one_centre_at_a_time():
    """The centre search's grid level in one vectorised pass (``_fit_at_centres_planar``) gives
    every centre's polynomial, poses and cost of the one-centre fit (to round-off: the same
    element-wise operations), including a centre where the fit has no solution."""
    from raycal.calibrate import init as I
    pk, cs, N = _centre_grid_case()
    batch = I._fit_at_centres_planar(pk, cs, N)
    assert len(batch) == len(cs) and sum(b is not None for b in batch) >= 3
    for c, b in zip(cs, batch):
        a = I._fit_at_centres_planar(pk, [c], N)[0]
        assert (a is None) == (b is None)
        if a is None:
            continue
        np.testing.assert_allclose(b[0].a, a[0].a, rtol=1e-12)
        np.testing.assert_array_equal(b[0].c, c)
        for (Ra, ta), (Rb, tb) in zip(a[1], b[1]):
            np.testing.assert_allclose(Rb, Ra, atol=1e-13)
            np.testing.assert_allclose(tb, ta, atol=1e-13 * np.linalg.norm(ta))
        assert abs(b[2] - a[2]) <= 1e-12 * a[2]


def test_duplicate_focal_starts_skipped_same_fit(monkeypatch):
    """A focal start whose centre/focal stage lands on an earlier start's point is skipped: the
    fit is that of running every start."""
    from raycal.calibrate import init as I
    truth = mei_truth()
    obs, _ = simulate_views(truth, n_views=6, sigma_px=0.0, seed=2)
    q = np.concatenate([v.pixels for v in obs.views])
    d = truth.unproject(q)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    cls = type(truth)
    kw = dict(centre=np.array([645.0, 395.0]), focal=500.0)
    calls = []
    import raycal.solver as S
    real = S.solve

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)
    monkeypatch.setattr(S, "solve", counting)
    m1, rms1 = I.fit_model_to_rays(cls, obs.image_size, q, d, **kw)
    n1 = len(calls)
    monkeypatch.setattr(I, "_same_point", lambda g, h, rtol=0: False)
    m2, rms2 = I.fit_model_to_rays(cls, obs.image_size, q, d, **kw)
    n2 = len(calls) - n1
    assert n1 < n2
    np.testing.assert_allclose(m1.params, m2.params, rtol=1e-7, atol=1e-9)
    assert abs(rms1 - rms2) <= 1e-6 * max(rms2, 1e-3)


def test_pose_start_without_ransac_when_plain_pnp_fits():
    """calibrate()'s start poses skip RANSAC when a plain hypothesis fits to 1 px (same pose);
    with 15 % gross outliers the plain PnP is off, RANSAC still runs and the pose is right."""
    from raycal.calibrate.pose import _median_error, _pnp_candidates
    truth = kb190()
    obs, P = simulate_views(truth, n_views=3, sigma_px=0.1, seed=9)
    v = obs.views[0]
    X = obs.object_points(v)
    q = np.array(v.pixels, float)
    a = estimate_pose(truth, X, q)[0]
    b = estimate_pose(truth, X, q, ransac_skip_px=1.0)[0]
    np.testing.assert_allclose(b, a, atol=1e-7)
    rng = np.random.default_rng(4)
    bad = rng.choice(len(q), 8, replace=False)
    q2 = q.copy()
    q2[bad] += rng.uniform(-80, 80, size=(len(bad), 2))
    d = truth.backproject(q2)[:, :3]
    assert min(_median_error(truth, X, q2, np.concatenate(h))
               for h in _pnp_candidates(d, X, ransac=False)) > 1.0
    pose, inl, _ = estimate_pose(truth, X, q2, ransac_skip_px=1.0)
    ang = np.degrees(np.linalg.norm(so3.log(so3.exp(pose[:3]) @ so3.exp(P[0][:3]).T)))
    assert ang < 0.5
    assert not inl[bad].any()


def test_joint_stage_of_all_centres_is_that_of_each_centre():
    """The joint stage 2 of a grid level solved for every centre at once
    (``_joint_stage2_all``) gives each centre's polynomial, poses and cost of the centre-by-centre
    reference (``_joint_stage2``) bit for bit, None where that gives None."""
    from raycal.calibrate import init as I
    pk, cs, N = _centre_grid_case()
    calls = []
    orig = I._joint_stage2_all

    def spy(*a):
        calls.append(1)
        return orig(*a)
    I._joint_stage2_all = spy
    try:
        batch = I._fit_at_centres_planar(pk, cs, N)
        I._joint_stage2_all = lambda *a: (_ for _ in ()).throw(np.linalg.LinAlgError())
        ref = I._fit_at_centres_planar(pk, cs, N)        # the centre-by-centre path
    finally:
        I._joint_stage2_all = orig
    assert calls and sum(b is not None for b in batch) >= 3
    for a, b in zip(ref, batch):
        assert (a is None) == (b is None)
        if a is None:
            continue
        assert np.array_equal(a[0].a, b[0].a) and np.array_equal(a[0].c, b[0].c) and a[2] == b[2]
        for (Ra, ta), (Rb, tb) in zip(a[1], b[1]):
            assert np.array_equal(Ra, Rb) and np.array_equal(ta, tb)
