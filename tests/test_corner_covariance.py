"""Honest per-corner covariances (issue 11): correlated noise and corner-model misfit, estimated
from the image, checked against the truth of rendered boards, a Monte Carlo of correlated noise,
and the a-posteriori σ̂0 of real calibrations; and the rendering flags of ``raycal simulate``."""
from __future__ import annotations

import functools
import json

import cv2
import numpy as np
import pytest

from raycal import targets
from raycal.analysis.corner_differences import second_differences
from raycal.calibrate import calibrate
from raycal.cli.main import main
from raycal.detect import detect_chessboard, detect_image, detect_images
from raycal.detect.chessboard import _local_spacing, board_noise
from raycal.detect.covariance import corner_covariance, mahalanobis2, noise_sigma
from raycal.detect.refine import refine_symmetric
from test_detect_chessboard import facing_pose, fisheye190, render_view


# ---------------------------------------------------------------- correlated noise, Monte Carlo
def test_correlated_noise_monte_carlo():
    """JPEG-like correlated noise (white noise through a 1 px Gaussian, σ = 3 grey levels): the
    autocovariance estimated from ONE noisy image matches the truth (the renderer adds no noise),
    and the covariance built from it describes the scatter of the corners over 30 independent
    draws to within a factor 2 in variance (the issue's honesty band is a factor 2 in σ; measured
    0.64: the linear propagation overstates a little, as for white noise in
    test_detect_chessboard, and the misfit gate lets some correlated noise through), while the
    white model at the Laplacian noise level (the former covariance) understates it > 3×."""
    from raycal.sim import presets
    cam = presets.camera("thesis-pinhole")
    tgt = targets.chessboard(5, 4, 0.03)
    rv, tv = facing_pose(cam, (500, 380), 0.5, tgt, (0.3, -0.2), 0.4)
    res = render_view(cam, tgt, rv, tv, blur_sigma=1.0, noise_sigma=0.0)
    clean = res.image.astype(float)
    g = res.pixels
    rad = np.clip(0.5 * _local_spacing(g.reshape(4, 5, 2)).ravel(), 2, 12)
    rng = np.random.default_rng(5)

    def noise():
        n = cv2.GaussianBlur(rng.normal(0, 1, clean.shape), (0, 0), 1.0)
        return 3.0 * n / 0.2821          # σ = 3 grey levels (0.2821 = √(1/(4π)) for a 1 px kernel)

    first = clean + noise()
    acov = board_noise(first, g.reshape(4, 5, 2), noise_sigma(first))
    lag = np.arange(-3, 4)
    truth = 9.0 * np.exp(-(lag[:, None] ** 2 + lag[None] ** 2) / 4.0)    # 1 px Gaussian, twice
    assert np.abs(acov - truth).max() < 0.05 * 9.0
    r = refine_symmetric(first, g, rad, sigma_n=noise_sigma(first), want_influence=True)
    pred = corner_covariance(r.influence, r.sigma_res, acov, dof=r.dof)
    white = r.cov                         # σ_n² (Laplacian estimate) through the estimator
    sols = []
    for _ in range(30):
        rr = refine_symmetric(clean + noise(), g, rad, sigma_n=3.0, want_cov=False)
        assert rr.ok.all()
        sols.append(rr.pixels)
    sols = np.array(sols)
    d = sols - sols.mean(0)
    emp = np.einsum("kni,knj->nij", d, d) / (len(sols) - 1)
    tr = lambda c: np.trace(c, axis1=1, axis2=2).sum()
    assert 0.5 <= tr(emp) / tr(pred) <= 2.0, tr(emp) / tr(pred)
    assert tr(emp) / tr(white) > 3.0, tr(emp) / tr(white)


