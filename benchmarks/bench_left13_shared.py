"""What the field shared by the views of the 13 OpenCV left images is (issue 11, fit11): the
per-view GLS model-error test (:func:`raycal.calibrate.view_variance.model_error_gls`, its own
stochastic model) with candidate error terms added as unknowns of the test, the REML profile of
the shared component over its support, and the detector's error on rendered boards at the
calibrated poses (the camera model true there).

    RAYCAL_DATA=/path/to/shared/data PYTHONPATH=src python benchmarks/bench_left13_shared.py [--section left13_shared]
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import table, write_section  # noqa: E402
from bench_target_variance import DATA, _obs  # noqa: E402
from raycal.analysis.model_error import image_cells, model_error  # noqa: E402
from raycal.calibrate import calibrate  # noqa: E402
from raycal.calibrate import image_variance as iv  # noqa: E402
from raycal.calibrate.view_variance import per_view_component  # noqa: E402
from raycal.detect import detect_images  # noqa: E402
from raycal.geometry import so3  # noqa: E402
from raycal.sim import render  # noqa: E402


def offset_test(lin, C, J, image_size, grid=(8, 6), min_count=5):
    """The GLS offset test of ``model_error_gls`` with the unknowns ``J`` (its columns may be
    dependent: the rank counts), by whitening and orthogonal projections: ``(p, σ̂0, q, f)``."""
    from scipy.linalg import cholesky, qr, solve_triangular
    from scipy.stats import f as fdist
    c = image_cells(lin.q, image_size, grid)
    counts = np.bincount(c, minlength=grid[0] * grid[1])
    used = np.flatnonzero(counts >= min_count)
    lut = np.full(grid[0] * grid[1], -1)
    lut[used] = np.arange(len(used))
    grp = lut[c]
    n = len(lin.y)
    rows = np.flatnonzero(grp >= 0)
    D = np.zeros((n, 2 * len(used)))
    D[2 * rows, 2 * grp[rows]] = 1.0
    D[2 * rows + 1, 2 * grp[rows] + 1] = 1.0
    L = cholesky(C, lower=True)
    Jw, yw, Dw = (solve_triangular(L, a, lower=True) for a in (J, lin.y, D))
    sc = np.linalg.norm(Jw, axis=0)
    sc[sc == 0] = 1.0
    Q, R, _ = qr(Jw / sc, mode="economic", pivoting=True)
    d = np.abs(np.diag(R))
    u = int(np.sum(d > 1e-10 * d[0]))
    Q = Q[:, :u]
    ry = yw - Q @ (Q.T @ yw)
    rD = Dw - Q @ (Q.T @ Dw)
    Qd, Rd, _ = qr(rD, mode="economic", pivoting=True)
    d2 = np.abs(np.diag(Rd))
    q = int(np.sum(d2 > 1e-8 * d2[0]))
    T = float(np.sum((Qd[:, :q].T @ ry) ** 2))
    om = float(ry @ ry)
    f = n - u
    F = (T / q) / ((om - T) / (f - q))
    return float(fdist.sf(F, q, f - q)), math.sqrt(om / f), q, f, u


def candidate_columns(res, lin):
    """Error terms shared by the views, as columns of ∂q (px per unit), at the *predicted*
    pixels (the observed ones hold the residual itself): sensor-tilt-like projective pair,
    skew, an axial entrance-pupil shift δ(θ) = c₂r² (+ c₄r⁴) per mm (non-central lens), and
    a polynomial field of the image of total degree 2, 3, 4."""
    W, H = res.observations.image_size
    qp = lin.q - lin.y.reshape(-1, 2)
    obs = res.observations
    Z = []
    for v, view in enumerate(obs.views):
        L = np.asarray(res.poses[v], float)
        if not (np.all(np.isfinite(L)) and res.inliers[v].any()):
            continue
        Pc = obs.object_points(view) @ so3.exp(L[:3]).T + L[3:]
        ok = np.asarray(res.inliers[v], bool) & np.all(np.isfinite(res.model.project(Pc)), 1)
        Z.append(Pc[ok, 2])
    Z = np.concatenate(Z)
    x, y = qp[:, 0] - W / 2, qp[:, 1] - H / 2
    f = float(res.model.params[0])
    r2 = (x * x + y * y) / f ** 2
    cols = {"shared projective pair (sensor tilt)": [np.c_[x * x, x * y], np.c_[x * y, y * y]],
            "skew": [np.c_[y, 0 * y]],
            "non-central: pupil shift c₂r²": [np.c_[x * r2 / Z, y * r2 / Z] * 1e-3],
            "non-central: pupil shift c₂r² + c₄r⁴": [np.c_[x * r2 / Z, y * r2 / Z] * 1e-3,
                                                    np.c_[x * r2 ** 2 / Z, y * r2 ** 2 / Z] * 1e-3]}
    xs, ys = x / (W / 2), y / (W / 2)
    for deg in (2, 3, 4):
        c = []
        for d in range(deg + 1):
            for i in range(d + 1):
                m = xs ** (d - i) * ys ** i
                c += [np.c_[m, 0 * m], np.c_[0 * m, m]]
        cols[f"shared polynomial field, degree {deg}"] = c
    return {k: np.array([a.ravel() for a in v]).T for k, v in cols.items()}


def terms_rows(res, model):
    lin, C, rep = per_view_component(res)
    size = res.observations.image_size
    p0, s0, _, f0, u0 = offset_test(lin, C, lin.J, size)
    rows = [[model, "none (the shipped test)", "0", f"{p0:.3g}", f"{s0:.3f}", "–"]]
    from scipy.linalg import cholesky, solve_triangular
    Lc = cholesky(C, lower=True)
    for name, G in candidate_columns(res, lin).items():
        p, s, _, f, u = offset_test(lin, C, np.hstack([lin.J, G]), size)
        est = "–"
        if name.startswith("non-central"):
            A = solve_triangular(Lc, np.hstack([lin.J, G]), lower=True)
            b = solve_triangular(Lc, lin.y, lower=True)
            sol = np.linalg.lstsq(A, b, rcond=None)[0]
            sd = np.sqrt(np.diag(np.linalg.pinv(A.T @ A)))
            est = ", ".join(f"{a:.2f} ± {e:.2f} mm" for a, e in zip(sol[-G.shape[1]:], sd[-G.shape[1]:]))
            g = G[:, 0]
            left = g - lin.J @ np.linalg.lstsq(lin.J, g, rcond=None)[0]
            est += f"; a 1 mm c₂ leaves {np.sqrt(np.mean(left ** 2)):.4f} px RMS unabsorbed"
        rows.append([model, name, str(u - u0), f"{p:.3g}", f"{s:.3f}", est])
        print(model, name, p, flush=True)
    return rows, rep


def profile_rows(res, model, cells=((8.0, 4.0), (8.0, 8.0), (8.0, 16.0), (12.0, 4.0), (12.0, 8.0),
                                    (12.0, 16.0))):
    """REML of the shared field at supports of ``fs`` corner spacings beside the per-view one
    at ``fw`` (``cells``: (fw, fs) pairs): its σ and the likelihood-ratio p of its presence
    (χ², 1 dof)."""
    from scipy import sparse
    from scipy.special import chdtrc
    lin = iv.Linearised(res)
    sp = lin.spacing
    V0 = iv._det_matrix(lin)
    VE = sparse.identity(len(lin.y), format="csr")
    VX = iv.board_matrix(lin)
    rows = []
    for fw, fs in cells:
        VW, _ = iv.field_matrix(lin.q, fw * sp, lin.view)
        VS, _ = iv.field_matrix(lin.q, fs * sp)
        th, _, ll, _ = iv.reml(lin.y, lin.J, V0, [VE, VX, VS, VW])
        _, _, ll0, _ = iv.reml(lin.y, lin.J, V0, [VE, VX, VW], theta0=[th[0], th[1], th[3]])
        lr = max(2 * (ll - ll0), 0.0)
        rows.append([model, f"{fw:.0f} ({fw * sp:.0f} px)", f"{fs:.0f} ({fs * sp:.0f} px)",
                     f"{math.sqrt(th[2]):.4f}", f"{math.sqrt(th[3]):.3f}", f"{ll:.1f}",
                     f"{chdtrc(1, lr):.2g}"])
        print(rows[-1], flush=True)
    return rows


def split_half_rows(res, model, degrees=(2, 3), splits=40, draws=20, seed=0):
    """Does the shared field repeat across the views? The part of a shared polynomial field of
    the image that no parameter of the fit absorbs (whitened by the test's covariance ``C``),
    estimated by GLS on one random half of the views and on the other: the correlation of the
    two estimates over ``splits`` splits, against residuals drawn from ``N(0, C)`` (no shared
    field; ``draws`` draws, the mean of 10 splits each)."""
    from scipy.linalg import cholesky, solve_triangular
    lin, C, _ = per_view_component(res)
    W, H = res.observations.image_size
    qp = lin.q - lin.y.reshape(-1, 2)
    Lf = cholesky(C, lower=True)
    Qj, _ = np.linalg.qr(solve_triangular(Lf, lin.J, lower=True))
    rowv = np.repeat(lin.view, 2)
    nv = int(lin.view.max()) + 1
    rng = np.random.default_rng(seed + 1)
    rows = []
    for deg in degrees:
        x, y = (qp[:, 0] - W / 2) / (W / 2), (qp[:, 1] - H / 2) / (W / 2)
        G = np.array([np.c_[m * (1 - c), m * c].ravel() for d in range(deg + 1)
                      for i in range(d + 1) for m in [x ** (d - i) * y ** i] for c in (0, 1)]).T
        Gw = solve_triangular(Lf, G, lower=True)
        Gr = Gw - Qj @ (Qj.T @ Gw)
        U, sv, _ = np.linalg.svd(Gr, full_matrices=False)
        U = U[:, sv > 1e-8 * sv[0]]
        Gp = Lf @ U

        def stat(yy, n, sd):
            r_ = np.random.default_rng(sd)
            out = []
            for _ in range(n):
                perm = r_.permutation(nv)
                f = []
                for hv in (perm[:nv // 2], perm[nv // 2:]):
                    r = np.isin(rowv, hv)
                    J = lin.J[r]
                    J = J[:, np.linalg.norm(J, axis=0) > 0]
                    L = cholesky(C[np.ix_(r, r)], lower=True)
                    Mw = solve_triangular(L, np.hstack([J, Gp[r]]), lower=True)
                    b = np.linalg.lstsq(Mw, solve_triangular(L, yy[r], lower=True), rcond=None)[0]
                    f.append(U @ b[-U.shape[1]:])
                out.append(float(f[0] @ f[1] / np.linalg.norm(f[0]) / np.linalg.norm(f[1])))
            return np.array(out)
        c = stat(lin.y, splits, seed)
        null = np.array([stat(Lf @ rng.standard_normal(len(lin.y)), 10, k).mean() for k in range(draws)])
        rows.append([model, str(deg), str(U.shape[1]), f"{c.mean():+.2f} ± {c.std():.2f}",
                     f"{null.mean():+.2f} ± {null.std():.2f}"])
        print(rows[-1], flush=True)
    return rows


def rendered_rows(res, blur, noise):
    """The 13 views rendered through the calibrated camera at its poses, detected, against the
    exact corners; the rendered corners calibrated (true model) and tested."""
    obs = res.observations
    tg = obs.targets[obs.views[0].target]
    with tempfile.TemporaryDirectory() as tmp:
        truth = {}
        for v, view in enumerate(obs.views):
            r = render.render_target(res.model, tg, res.poses[v][:3], res.poses[v][3:],
                                     supersample=4, blur_sigma=blur, noise_sigma=noise, seed=v)
            p = Path(tmp) / Path(view.image).with_suffix(".png").name
            cv2.imwrite(str(p), r.image)
            truth[p.name] = dict(zip(np.asarray(r.ids).tolist(), np.asarray(r.pixels)))
        o2 = detect_images(sorted(Path(tmp).glob("*.png")), tg, progress_desc="render")
    err, smooth = [], []
    for view in o2.views:
        t = truth[Path(view.image).name]
        e = np.asarray(view.pixels) - np.array([t[int(i)] for i in view.ids])
        X = o2.object_points(view)[:, :2] / float(tg.extra["spacing"])
        A = np.c_[np.ones(len(X)), X, X ** 2, X[:, :1] * X[:, 1:]]
        sm = A @ np.linalg.lstsq(A, e, rcond=None)[0]
        err.append(e)
        smooth.append(float(np.sqrt(np.mean((sm - sm.mean(0)) ** 2))))
    E = np.concatenate(err)
    r2 = calibrate(o2, "pinhole", force=True)
    me = model_error(r2)
    g = model_error(r2, per_view=True)
    pv = g["per_view"]
    return [f"{blur:g}", f"{noise:g}", str(len(o2.views)), f"{np.sqrt(np.mean(E ** 2)):.4f}",
            f"{np.median(smooth):.4f} / {max(smooth):.4f}", f"{r2.sigma0:.2f}",
            f"{me['verdict']} (p = {me['p_value']:.2g})", f"{g['verdict']} (p = {g['p_value']:.2g})",
            f"{pv['shared_sigma_px']:.4f}", f"{pv['per_view_sigma_px']:.4f}"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="pinhole,rational")
    ap.add_argument("--render", default="1.0:1.0,2.0:2.0", help="blur:noise cells of the rendered check")
    ap.add_argument("--section", default="left13_shared")
    ap.add_argument("--profile", default="8:4,8:8,8:16,12:4,12:8,12:16",
                    help="per-view:shared supports (corner spacings) of the REML profile; 'none' to skip")
    ap.add_argument("--split-half", action="store_true", help="also the split-half check of the "
                    "shared field (pinhole; minutes)")
    a = ap.parse_args()
    from threadpoolctl import threadpool_limits
    obs = _obs(DATA, "opencv-left")
    t0 = time.perf_counter()
    trows, prow, rrows, hrows = [], [], [], []
    with threadpool_limits(limits=1, user_api="blas"):
        for m in a.models.split(","):
            res = calibrate(obs, m, force=True)
            rows, rep = terms_rows(res, m)
            trows += rows
            if m == "pinhole":
                if a.profile != "none":
                    prow = profile_rows(res, m, [tuple(float(x) for x in c.split(":"))
                                                 for c in a.profile.split(",")])
                base = res
                if a.split_half:
                    hrows = split_half_rows(res, m)
        for cell in filter(None, a.render.split(",")):
            b, n = (float(x) for x in cell.split(":"))
            rrows.append(rendered_rows(base, b, n))
            print(rrows[-1], flush=True)
    text = ("**Error terms shared by the views, as unknowns of the per-view GLS test** (13 views, "
            "the test's own stochastic model: detector covariances, board σ, per-view field)\n\n"
            + table(["model", "added term", "added unknowns (rank)", "GLS p", "GLS σ̂0", "estimate"], trows)
            + ("\n\n**REML profile of the shared field** (pinhole, 13 views)\n\n"
               + table(["model", "per-view ℓ spacings", "shared ℓ spacings", "shared σ px",
                        "per-view σ px", "REML log-lik.", "LR p (shared)"], prow) if prow else "")
            + "\n\n**Detector error on rendered boards at the calibrated poses** (pinhole camera and "
              "poses of the 13-view fit, supersample 4, exact corners as truth)\n\n"
            + table(["blur px", "noise grey", "views", "error RMS px", "per-view smooth (quadratic) px "
                     "median / max", "σ̂0", "model-error test", "GLS test", "shared σ px",
                     "per-view σ px"], rrows)
            + ("\n\n**Split halves of the views** (pinhole): the shared field's unabsorbed part "
               "estimated on each half, their correlation\n\n"
               + table(["model", "degree", "unabsorbed columns", "correlation (40 splits)",
                        "null: N(0, C) residuals"], hrows) if hrows else "")
            + f"\n\nTotal {time.perf_counter() - t0:.0f} s.\n" + NOTE)
    print(text)
    write_section(a.section, "The field shared by the OpenCV left views (bench_left13_shared, issue 11)", text)


NOTE = """
*GLS test*: the offset test of `model_error(res, per_view=True)` with its stochastic model
(`per_view_component`: detector covariances, board σ, the per-view field where kept), the
term's columns added to the unknowns (intrinsics and poses), counted by their rank beyond them;
the "none" row reproduces the shipped test. *non-central*: an axial entrance-pupil shift
δ(θ) = c₂r² (+ c₄r⁴), r the normalised radius, ∂q = (q − c) r² / Z per mm (Z the corner's
depth). *polynomial field*: both pixel coordinates × every monomial of the centred image
coordinates up to the degree — a generic smooth lens field shared by the views. *REML
profile*: the decomposition of `calibrate/view_variance.py` with the shared and per-view
supports chosen by hand. *Rendered*: `raycal.sim.render.render_target` through the 13-view
pinhole fit at its poses, `detect_images`, the detected corners against the exact ones; the
per-view smooth part is a quadratic in the board's indices fitted to each view's errors
(its RMS minus the mean offset).
"""


if __name__ == "__main__":
    main()
