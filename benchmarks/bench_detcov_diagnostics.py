"""Why the detector's corner covariance understates the corner-to-corner error on MiniOmni (issue
11): diagnostics that read the images, not a lens model.

Per image of the repository subsets (OpenCV left, Fisheye2, MiniOmni), from the NumPy reference
refinement's final symmetry residuals at the detected corners:

* *misfit share*: the misfit term's share of the covariance (trace, median over corners);
* *shading*: the share of the residual energy that a linear illumination gradient across the
  window explains (multiplicative and additive ramps, fitted with the 8 corner parameters), and
  the corner shift that gradient causes through the estimator, over the predicted σ;
* *corr. misfit ×*: the covariance's variance factor if the misfit were propagated with the
  spatial correlation its residuals show (white + Gaussian raw autocovariance fitted to the
  pooled residual lag products, with the mirror term ``C(δ₁−δ₂) − C(δ₁+δ₂)`` of point-symmetric
  residuals), instead of as white noise;
* *blur×κ d2*: the corner-to-corner size (second differences / √6) of the blur × curvature
  correction, over the predicted σ.

Per camera, from the residuals of the covariance-weighted calibration (defaults, the model of
bench_target_variance): the second-difference ratio ``√(Σ|d2|² / Σ tr Cov(d2))`` along the board
rows and columns (1 when the covariances describe the errors; ``Var(d2) = 6σ²`` for independent
errors) and ``Var(d2)/Var(d1)`` (3 for independent errors, > 3 for neighbours anticorrelated).
``--full``: MiniOmni's 15 views (RAYCAL_DATA): the same ratio and the correlation, between
different views, of the nominal-board residuals high-passed in the image (minus their Gaussian-
weighted mean over the other views, 25 px) at corners that fall within 4 px / 8–16 px of each
other in the image (an error fixed in the image: the mirror's surface).

    RAYCAL_DATA=/path/to/shared/data PYTHONPATH=src python benchmarks/bench_detcov_diagnostics.py [--full]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import nnls
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import table, write_section  # noqa: E402
from bench_target_variance import DATA, MODELS, SUBSET, _obs  # noqa: E402
import raycal.detect.chessboard as cb  # noqa: E402
import raycal.detect.refine as refine  # noqa: E402
from raycal.analysis.corner_differences import second_differences, view_ratios  # noqa: E402
from raycal.calibrate import calibrate  # noqa: E402
from raycal.detect import detect_chessboard  # noqa: E402
from raycal.detect.covariance import corner_covariance, noise_sigma  # noqa: E402


KE = refine.residual_kernel(0.7)
K2 = np.convolve(KE, KE)
R2 = (len(K2) - 1) // 2
VARK = float(np.sum(np.arange(-R2, R2 + 1) ** 2 * K2) / K2.sum())
LAG = 6


def _k(d):
    d = np.abs(np.asarray(d))
    return np.where(d <= R2, K2[np.clip(d + R2, 0, 2 * R2)], 0.0)


def _grid(det, cols, rows):
    g = np.full((rows * cols, 2), np.nan)
    g[det.ids] = det.pixels
    return g.reshape(rows, cols, 2)


def image_row(path, cols, rows):
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    shift = {}
    orig = cb.blur_curvature_shift

    def spy(prep, px, t, kn, rad):
        d, s2 = orig(prep, px, t, kn, rad)
        shift["d"] = d
        return d, s2
    cb.blur_curvature_shift = spy
    try:
        det = detect_chessboard(img, cols, rows, mirrored=None)
    finally:
        cb.blur_curvature_shift = orig
    g = _grid(det, cols, rows)
    gf = np.where(np.isfinite(g), g, np.nanmean(g.reshape(-1, 2), 0))
    x0, y0, x1, y1 = cb.board_window(img.shape, gf)
    f = img[y0:y1, x0:x1].astype(float)
    gl = gf - [x0, y0]
    rad = np.clip(0.5 * cb._local_spacing(gl), 2, 12).ravel()
    ok = np.all(np.isfinite(g.reshape(-1, 2)), 1)
    sn = noise_sigma(img[y0:y1, x0:x1])
    acov = cb.board_noise(f, gl, sn)
    L = {}
    res = refine.refine_symmetric(f, gl.reshape(-1, 2)[ok], rad[ok], sigma_n=sn, native=False,
                                  want_influence=True, final=L)
    r, wt, jac, kx, ky, c, base, ip = (L[k] for k in ("r", "wt", "jac", "kx", "ky", "c", "base", "ip"))
    cov = corner_covariance(res.influence, res.sigma_res, acov, dof=res.dof)
    tr = lambda x: np.trace(x, axis1=1, axis2=2)                       # noqa: E731
    u = res.influence
    q = np.einsum("nixy,njxy->nij", u, u)
    noise = corner_covariance(res.influence, np.zeros(len(u)), acov, dof=res.dof)
    sig = np.sqrt(tr(cov) / 2)
    # shading: multiplicative and additive linear ramps across the window, fitted with the corner
    dx, dy = base[:, 0:1] + kx - c[:, 0:1], base[:, 1:2] + ky - c[:, 1:2]
    s = ip - r / 2
    rr = rad[ok][:, None]
    sm = np.sum(wt * s, 1, keepdims=True) / np.sum(wt, 1, keepdims=True)
    basis = np.stack([2 * dx / rr * s / sm, 2 * dy / rr * s / sm, 2 * dx / rr, 2 * dy / rr], 1)
    frac, sh = [], []
    for i in range(len(r)):
        a = np.concatenate([jac[i], basis[i]], 0)
        x = -np.linalg.lstsq((a * wt[i]) @ a.T, (a * wt[i]) @ r[i], rcond=None)[0]
        sh.append(x[:2])
        frac.append(1 - np.sum(wt[i] * (r[i] + a.T @ x) ** 2) / np.sum(wt[i] * r[i] ** 2))
    sh = np.array(sh)
    # correlated misfit: pooled residual lag products minus the noise's, fitted by white +
    # Gaussian raw autocovariance through the kernel, with the mirror term
    idx = {(int(a), int(b)): i for i, (a, b) in enumerate(zip(kx, ky))}
    off = c - base
    lagp, pairs = {}, {}
    for ddy in range(-LAG, LAG + 1):
        for ddx in range(-LAG, LAG + 1):
            pr = [(i, idx[(int(a + ddx), int(b + ddy))]) for i, (a, b) in enumerate(zip(kx, ky))
                  if (int(a + ddx), int(b + ddy)) in idx]
            i0, i1 = np.array(pr).T
            ww = np.sqrt(wt[:, i0] * wt[:, i1])
            pairs[(ddy, ddx)] = (i0, i1, ww)
            la = (acov.shape[0] - 1) // 2
            nres = 2 * sum(acov[ey + la, ex + la] * _k(ddy - ey) * _k(ddx - ex)
                           for ey in range(-la, la + 1) for ex in range(-la, la + 1))
            lagp[(ddy, ddx)] = np.sum(ww * r[:, i0] * r[:, i1]) / np.sum(ww) - nres
    e = np.array([lagp[k] for k in pairs])
    best = None
    for tau in np.linspace(0.5, 8, 16):
        vg = tau * tau + VARK
        mw, mg = [], []
        for (ddy, ddx), (i0, i1, ww) in pairs.items():
            sx = kx[i0] + kx[i1] - 2 * off[:, 0:1]
            sy = ky[i0] + ky[i1] - 2 * off[:, 1:2]
            ss, wsum = sx * sx + sy * sy, np.sum(ww)
            mw.append(2 * (_k(ddx) * _k(ddy) - np.sum(ww * K2[R2] ** 2 * np.exp(-ss / (2 * VARK))) / wsum))
            mg.append(2 * K2[R2] ** 2 * tau * tau / vg * (np.exp(-(ddx * ddx + ddy * ddy) / (2 * vg))
                                                         - np.sum(ww * np.exp(-ss / (2 * vg))) / wsum))
        coef, rn = nnls(np.stack([mw, mg], 1), e)
        if best is None or rn < best[0]:
            best = (rn, tau, coef)
    _, tau, (aw, ag) = best
    lg = int(np.ceil(3 * tau))
    d_ = np.arange(-lg, lg + 1)
    gauss = np.exp(-(d_[:, None] ** 2 + d_[None] ** 2) / (2 * tau * tau))
    gm = corner_covariance(res.influence, np.zeros(len(u)), gauss, dof=res.dof)
    corr = noise + aw * q + ag * gm
    # blur × curvature correction: its corner-to-corner size
    dd = shift["d"].reshape(rows, cols, 2)
    d2 = np.concatenate([(x[:, :-2] - 2 * x[:, 1:-1] + x[:, 2:]).reshape(-1, 2)
                         for x in (dd, dd.transpose(1, 0, 2))])
    return [path.name, f"{np.median(sig):.4f}", f"{np.median(1 - tr(noise) / tr(cov)):.2f}",
            f"{np.median(frac):.2f}", f"{np.sqrt(np.mean(sh ** 2)) / np.median(sig):.2f}",
            f"{np.median(tr(corr) / tr(cov)):.2f}",
            f"{np.sqrt(np.mean(d2 ** 2) / 6) / np.median(sig):.3f}"]


def cross_view(obs, res, h=25.0):
    """Correlation between views of image-high-passed residuals at nearby image points."""
    P, R, V = [], [], []
    for k, (v, r, inl) in enumerate(zip(obs.views, res.residuals, res.inliers)):
        m = np.asarray(inl, bool)
        P.append(v.pixels[m])
        R.append(r[m])
        V.append(np.full(m.sum(), k))
    P, R, V = map(np.concatenate, (P, R, V))
    tree = cKDTree(P)
    hp = np.zeros_like(R)
    for i in range(len(P)):
        nb = [j for j in tree.query_ball_point(P[i], 3 * h) if V[j] != V[i]]
        w = np.exp(-np.sum((P[nb] - P[i]) ** 2, 1) / (2 * h * h))
        hp[i] = R[i] - (w[:, None] * R[nb]).sum(0) / w.sum()
    out = []
    for lo, hi in ((0, 4), (8, 16)):
        pr = tree.query_pairs(hi, output_type="ndarray")
        dist = np.linalg.norm(P[pr[:, 0]] - P[pr[:, 1]], axis=1)
        sel = (dist >= lo) & (V[pr[:, 0]] != V[pr[:, 1]])
        a, b = hp[pr[sel, 0]], hp[pr[sel, 1]]
        out.append(np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b)))
    return out


SIZES = {"opencv-left": (9, 6), "Fisheye2": (6, 8), "MiniOmni": (7, 11)}


def _tilt(v, cols, rows):
    """Median angle (°) of the board's rows and columns to the nearest pixel axis."""
    g = np.full((rows * cols, 2), np.nan)
    g[v.ids] = v.pixels
    g = g.reshape(rows, cols, 2)
    d = np.concatenate([(g[:, 1:] - g[:, :-1]).reshape(-1, 2), (g[1:] - g[:-1]).reshape(-1, 2)])
    a = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    return float(np.nanmedian(np.abs((a + 45) % 90 - 45)))