# ---------------------------------------------------------------- small squares, correlated noise
def _small_square_views(blur, noise, spacing, n, seed=0):
    """Rendered 7×11 boards through the conic catadioptric preset (12–14 px squares, sheared and
    curved as on the OCamCalib MiniOmni images) with JPEG-like correlated noise (white noise
    through a 1 px Gaussian, σ = ``noise`` grey levels): (image, exact corner pixels)."""
    from raycal.sim import presets
    cam = presets.camera("thesis-conic-catadioptric")
    tgt = targets.chessboard(7, 11, spacing)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        ang = rng.uniform(0, 2 * np.pi)
        px = (512 + 190 * np.cos(ang), 384 + 190 * np.sin(ang))
        rv, tv = facing_pose(cam, px, 0.9, tgt, rng.normal(0, 0.2, 2), rng.uniform(-0.5, 0.5))
        res = render_view(cam, tgt, rv, tv, blur_sigma=blur, noise_sigma=0.0)
        nz = cv2.GaussianBlur(rng.normal(0, 1, res.image.shape), (0, 0), 1.0) / 0.2821
        img = np.clip(np.round(res.image + noise * nz), 0, 255).astype(np.uint8)
        out.append((img, res.pixels))
    return out


def test_small_square_noise_autocov():
    """On squares too small for the flat margin of noise_autocov (none left 5 px from every
    edge) the blob estimate recovers the truth of the rendered correlated noise: lag-0 within
    15 % and the summed autocovariance (the low-frequency power that moves a corner) within 20 %
    (truth: σ² exp(−|d|²/4), a 1 px Gaussian twice; the white fallback had 1/50 of that sum)."""
    from raycal.detect.covariance import small_square_autocov
    img, _ = _small_square_views(1.0, 2.0, 0.06, 1)[0]
    det = detect_chessboard(img, 7, 11, mirrored=True)
    assert det is not None
    g = np.full((77, 2), np.nan)
    g[det.ids] = det.pixels
    g = g.reshape(11, 7, 2)
    outline = np.concatenate([g[0], g[1:, -1], g[-1, ::-1], g[-2:0:-1, 0]])
    mask = np.zeros(img.shape, np.uint8)
    cv2.fillPoly(mask, [np.round(outline).astype(np.int32).reshape(-1, 1, 2)], 1)
    from raycal.detect.covariance import noise_autocov
    assert noise_autocov(img.astype(float), mask.astype(bool)) is None      # the old path: white
    c = small_square_autocov(img.astype(float), mask.astype(bool))
    d = np.arange(-3, 4)
    truth = 4.0 * np.exp(-(d[:, None] ** 2 + d[None] ** 2) / 4.0)
    assert abs(c[3, 3] / truth[3, 3] - 1) < 0.15, c[3, 3]
    assert abs(c.sum() / truth.sum() - 1) < 0.2, (c.sum(), truth.sum())


@pytest.mark.parametrize("blur, noise, spacing", [(1.0, 2.0, 0.06), (1.0, 3.0, 0.05)])
def test_small_square_mahalanobis(blur, noise, spacing):
    """Small, sheared, curved squares (the catadioptric render above, 12–14 px) with correlated
    noise: the mean squared Mahalanobis error of the detected corners against the exact
    projections is in the issue's [1.6, 2.6] band (ideal 2, χ² with 2 degrees of freedom).
    Measured before the blob estimate, with the white fallback at the Laplacian noise level:
    4.84 and 6.04 (optimistic)."""
    from scipy.spatial import cKDTree
    m2 = []
    for img, truth in _small_square_views(blur, noise, spacing, 5):
        det = detect_chessboard(img, 7, 11, mirrored=True)
        if det is None:
            continue
        _, j = cKDTree(truth).query(det.pixels)       # 7 + 11 even: the 180° ids are ambiguous
        m2.append(mahalanobis2(det.pixels - truth[j], det.cov_px))
    assert len(m2) >= 4
    m2 = np.concatenate(m2)
    assert 1.6 <= m2.mean() <= 2.6, m2.mean()


# ---------------------------------------------------------------- rendered boards: truth
def _cases():
    from raycal.sim import presets
    rng = np.random.default_rng(7)
    tgt = targets.chessboard(9, 6, 0.03)
    pin, fe = presets.camera("thesis-pinhole"), fisheye190()
    return tgt, [(pin, facing_pose(pin, (400, 300), 0.6, tgt, rng.normal(0, 0.4, 2), rng.uniform(-1, 1))),
                 (fe, facing_pose(fe, (300, 250), 0.35, tgt, rng.normal(0, 0.3, 2), rng.uniform(-1, 1)))]


