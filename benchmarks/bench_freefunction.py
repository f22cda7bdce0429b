"""Free-function refinement (001 ch. 4, §7): the blob experiment on held-out control points, the
thesis's field-fit tables 7.1–7.4 as field-fit numbers beside held-out ones, Table 7.2 memory,
and real data: X vs X+ff on held-out views.

    PYTHONPATH=src python benchmarks/bench_freefunction.py [--quick] [--no-real] [--no-baseline]

* Blob camera (preset ``thesis-mpc-blobs``: the thesis-mpc Tschebycheff camera plus two
  350 px / 8 px cubic y-blobs, 001 §7.3), 40 board views, pixel noise 0.01 px. 30 % of every
  view's control points are held out; ``tschebycheff`` is calibrated on the rest by plain least
  squares (the thesis's adjustment, no outlier rejection) and refined to ``tschebycheff+ff``
  (degree 16, step 4, as Table 7.4); both are scored on the held-out points with the poses of
  their own calibration. Field-fit numbers (Table 7.4's kind): the tables against the field they
  were fitted to, and the refined model against the true camera over every pixel.
* Table 7.1 kind: FF degrees 4–16 fitted to "Tschebycheff field + Gaussian local field" (the
  MPC camera's distortion field plus the Eq 4.21 pulse field of the blob camera's residuals).
* Table 7.3 kind: FF degrees 16 / 32 fitted to the NRC fisheye's (``thesis-nrc``) AP field.
* Real data: ``babelcalib/ov_plane`` train → test and ``ocamcalib/Fisheye2`` (urban_subpixel,
  3-fold over views): held-out RMS of X and X+ff with poses re-estimated per held-out view.
* ``refine()`` wall time against the previous implementation (``freefunction.py`` of git revision
  ``BASELINE_REV``: dense normal equations, per-view finite-difference pose Jacobians), both run
  on the same input in the same process, with the baseline's results beside the current ones.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks._report import table, write_section  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
BASELINE_REV = "1fa2476"          # last revision with the dense joint-field solver
_BASELINE = {}


def baseline_refine():
    """``refine`` of ``src/raycal/calibrate/freefunction.py`` at ``BASELINE_REV`` (loaded from git
    into a private module beside the current one), or ``None`` when git or the revision is
    unavailable."""
    if "refine" in _BASELINE:
        return _BASELINE["refine"]
    import importlib.util
    import subprocess
    import tempfile
    root = Path(__file__).resolve().parents[1]
    try:
        src = subprocess.run(["git", "show", f"{BASELINE_REV}:src/raycal/calibrate/freefunction.py"],
                             cwd=root, capture_output=True, text=True, check=True).stdout
    except Exception:
        _BASELINE["refine"] = None
        return None
    import raycal.calibrate  # noqa: F401  (the package the baseline's relative imports resolve in)
    import raycal.tables
    sys.modules.setdefault("raycal.calibrate.ff_tables", raycal.tables)   # where its tables were then
    name = "raycal.calibrate._freefunction_baseline"
    path = Path(tempfile.mkdtemp()) / "freefunction_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    _BASELINE["refine"] = mod.refine
    return mod.refine


def _timed(fn, *a, **k):
    t0 = time.perf_counter()
    out = fn(*a, **k)
    return out, time.perf_counter() - t0


def _split(obs, frac, seed):
    from raycal.observations import Observations, View
    rng = np.random.default_rng(seed)
    tr, te = [], []
    for v in obs.views:
        m = rng.random(v.n) < frac
        for sel, out in ((~m, tr), (m, te)):
            out.append(View(v.image, v.target, v.ids[sel], v.pixels[sel],
                            None if v.cov_px is None else v.cov_px[sel], dict(v.extra)))
    mk = lambda vs: Observations(obs.image_size, obs.targets, vs, obs.units, obs.source, dict(obs.extra))
    return mk(tr), mk(te)


def _heldout_points(model, poses, test):
    from raycal.geometry import so3
    E = []
    for i, v in enumerate(test.views):
        if v.n == 0 or not np.all(np.isfinite(poses[i])):
            continue
        X = test.object_points(v)
        E.append(v.pixels - model.project(so3.transform(poses[i, :3], poses[i, 3:], X)))
    E = np.concatenate(E)
    E = E[np.all(np.isfinite(E), 1)]
    return {"rmse_x": float(np.sqrt(np.mean(E[:, 0] ** 2))), "rmse_y": float(np.sqrt(np.mean(E[:, 1] ** 2))),
            "max_x": float(np.max(np.abs(E[:, 0]))), "max_y": float(np.max(np.abs(E[:, 1]))), "n": len(E)}


def _vs_truth(model, truth, spacing=4.0):
    """Reprojection difference of the model against the true camera over every pixel (rays
    of the truth re-projected by the model)."""
    from raycal.tables import check_grid
    w, h = truth.image_size
    q = check_grid(w, h, spacing, offset=1.0)
    L = truth.backproject(q)
    ok = np.all(np.isfinite(L), 1)
    P = np.cross(L[ok, :3], L[ok, 3:]) + 5.0 * L[ok, :3]
    # the camera frame of a calibration is defined up to a small rotation traded against the
    # principal point and distortion terms: align it first (3 rotation parameters)
    from scipy.optimize import least_squares
    from raycal.geometry import so3
    sub = slice(None, None, max(1, len(P) // 4000))
    def res(rv):
        e = model.project(P[sub] @ so3.exp(rv).T) - q[ok][sub]
        return np.nan_to_num(e.ravel(), nan=100.0)
    rv = least_squares(res, np.zeros(3)).x
    e = model.project(P @ so3.exp(rv).T) - q[ok]
    e = e[np.all(np.isfinite(e), 1)]
    return {"rmse_x": float(np.sqrt(np.mean(e[:, 0] ** 2))), "rmse_y": float(np.sqrt(np.mean(e[:, 1] ** 2))),
            "max_x": float(np.max(np.abs(e[:, 0]))), "max_y": float(np.max(np.abs(e[:, 1])))}


def _row(label, d, extra=""):
    return [label, f"{d['rmse_x']:.3f}", f"{d['rmse_y']:.3f}", f"{d['max_x']:.3f}", f"{d['max_y']:.3f}", extra]


def blob_experiment(views, noise, seed, baseline=True):
    from raycal.calibrate import calibrate
    from raycal.tables import check_grid, closed_loop_error, fit_errors
    from raycal.calibrate.freefunction import refine
    from raycal.sim import presets
    sim = presets.simulate("thesis-mpc-blobs", views=views, noise=noise, seed=seed)
    truth = sim.camera
    train, test = _split(sim.observations, 0.3, seed + 1)
    t0 = time.time()
    res = calibrate(train, "tschebycheff", loss="linear", reject=False)
    t_cal = time.time() - t0
    ref16, t_ff = _timed(refine, res, train, n=16, step=4)
    base_refine = baseline_refine() if baseline else None
    ref16_b, t_ff_b = _timed(base_refine, res, train, n=16, step=4) if base_refine else (None, None)
    refa = refine(res, train)
    rows = [_row("tschebycheff (held-out points)", _heldout_points(res.model, res.poses, test),
                 f"calibration RMS {res.rms_px:.3f} px"),
            _row("tschebycheff+ff deg 16, step 4 (held-out points)", _heldout_points(ref16.model, ref16.poses, test),
                 f"RMS {ref16.rms_px:.3f} px, field {ref16.info['free_function']['passes'][-1]['method']}, "
                 f"refine() {t_ff:.1f} s")]
    if ref16_b is not None:
        rows.append(_row(f"same, previous implementation ({BASELINE_REV})",
                         _heldout_points(ref16_b.model, ref16_b.poses, test),
                         f"RMS {ref16_b.rms_px:.3f} px, refine() {t_ff_b:.1f} s"))
    rows.append(_row(f"tschebycheff+ff auto n={refa.model.u2d.n}, step {refa.model.u2d.step} (held-out points)",
                     _heldout_points(refa.model, refa.poses, test), f"{refa.model.u2d.memory()['runtime_bytes']} B"))
    # field-fit numbers: tables vs the field they were fitted to; model vs the truth
    m = ref16.model
    w, h = m.image_size
    pts = check_grid(w, h, 2.0, offset=0.7)
    est_field = None
    vs_truth = [_row("tschebycheff vs true camera (all pixels)", _vs_truth(res.model, truth)),
                _row("tschebycheff+ff deg 16 vs true camera (all pixels)", _vs_truth(m, truth))]
    loop = closed_loop_error(m.u2d, m.d2u, pts)
    # U2D / D2U separately against the exact inverse of the U2D tables
    d = pts + m.u2d(pts)
    inside = (d[:, 0] >= 0) & (d[:, 0] <= w - 1) & (d[:, 1] >= 0) & (d[:, 1] <= h - 1)
    u_exact = m.undistort_pixels(d[inside])
    d2u_err = (d[inside] + m.d2u(d[inside])) - u_exact
    info = {"calibrate_s": t_cal, "refine_s": t_ff, "refine_baseline_s": t_ff_b, "points_train": train.n_points, "points_test": test.n_points,
            "closed_loop": loop, "d2u_max_x": float(np.max(np.abs(d2u_err[:, 0]))),
            "d2u_max_y": float(np.max(np.abs(d2u_err[:, 1]))),
            "memory": m.u2d.memory()}
    return rows, vs_truth, info, sim, res


def blob_readings(views, noise, seed):
    """001 L2151 leaves the blob profile open ("smooth cone-like functions ... based on the third
    power of the radial distance", "effective size around 350 px"): the same experiment as the
    blob camera under three readings, Tschebycheff and Tschebycheff+ff (n = 16, step 4) on
    held-out points, and the blob field's own RMS over the image."""
    from raycal.calibrate import calibrate
    from raycal.calibrate.freefunction import refine
    from raycal.sim import presets
    from raycal.sim.blobs import _blob_terms, thesis_pair, wrap
    base = presets.camera("thesis-mpc")
    w, h = base.image_size
    yy, xx = np.mgrid[0:h:2, 0:w:2]
    grid = np.stack([xx.ravel(), yy.ravel()], 1).astype(float)
    rows = []
    for label, size, profile in (("smooth 1 − 3s² + 2s³, diameter 350 px (adopted)", 350.0, "smooth"),
                                 ("smooth, half maximum at 350 px (diameter 700 px)", 700.0, "smooth"),
                                 ("cone 1 − s³ (kink at the rim), diameter 350 px", 350.0, "cone")):
        blobs = thesis_pair(base.image_size, size, 8.0, profile)
        sim = presets.simulate(wrap(base, blobs), views=views, noise=noise, seed=seed, scene="thesis-mpc-blobs")
        train, test = _split(sim.observations, 0.3, seed + 1)
        res = calibrate(train, "tschebycheff", loss="linear", reject=False)
        ref = refine(res, train, n=16, step=4)
        a, b = _heldout_points(res.model, res.poses, test), _heldout_points(ref.model, ref.poses, test)
        field = float(np.sqrt(np.mean(_blob_terms(grid, blobs)[0][:, 1] ** 2)))
        rows.append([label, f"{field:.3f}", f"{a['rmse_y']:.3f}", f"{a['max_y']:.3f}", f"{b['rmse_y']:.3f}",
                     f"{b['max_y']:.3f}"])
    return rows


def table_7_1(res, obs):
    """FF degrees 4–16 fitted to the MPC camera's Tschebycheff field + the Eq 4.21 pulse field of
    the blob calibration's residuals (field-fit numbers)."""
    from raycal.tables import check_grid, fit_errors, fit_separable, node_grid
    from raycal.calibrate.freefunction import gaussian_pulses
    from raycal.geometry import so3
    from raycal.sim import presets
    mpc = presets.camera("thesis-mpc")
    w, h = mpc.image_size
    U, R = [], []
    for i, v in enumerate(obs.views):
        if not np.all(np.isfinite(res.poses[i])):
            continue
        X = obs.object_points(v)
        u = res.model.project(so3.transform(res.poses[i, :3], res.poses[i, 3:], X))
        U.append(u); R.append(v.pixels - u)
    U, R = np.concatenate(U), np.concatenate(R)
    ok = np.all(np.isfinite(R), 1)
    pulses = gaussian_pulses(U[ok], R[ok])
    K = None

    def tsch_field(q):
        # distortion of the Tschebycheff camera: distorted pixel − ideal pinhole pixel of the same ray
        L = mpc.backproject(q)
        Cy, Sxy, xh, yh = mpc.params[:4]
        d = L[:, :3]
        ideal = np.stack([Sxy * Cy * d[:, 0] / d[:, 2] + xh, Cy * d[:, 1] / d[:, 2] + yh], 1)
        return q - ideal

    def field(q):
        q = np.asarray(q, float).reshape(-1, 2)
        return tsch_field(q) + pulses(q)

    _, _, G = node_grid(w, h, 4)
    F = field(G.reshape(-1, 2)).reshape(G.shape)
    pts = check_grid(w, h, 3.0, offset=1.1)
    ref = field(pts)
    rows = []
    thesis = {4: (0.042, 0.029, 0.204, 0.113), 6: (0.023, 0.022, 0.104, 0.089), 8: (0.017, 0.016, 0.080, 0.068),
              10: (0.011, 0.013, 0.053, 0.052), 12: (0.008, 0.010, 0.037, 0.044), 14: (0.005, 0.007, 0.024, 0.029),
              16: (0.003, 0.005, 0.014, 0.021)}
    for n in (4, 6, 8, 10, 12, 14, 16):
        out = [f"FF degree {n}"]
        for basis in ("svd", "chebyshev"):
            t = fit_separable(F[..., 0], F[..., 1], w, h, 4, n, basis)
            e = fit_errors(t, lambda q: ref if q is pts else field(q), pts)
            out.append(f"{e['rmse_x']:.3f} / {e['rmse_y']:.3f} / {e['max_x']:.3f} / {e['max_y']:.3f}")
        out.append(" / ".join(f"{v:.3f}" for v in thesis[n]))
        rows.append(out)
    amp = np.sqrt(np.mean(np.sum(ref ** 2, 1)))
    return rows, float(amp)


def table_7_3():
    from raycal.tables import check_grid, fit_errors, fit_field
    from raycal.sim import presets
    nrc = presets.camera("thesis-nrc")
    names = list(nrc.names())
    p0 = nrc.params.copy()
    for k in ("A1", "A2", "A3", "B1", "B2"):
        p0[names.index(k)] = 0.0
    uni = nrc.with_params(p0)
    w, h = nrc.image_size

    def field(q):                    # AP distortion: pixel with APs − unified pixel of the same ray
        L = uni.backproject(q)
        return nrc.project(L[:, :3]) - q

    pts = check_grid(w, h, 3.0, offset=1.1)
    ok = np.all(np.isfinite(field(pts)), 1)
    pts = pts[ok]
    rows = []
    thesis = {16: (0.012, 0.016, 0.061, 0.123), 32: (0.001, 0.001, 0.014, 0.022)}
    from raycal.tables import fit_separable, node_grid
    _, _, G = node_grid(w, h, 4)
    F = field(G.reshape(-1, 2)).reshape(G.shape)
    valid = np.all(np.isfinite(F), -1)            # outside the fisheye's image circle: not fitted
    for n in (16, 32):
        t = fit_separable(F[..., 0], F[..., 1], w, h, 4, n, "svd", valid=valid)
        e = fit_errors(t, field, pts)
        rows.append([f"FF degree {n}", f"{e['rmse_x']:.3f} / {e['rmse_y']:.3f} / {e['max_x']:.3f} / {e['max_y']:.3f}",
                     " / ".join(f"{v:.3f}" for v in thesis[n])])
    return rows


def _heldout_views(model, obs):
    from raycal.calibrate.pose import estimate_pose
    E = []
    for v in obs.views:
        try:
            _, inl, r = estimate_pose(model, obs.object_points(v), v.pixels, v.cov_px)
        except Exception:
            continue
        E.append(r[inl & np.all(np.isfinite(r), 1)])
    E = np.concatenate(E)
    return float(np.sqrt(np.mean(np.sum(E ** 2, 1)))), len(E)


def real_data(baseline=True):
    from raycal.calibrate import calibrate
    from raycal.calibrate.freefunction import refine
    from raycal.observations import load
    rows = []
    sets = []
    if (DATA / "babelcalib" / "ov_plane" / "train.obs.json").exists():
        sets.append(("babelcalib/ov_plane", "kannala-brandt", load(DATA / "babelcalib/ov_plane/train.obs.json"),
                     load(DATA / "babelcalib/ov_plane/test.obs.json")))
    f2 = DATA / "ocamcalib" / "Fisheye2" / "urban_subpixel.obs.json"
    if f2.exists():
        o = load(f2)
        V = len(o.views)
        for k in range(3):
            te = [i for i in range(V) if i % 3 == k]
            tr = [i for i in range(V) if i % 3 != k]
            sets.append((f"ocamcalib/Fisheye2 fold {k + 1}/3", "kannala-brandt", o.subset(tr), o.subset(te)))
    base_refine = baseline_refine() if baseline else None
    tot = [0.0, 0.0]
    for name, model, tr, te in sets:
        try:
            r = calibrate(tr, model)
            rf, t_new = _timed(refine, r, tr)
            rb, t_old = _timed(base_refine, r, tr) if base_refine else (None, None)
        except Exception as e:            # report, never hide
            rows.append([name, model, f"failed: {e}", "", "", "", "", ""])
            continue
        a, na = _heldout_views(r.model, te)
        b, nb = _heldout_views(rf.model, te)
        note = f"{rf.info['free_function']['passes'][-1]['method']}"
        timing = f"{t_new:.1f} s"
        if rb is not None:
            bb, _ = _heldout_views(rb.model, te)
            note += f"; previous ({BASELINE_REV}): held-out {bb:.4f}"
            timing += f" vs {t_old:.1f} s ({t_old / t_new:.1f}×)"
            tot[0] += t_new
            tot[1] += t_old
        rows.append([name, model, f"{r.rms_px:.4f}", f"{a:.4f}", f"{rf.rms_px:.4f}", f"{b:.4f}", note, timing])
    return rows, tot


REAL_HDR = ["set", "X", "X train RMS", "X held-out RMS", "X+ff train RMS", "X+ff held-out RMS", "note",
            "refine() wall time (vs previous)"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="12 views instead of 40")
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--real-only", action="store_true", help="only the real-data comparison (own section)")
    ap.add_argument("--no-baseline", action="store_true",
                    help="do not time the previous refine() implementation (git revision BASELINE_REV)")
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    from raycal.tables import eq420_percent, table7_2_bytes
    views = 12 if a.quick else 40
    body = ""
    if a.real_only:
        body = ("Held-out views (poses re-estimated per view from its own points); X+ff refined by "
                "`refine()` (joint field + poses iterated to convergence, scale chosen by point-wise k-fold, "
                "field kept only if whole held-out views improve on the zero field).\n\n")
        rows, tot = real_data(not a.no_baseline)
        body += table(REAL_HDR, rows)
        if tot[1]:
            body += (f"\nrefine() in total {tot[0]:.1f} s vs {tot[1]:.1f} s for the previous implementation "
                     f"({BASELINE_REV}), {tot[1] / tot[0]:.1f}× faster (same inputs, same process).\n")
        write_section("freefunction-real", "Free-function refinement on real data (bench_freefunction --real-only)", body)
        print(body)
        return
    rows, vs_truth, info, sim, res = blob_experiment(views, a.noise, a.seed, not a.no_baseline)
    hdr = ["model", "RMSE x", "RMSE y", "max x", "max y", "note"]
    body += (f"### Blob camera (thesis-mpc-blobs, {views} views, noise {a.noise} px; "
             f"{info['points_train']} training / {info['points_test']} held-out control points)\n\n"
             "Held-out control points (30 % of each view, never used for fitting; poses of each model's own "
             "calibration). Thesis Table 7.4: Tschebycheff RMSE 0.151 / 2.272, max 0.416 / 8.202; FF degree 16 "
             "0.002 / 0.016, max 0.013 / 0.103 (px).\n\n")
    body += table(hdr, rows)
    body += ("\nOver every pixel (rays of the true camera re-projected by the model, after the best "
             "aligning rotation of the camera frame):\n\n")
    body += table(hdr, vs_truth)
    cl = info["closed_loop"]
    body += (f"\nD2U (from the U2D tables, 001 Eq 4.9–4.13) max error vs the exact inverse: x {info['d2u_max_x']:.4f}, "
             f"y {info['d2u_max_y']:.4f} px (thesis 0.014 / 0.102); U2D→D2U closed loop over the whole image: "
             f"RMSE {cl['rmse_x']:.4f} / {cl['rmse_y']:.4f}, max {cl['max_x']:.4f} / {cl['max_y']:.4f} px "
             f"(001 L1391 target 0.01–0.02 px). Tables n = 16, step 4: {info['memory']['lh_bytes']} B of LH "
             f"tables (Table 7.2: 41 KB), {info['memory']['runtime_bytes']} B with LV. Calibration "
             f"{info['calibrate_s']:.0f} s, refinement (n = 16, step 4) {info['refine_s']:.1f} s"
             + (f" vs {info['refine_baseline_s']:.1f} s for the previous implementation ({BASELINE_REV}; dense "
                f"normal equations, per-view finite-difference pose Jacobians) in the same run: "
                f"{info['refine_baseline_s'] / info['refine_s']:.1f}× faster"
                if info["refine_baseline_s"] else "") + ".\n\n")
    body += ("### Readings of the blob description (L2151)\n\nThe thesis gives the blobs' profile only in words. "
             "Same experiment (scene, split, noise) under three readings; y in px on held-out points. "
             "Thesis Table 7.4: Tschebycheff RMSE y 2.272, max 8.202; FF degree 16 RMSE y 0.016, max 0.103. "
             "The cone reading's squared volume is 2.6× the smooth one's and brings the Tschebycheff "
             "residual nearest the thesis, but its kink at the rim is not resolved by a field estimated "
             "from 40 boards of 11 × 8 corners.\n\n")
    body += table(["blob profile", "blob field RMS y (image)", "Tschebycheff RMSE y", "max y",
                   "Tschebycheff+ff 16 RMSE y", "max y"], blob_readings(views, a.noise, a.seed))
    body += "\n"
    r71, amp = table_7_1(res, sim.observations)
    body += (f"### Table 7.1 kind: field fit of FF tables (step 4) to the MPC Tschebycheff field + Eq 4.21 "
             f"pulse field (field RMS {amp:.2f} px)\n\nRMSE x / RMSE y / max x / max y in px, against the input "
             "field over the whole image.\n\n")
    body += table(["degree", "truncated SVD (optimal rank n)", "Chebyshev basis LV (Optimization 1)", "thesis Table 7.1"], r71)
    body += "\n### Table 7.3 kind: field fit to the NRC fisheye's AP field (thesis-nrc, step 4)\n\n"
    body += table(["degree", "raycal RMSE x / y / max x / y", "thesis Table 7.3"], table_7_3())
    mem = [[n, f"{table7_2_bytes(1280, n, 4) / 1000:.2f}", f"{eq420_percent(1280, 960, n, 4):.3f} %", 2 * n]
           for n in (4, 6, 8, 10, 12, 14, 16)]
    body += "\n### Table 7.2: memory (1280×960, step 4) and operations\n\n"
    body += table(["degree", "LH tables KB (thesis 10.2 … 41)", "Eq 4.20 share of a full map", "ops/pixel"], mem)
    if not a.no_real:
        body += ("\n### Real data: X vs X+ff, held-out views (poses re-estimated per view from its own points)\n\n")
        body += table(REAL_HDR, real_data(not a.no_baseline)[0])
    write_section("freefunction", "Free-function refinement (bench_freefunction)", body)
    print(body)


if __name__ == "__main__":
    main()