def lattice_rows(root, camera, label):
    """Per view: edge tilt, the lattice term (added σ per coordinate), and the second-difference
    ratio of the weighted calibration without / with the term (the detector's covariances
    without it: :func:`raycal.detect.lattice_phase.lattice_phase_variance` patched to zero)."""
    cols, rows = SIZES[camera]
    orig = cb.lattice_phase_variance
    cb.lattice_phase_variance = lambda px, ok, **k: np.zeros(np.shape(px)[:2] + (2,))
    try:
        before = _obs(root, camera)
    finally:
        cb.lattice_phase_variance = orig
    after = _obs(root, camera)
    rb, ra = calibrate(before, MODELS[camera]), calibrate(after, MODELS[camera])
    out = []
    for vb, va, d0, d1 in zip(before.views, after.views, view_ratios(before, rb), view_ratios(after, ra)):
        add = np.sqrt(np.maximum(np.median(np.diagonal(va.cov_px - vb.cov_px, axis1=1, axis2=2), 0), 0))
        out.append([label, camera, Path(va.image or "").name or "?", f"{_tilt(va, cols, rows):.1f}",
                    f"{add[0]:.3f} / {add[1]:.3f}", f"{d0:.2f}", f"{d1:.2f}"])
        print(out[-1], flush=True)
    tot = [label, camera, "all", "–", "–", f"{second_differences(before, rb)[0]:.2f}",
           f"{second_differences(after, ra)[0]:.2f}"]
    print(tot, flush=True)
    return out + [tot], (rb.sigma0, ra.sigma0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--full", action="store_true", help="also MiniOmni's 15 views (RAYCAL_DATA)")
    a = ap.parse_args()
    img_rows, cal_rows = [], []
    for cam, (cols, rows) in SIZES.items():
        paths = (sorted((SUBSET / "opencv_samples").glob("left*.jpg")) if cam == "opencv-left"
                 else sorted((SUBSET / "ocamcalib" / cam).glob("*.jpg")))
        for p in paths:
            img_rows.append([cam] + image_row(p, cols, rows))
            print(img_rows[-1], flush=True)
        obs = _obs(SUBSET, cam)
        res = calibrate(obs, MODELS[cam])
        ratio, v21 = second_differences(obs, res)
        cal_rows.append(["subset", cam, MODELS[cam], str(len(obs.views)), f"{ratio:.2f}", f"{v21:.2f}", "–", "–"])
        print(cal_rows[-1], flush=True)
    lat, s0 = [], []
    for label, root in (("subset", SUBSET),) + ((("full", DATA),) if a.full else ()):
        for cam in ("opencv-left", "Fisheye2"):
            rows_, (b, f) = lattice_rows(root, cam, label)
            lat += rows_
            s0.append(f"{label} {cam} {MODELS[cam]}: {b:.2f} → {f:.2f}")
    if a.full:
        obs = _obs(DATA, "MiniOmni")
        res = calibrate(obs, "scaramuzza")
        flat = calibrate(obs, "scaramuzza", target_sigma=0.0)
        ratio, v21 = second_differences(obs, res)
        c4, c16 = cross_view(obs, flat)
        cal_rows.append(["full", "MiniOmni", "scaramuzza", str(len(obs.views)), f"{ratio:.2f}", f"{v21:.2f}",
                         f"{c4:.3f}", f"{c16:.3f}"])
        print(cal_rows[-1], flush=True)
    text = (table(["camera", "image", "pred σ px", "misfit share", "shading energy",
                   "shading shift / σ", "corr. misfit ×", "blur×κ d2 / σ"], img_rows)
            + "\n\n" + table(["data", "camera", "model", "views", "d2 ratio", "Var d2/d1",
                              "cross-view corr. < 4 px", "8–16 px"], cal_rows)
            + "\n\n**Two-pixel lattice term** (raycal.detect.lattice_phase): per view, the board edges' "
            "angle to the nearest pixel axis, the term's added σ (x / y, median over the corners), and "
            "the second-difference ratio of the weighted calibration without → with it\n\n"
            + table(["data", "camera", "image", "edge tilt °", "lattice σ px x / y", "d2 ratio without",
                     "d2 ratio with"], lat)
            + "\nσ̂0 of the weighted calibration without → with the term: " + "; ".join(s0) + NOTE)
    print(text)
    write_section("detcov_diagnostics", "Detector covariance on real images: what the corner "
                  "images show (bench_detcov_diagnostics, issue 11)", text)


NOTE = """

*misfit share*: the misfit term's share of the covariance; *shading energy*: the share of the
symmetry residuals' energy that a linear illumination gradient explains, *shading shift / σ*:
the shift that gradient causes (RMS per coordinate) over the predicted σ; *corr. misfit ×*: the
variance factor if the misfit were propagated with its residuals' spatial correlation instead of
as white noise; *blur×κ d2 / σ*: the corner-to-corner size of the blur × curvature correction.
*d2 ratio*: second differences of the weighted calibration's residuals along the board's rows
and columns against the covariances' prediction (1: honest; Var(d2) = 6σ² for independent
errors); *Var d2/d1*: 3 for independent errors (< 3: a smooth remainder, no anticorrelated
neighbours); *cross-view corr.*: correlation of image-high-passed nominal-board residuals of
different views at corners within 4 px / 8–16 px of each other in the image (0 for errors of
the detection or of the board; > 0 for an error fixed in the image).

Reading (MiniOmni): the misfit the residuals show is mostly an illumination gradient (shading)
that moves a corner by < 0.7 σ; propagating the misfit with its own spatial correlation would
raise MiniOmni's variance by 1.2–2.4× only, but Fisheye2's — where the covariances are honest
(d2 ratio ≈ 1) — by 2–8×, and leave OpenCV left01 / left04 unchanged: the excess is not a
misfit the corner images show. Nor is it the blur × curvature correction (< 0.03 σ corner to
corner), anticorrelated neighbours (Var d2/d1 < 3), JPEG (bench_target_variance --jpeg) or
small sheared squares as such (rendered catadioptric boards with 12–14 px squares and
correlated noise are in the [1.6, 2.6] band, tests/test_corner_covariance.py::
test_small_square_mahalanobis). What was wrong on MiniOmni's images — their squares leave no
pixel 5 px from an edge, so the noise fell back to white at the Laplacian level — is fixed
(small_square_autocov: the lags sum to 4.7–18 grey levels² where white had 2.2), but the
covariance does not grow: the residual energy the misfit term propagated as white is now
correlated noise, which moves these corners a little less (predicted σ 10–15 % smaller; σ̂0 of
the subset's scaramuzza fit 3.55 → 4.06, bench_target_variance). On the 15 views the residuals that
remain corner to corner correlate between different views at the same image point (an error
fixed in the image: the mirror's surface) and repeat at the same board point
(bench_target_variance: F by point id): errors of the geometry, which no corner image can show,
and which belong in the model or in a variance component of their own, not in the detector's
covariance.

Reading (OpenCV left): the views whose d2 ratio was 2–2.9 (left01, left04, left12) are the
three whose board edges lie within 3° of the pixel axes, and their residuals alternate with
floor(c) mod 2 (±0.03–0.06 px by the parity of the corner's pixel, in x and y; < 0.015 px on
the tilted views): an error locked to the sensor's two-pixel lattice (demosaicing), which a
tilted edge averages over its window and an axis-aligned edge adds up — the corner's own
residuals cannot show it (it is the same on both sides of the junction), so neither the white
nor the correlated misfit propagation sees it. Rendered RGGB boards, demosaiced, within 1° of
the axes reproduce it (mean Mahalanobis² 21.7 / 4.1 at blur 0.5 / 0.8 px, in band when
tilted). The lattice term measures it on each image's grid (the corners against a smooth
function of the board indices plus sin/cos(π c), F test at 1 %) and adds its mean square to
the significant coordinate: left01 / left04 2.86 / 2.27 → 1.04 / 1.11; left12 2.13 → 1.64
(its y coordinate withheld: the smooth model's residuals there correlate between neighbouring
corners, and a structured remainder would pass the F test by chance — the same guard keeps
the term off MiniOmni15's curved rows, where it read 0.4 px). left08's excess is a 0.36 px step of the residuals between board
columns 4 and 5 in that view only (0.01–0.10 in the others): a discontinuity of that image or
of the board in that view, not a lattice error, and left alone.

Rendered checks of the term (bench_detect.py --rendered --views 3, before → after): detection
accuracy unchanged (the term changes covariances only: pinhole / fisheye190 / catadioptric
median 0.0081 / 0.0084 / 0.0151 px at blur 0.8); mean Mahalanobis² 1.737 / 2.086 / 2.015 →
1.737 / 2.086 / 1.913; the issue's blur × noise grid (pinhole and 190° fisheye) unchanged,
1.74–2.19 in every cell. RGGB boards demosaiced, 9×6 at ≈ 36 px squares, noise 1, 4 views
(tests/test_corner_covariance.py::test_bayer_axis_aligned_mahalanobis): within 1° of the axes
21.7 / 4.08 → 1.91 / 2.14 at blur 0.5 / 0.8 px; tilted by 0.2 rad 2.38 / 2.23 → 1.54 / 2.03
(the term fires on the sharper tilted renders too and slightly overstates there).
"""

if __name__ == "__main__":
    main()