@pytest.mark.parametrize("blur", [0.5, 1.0, 1.5])
@pytest.mark.parametrize("noise", [0.5, 2.0, 4.0])
def test_rendered_mahalanobis(blur, noise):
    """Done-when: the mean squared Mahalanobis error of the detected corners against the
    renderer's exact corner projections is in [1.6, 2.6] (ideal 2: χ² with 2 degrees of freedom;
    the band of test_detect_chessboard) at optics blur 0.5 / 1.0 / 1.5 px × sensor noise
    0.5 / 2 / 4 grey levels (a pinhole and a 190° fisheye board). Before the B-spline
    refinement (Keys interpolation) the low-noise cells at blur ≥ 1 px measured 3.8: the
    interpolation's ≈0.005 px phase bias exceeded the 0.5 grey-level noise; without the
    blur × curvature correction the fisheye cell (blur 1.5, noise 0.5) measured 3.54."""
    tgt, cases = _cases()
    m2 = []
    for k, (cam, (rv, tv)) in enumerate(cases):
        res = render_view(cam, tgt, rv, tv, blur_sigma=blur, noise_sigma=noise, seed=11 + k)
        det = detect_chessboard(res.image, 9, 6)
        assert det is not None and det.n >= 0.8 * len(res.ids)      # the detector's min_fraction
        truth = dict(zip(res.ids.tolist(), res.pixels))
        e = np.array([det.pixels[i] - truth[int(d)] for i, d in enumerate(det.ids)])
        m2.append(mahalanobis2(e, det.cov_px))
    m2 = np.concatenate(m2)
    assert 1.6 <= m2.mean() <= 2.6, m2.mean()


@pytest.mark.parametrize("blur", [0.5, 0.8])
def test_bayer_axis_aligned_mahalanobis(blur):
    """A colour sensor's two-pixel lattice: boards rendered through an RGGB mosaic (sensor noise 1
    grey level), demosaiced by OpenCV and converted to grey, with the board's edges within 1° of
    the pixel axes (as the OpenCV sample images left01 / left04 / left12, whose calibration
    residuals alternate with floor(c) mod 2): the mean squared Mahalanobis error of the detected
    corners against the renderer's exact projections is in the issue's [1.6, 2.6] band (ideal
    2). Measured before the lattice term (raycal.detect.lattice_phase): 21.7 and 4.08 — the
    error ±0.011 / ±0.004 px periodic in the corner's position mod 2 px adds up along an
    axis-aligned edge, the misfit term propagated it as white noise."""
    from raycal.sim import presets
    cam = presets.camera("thesis-pinhole")
    tgt = targets.chessboard(9, 6, 0.03)
    rng = np.random.default_rng(0)
    m2 = []
    for k in range(4):
        px = (512 + rng.uniform(-150, 150), 384 + rng.uniform(-100, 100))
        rv, tv = facing_pose(cam, px, 1.0, tgt, rng.normal(0, 0.15, 2), rng.normal(0, 0.005))
        res = render_view(cam, tgt, rv, tv, blur_sigma=blur, noise_sigma=1.0, seed=k, mosaic="RGGB")
        grey = cv2.cvtColor(cv2.cvtColor(res.image, cv2.COLOR_BayerRG2BGR), cv2.COLOR_BGR2GRAY)
        det = detect_chessboard(grey, 9, 6)
        assert det is not None and det.n >= 0.8 * len(res.ids)
        truth = dict(zip(res.ids.tolist(), res.pixels))
        e = np.array([det.pixels[i] - truth[int(d)] for i, d in enumerate(det.ids)])
        m2.append(mahalanobis2(e, det.cov_px))
    m2 = np.concatenate(m2)
    assert 1.6 <= m2.mean() <= 2.6, m2.mean()


def test_blur_curvature_shift():
    """A noise-free 190° fisheye board blurred by 2.5 px: the blur variance measured at the
    saddles is the renderer's (2.5² + pixel area 1/12 + the refinement's 0.7² pre-smoothing +
    the spline's 1/3, ±5 %), and subtracting the σ²κ/2 shift halves the corners' error against
    the exact projections (uncorrected 0.0096 px median, measured; corrected 0.0043)."""
    from raycal.detect.chessboard import _line_geometry
    from raycal.detect.refine import blur_curvature_shift, prepare
    tgt = targets.chessboard(9, 6, 0.03)
    fe = fisheye190()
    rng = np.random.default_rng(7)
    rng.normal(0, 0.4, 2), rng.uniform(-1, 1)              # the poses of _cases()
    rv, tv = facing_pose(fe, (300, 250), 0.35, tgt, rng.normal(0, 0.3, 2), rng.uniform(-1, 1))
    res = render_view(fe, tgt, rv, tv, blur_sigma=2.5, noise_sigma=0.0)
    det = detect_chessboard(res.image, 9, 6)
    assert det is not None and det.n == 54
    truth = res.pixels[np.argsort(res.ids)][det.ids]
    g = np.full((54, 2), np.nan)
    g[det.ids] = det.pixels
    t, kn = _line_geometry(g.reshape(6, 9, 2))
    rad = np.clip(0.5 * _local_spacing(g.reshape(6, 9, 2)).ravel(), 2, 12)
    d, s2 = blur_curvature_shift(prepare(res.image.astype(float)), g, t.reshape(-1, 2, 2),
                                 kn.reshape(-1, 2, 2), rad)
    assert abs(np.nanmedian(s2) / (2.5 ** 2 + 1 / 12 + 0.49 + 1 / 3) - 1) < 0.05, np.nanmedian(s2)
    err = np.median(np.linalg.norm(det.pixels - truth, axis=1))
    raw = np.median(np.linalg.norm(det.pixels + d[det.ids] - truth, axis=1))
    assert err < 0.6 * raw, (err, raw)
    # straight edges (a distortion-free pinhole) are not shifted
    from raycal.sim import presets
    pin = presets.camera("thesis-pinhole")
    rv, tv = facing_pose(pin, (400, 300), 0.6, tgt, (0.3, -0.2), 0.4)
    res = render_view(pin, tgt, rv, tv, blur_sigma=2.5, noise_sigma=0.0)
    det = detect_chessboard(res.image, 9, 6)
    t, kn = _line_geometry(det.pixels[np.argsort(det.ids)].reshape(6, 9, 2))
    d, _ = blur_curvature_shift(prepare(res.image.astype(float)), det.pixels[np.argsort(det.ids)],
                                t.reshape(-1, 2, 2), kn.reshape(-1, 2, 2), 12.0)
    assert np.abs(d).max() < 2e-4


# ---------------------------------------------------------------- real images: σ̂0
def _ocam(real_data, sub):
    d = json.loads((real_data / "ocamcalib" / sub / "urban_subpixel.obs.json").read_text())
    t = next(iter(d["targets"].values()))
    pts = np.array(t["points"])
    nx, ny = len(np.unique(pts[:, 0])), len(np.unique(pts[:, 1]))
    return sorted((real_data / "ocamcalib" / sub).glob("*.jpg")), targets.chessboard(nx, ny, float(t["spacing"]))


_MODELS = {"opencv-left": "pinhole", "Fisheye2": "kannala-brandt", "MiniOmni": "scaramuzza"}


@functools.lru_cache(maxsize=None)
def _real_obs(camera, real):
    """Detection of the repository subset (shared by the tests below)."""
    if camera == "opencv-left":
        paths = sorted((real / "opencv_samples").glob("left0*.jpg"))
        obs = detect_images(paths, targets.chessboard(9, 6, 0.025))
    else:
        paths, tgt = _ocam(real, camera)
        obs = detect_images(paths, tgt, mirrored=None)
    assert len(obs.views) == len(paths)
    return obs


@functools.lru_cache(maxsize=None)
def _real_fit(camera, real, target_sigma=None):
    """The subset's calibration weighted by the detector's covariances: by default with the
    target points' σ estimated where the residuals repeat at the same board point
    (calibrate/target_variance.py); ``target_sigma=0``: the nominal (flat) board."""
    obs = _real_obs(camera, real)
    return obs, calibrate(obs, _MODELS[camera], target_sigma=target_sigma)


def _board_frame_residuals(obs, res):
    """Residuals of every view mapped into board units (squares) by the local board-to-image
    Jacobian of the detected grid, ``(views, points, 2)`` (NaN: missing, rejected)."""
    t = next(iter(obs.targets.values()))
    cols, rows = int(t.extra["cols"]), int(t.extra["rows"])
    out = np.full((len(obs.views), rows * cols, 2), np.nan)
    for k, (v, r, inl) in enumerate(zip(obs.views, res.residuals, res.inliers)):
        g = np.full((rows * cols, 2), np.nan)
        g[v.ids] = v.pixels
        g = g.reshape(rows, cols, 2)
        jac = np.stack([np.gradient(g, axis=1), np.gradient(g, axis=0)], -1).reshape(-1, 2, 2)
        rr = np.full((rows * cols, 2), np.nan)
        rr[v.ids] = np.where(np.asarray(inl, bool)[:, None], r, np.nan)
        ok = np.all(np.isfinite(jac.reshape(-1, 4)), 1) & np.all(np.isfinite(rr), 1)
        out[k, ok] = np.linalg.solve(jac[ok], rr[ok][..., None])[..., 0]
    return out


# measured on the repository subset (pinhole / kannala-brandt / scaramuzza) with the default
# board-warp estimation (--warp auto) and the target points' σ estimated where the residuals
# repeat at the same board point: σ̂0 1.35 / 1.76 / 4.06; the pixel group alone 1.45 / 1.76 /
# 5.08; estimated target σ 0.073 ± 0.004 mm / not estimated (F = 1.47, p = 0.0046 ≥ 0.001) /
# 1.01 ± 0.05 mm (OpenCV left before the detector's lattice term: 1.95, 2.17, 0.077 mm). With
# the nominal board (target_sigma=0): 2.96 (3.82 before) / 1.76 / 8.06 (MiniOmni since
# its squares' noise is measured, small_square_autocov: 3.55 / 4.43 / 7.11 with the white
# fallback; 4.13 / 2.24 / 7.41 also without the warp: Fisheye2's board sags by 0.36 / 0.92 mm).
# OpenCV left: the pixel group's excess was corner-to-corner (second differences of the residuals
# along the rows and columns, which cancel any smooth model or pose error, were 2.6× and 2.0× the
# detector's prediction in left01 / left04): those images' board edges lie within 2° of the pixel
# axes, and their residuals alternate with floor(c) mod 2 — an error locked to the sensor's
# two-pixel lattice (demosaicing) that adds up along an axis-aligned edge. The detector's lattice
# term (raycal.detect.lattice_phase, test_bayer_axis_aligned_mahalanobis) brings them to 1.05 /
# 1.02, the subset's σ̂0 to 1.35 and its pixel group's to 1.45 (measured).
# MiniOmni: a board error of ~1 mm is not printing; scaramuzza leaves a systematic field by the
# model-error test (p ≈ 0), so the VCE takes a model error common to the four similar views for
# the board's. No model both fits and brings σ̂0 under 2 (bench_ff_sigma0, subset / full 15
# views): scaramuzza+ff, with its own σ̂0 (its weighted residuals over its effective redundancy,
# the field's 40 / 228 effective parameters subtracted, tests/test_ff_sigma0.py), has σ̂0 6.28 /
# 6.32 and is still systematic (p = 2e-6 / 0.02, with the field counted as known: an
# optimistic test); the surface model passes the test on the subset (p = 1, RMS 0.062 px)
# with σ̂0 9.56 over its effective redundancy (8.06 with the white fallback). The corner-to-corner
# residuals are 2.3× the detector's prediction with the board's error estimated (4.2× on the 15
# views), but the corner images do not show why (bench_detcov_diagnostics): their misfit is
# mostly shading (< 0.7 σ of shift), propagating it with its own correlation would add only
# 1.3–2× in variance (and 2–8× on Fisheye2, where the covariances are honest), and what remains
# correlates between views at the same image point (the mirror's surface) and repeats at the
# same board point: errors of the geometry, not of the detection.
# Rendered through the subset's own fit at its poses (the same curved rows and small squares),
# the detector's covariances are honest (test_real_miniomni_geometry_is_not_the_excess).
_REAL_OPEN = {"MiniOmni": "measured σ̂0 4.06 (pixel group 5.08): scaramuzza does not fit "
                          "MiniOmni (model-error test), its misfit read as a 1.0 mm board error; "
                          "scaramuzza+ff's own σ̂0 6.28 (still systematic); the corner-to-corner "
                          "excess is fixed in the image and on the board (geometry)"}
_PIXEL_OPEN = {"MiniOmni": "pixel group σ̂0 5.08: scaramuzza does not fit MiniOmni"}


@pytest.mark.parametrize("camera", ["opencv-left", "Fisheye2", "MiniOmni"])
def test_real_sigma0(real_data, camera, request):
    """Done-when: a calibration weighted by the detector's covariances, with a model that fits
    (pinhole: OpenCV's sample calibration; kannala-brandt on Fisheye2; scaramuzza on MiniOmni,
    OCamCalib's own model), has σ̂0 in [0.5, 2] (σ̂0 = 1 when the covariances describe the
    errors; it was 102 / 11.8 / 13.2 with the noise-only covariance). The board's point error
    is estimated from the data where they show it (variance components), with its σ and the
    pixel group's own σ̂0 reported beside the overall one."""
    if camera in _REAL_OPEN:
        request.applymarker(pytest.mark.xfail(strict=True, reason=_REAL_OPEN[camera]))
    obs, res = _real_fit(camera, real_data)
    assert res.sigma_known
    ts = res.model.metadata["target_sigma_mm"]
    if ts["estimated"]:
        # the estimate is the variance components' fixed point: the board's own group has
        # σ̂0 = 1 (to the iteration's tolerance, 0.2 % in σ̂0²)
        vc = res.model.metadata["target_points"]["variance_components"]
        assert ts["sigma0"] == res.sigma0 and abs(vc["sigma0_target_group"] - 1) < 0.01, vc
    assert 0.5 <= res.sigma0 <= 2.0, res.sigma0


@pytest.mark.parametrize("camera", ["opencv-left", "Fisheye2", "MiniOmni"])
def test_real_pixel_group_sigma0(real_data, camera, request):
    """The pixel observations' own σ̂0 (their weighted square sum over their redundancy, the
    board's estimated error taken out) in [0.5, 2]: the detector's covariances describe the
    image errors, not only the overall fit (the same band as the overall σ̂0)."""
    if camera in _PIXEL_OPEN:
        request.applymarker(pytest.mark.xfail(strict=True, reason=_PIXEL_OPEN[camera]))
    obs, res = _real_fit(camera, real_data)
    ts = res.model.metadata["target_sigma_mm"]
    s0 = ts["sigma0_px_group"] if ts["estimated"] else res.sigma0
    assert 0.5 <= s0 <= 2.0, s0


def test_real_excess_is_target_error(real_data):
    """Why σ̂0 > 2 on the real subsets is not the detector's doing. (a) OpenCV left and MiniOmni:
    the residuals, mapped into the board's frame, repeat at the same board point in every view
    (one-way analysis of variance by point id, p < 1e-4; measured F = 7.7 and 4.9, where errors
    of the detection, independent between images, give F ≈ 1): an error of the printed target,
    which no image of it can show. (b) Fisheye2: the corner-to-corner part of the residuals
    (second differences along the board's rows and columns, which cancel any smooth field) is
    what the detector's covariances predict (ratio of RMS to predicted within [0.7, 1.4];
    measured 0.99): its excess is a smooth field (target shape or lens model)."""
    from scipy.stats import f as fdist
    for camera in ("opencv-left", "MiniOmni"):
        obs, res = _real_fit(camera, real_data, 0.0)         # the nominal board's residuals
        d = _board_frame_residuals(obs, res)
        n = np.sum(np.all(np.isfinite(d), 2), 0)
        use = n >= 2
        d, n = d[:, use], n[use]
        m = np.nanmean(d, 0)
        ssb, ssw = np.sum(n[:, None] * m ** 2), np.nansum((d - m) ** 2)
        dof1, dof2 = 2 * len(n), 2 * (int(n.sum()) - len(n))
        F = (ssb / dof1) / (ssw / dof2)
        assert fdist.sf(F, dof1, dof2) < 1e-4, (camera, F)
    obs, res = _real_fit("Fisheye2", real_data)
    ratio, _ = second_differences(obs, res)
    assert 0.7 <= ratio <= 1.4, ratio


@pytest.mark.parametrize("blur", [1.0, 1.5])
def test_real_miniomni_geometry_is_not_the_excess(real_data, blur):
    """Why MiniOmni's σ̂0 is far above 2 is not how the detector treats its geometry (curved
    rows, squares of a few pixels): boards rendered through the subset's own scaramuzza fit at
    its four calibrated poses (noise 2 grey levels, the blur given) are detected with the
    Done-when's honest mean squared Mahalanobis error, [1.6, 2.6] against the simulation's
    truth (measured 1.96 / 1.88), while the real views' residuals of that fit
    are more than 4× what the same detector predicts (σ̂0 measured 8.06 on the nominal board)."""
    from raycal.sim import render
    obs, res = _real_fit("MiniOmni", real_data, 0.0)
    assert res.sigma0 > 4.0, res.sigma0
    tgt = obs.targets[obs.views[0].target]
    m2 = []
    for k, pose in enumerate(res.poses):
        r = render.render_target(res.model, tgt, pose[:3], pose[3:], supersample=4,
                                 blur_sigma=blur, noise_sigma=2.0, seed=k)
        det = detect_image(r.image, tgt, mirrored=None)
        assert det is not None and det.n >= 0.9 * len(r.ids), k
        truth = dict(zip(np.asarray(r.ids).tolist(), np.asarray(r.pixels)))
        e = np.asarray(det.pixels) - np.array([truth[int(i)] for i in det.ids])
        m2.append(mahalanobis2(e, det.cov_px))
    m2 = np.concatenate(m2)
    assert 1.6 <= m2.mean() <= 2.6, m2.mean()


def test_real_axis_aligned_views(real_data):
    """The OpenCV sample views whose board edges lie within 2° of the pixel axes (left01, left04):
    the corner-to-corner part of the weighted calibration's residuals (second differences along
    the board's rows and columns, which cancel any smooth field) is what the detector's
    covariances predict, ratio within [0.7, 1.4] in every view (1 when honest; the band of
    test_real_excess_is_target_error). Measured before the two-pixel lattice term
    (raycal.detect.lattice_phase): 2.6 and 2.0 on left01 / left04, 1.1–1.4 on the others."""
    from raycal.analysis.corner_differences import view_ratios
    obs, res = _real_fit("opencv-left", real_data)
    ratios = view_ratios(obs, res)
    assert all(0.7 <= x <= 1.4 for x in ratios), ratios


# ---------------------------------------------------------------- raycal simulate rendering flags
def test_simulate_rendering_flags(tmp_path):
    """--blur / --image-noise / --supersample reach the renderer: no noise gives flat squares that
    are exactly flat (Laplacian noise estimate at the 8-bit floor), 4 grey levels are measured as
    such (±15 %), and the flags without --images are refused (exit 2)."""
    levels = {}
    for noise in (0.0, 4.0):
        o = tmp_path / f"n{noise}"
        assert main(["simulate", "thesis-pinhole", "--views", "1", "--images", "--blur", "1.5",
                     "--image-noise", str(noise), "--supersample", "1", "-o", str(o)]) == 0
        img = cv2.imread(str(o / "images" / "view000.png"), cv2.IMREAD_GRAYSCALE)
        levels[noise] = noise_sigma(img)
    assert levels[0.0] < 0.3
    assert abs(levels[4.0] - 4.0) < 0.6
    assert main(["simulate", "thesis-pinhole", "--views", "1", "--blur", "1", "-o", str(tmp_path / "x")]) == 2
    assert main(["simulate", "thesis-pinhole", "--views", "1", "--images", "--supersample", "0",
                 "-o", str(tmp_path / "y")]) == 2
