"""Chapter 4 of 000 (the surface model) reproduced: back-projection accuracy (§4.2.1, Figs.
4.2.2–4.2.22), the uncertain-spline Monte Carlo study (Table 4.2.2), back-projected ray
covariances, forward projection round trips (§4.3, L2141-2168), unscented forward projection
vs Monte Carlo (Eq. 4.3.10-4.3.11), and the speed of forward/back projection against
``cv2.projectPoints`` with the 8-coefficient rational model, measured in the same run.

    PYTHONPATH=src python3 benchmarks/bench_surface.py [--quick]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import table, write_section  # noqa: E402

from raycal.geometry import plucker  # noqa: E402
from raycal.geometry.uncertain_lines import caustic_centre, from_reduced, reduced_to_cov  # noqa: E402
from raycal.models.surface import SurfaceModel  # noqa: E402
from raycal.sim.presets import camera  # noqa: E402
from raycal.spline import design_matrix, fit_curve, fit_surface  # noqa: E402

TOL_0001 = 5.7e-4     # 0.001 % (L1779)
TOL_01 = 0.0573       # 0.1 %
TOL_1 = 0.573         # 1 %


TOL_001 = 5.73e-3     # 0.01 %


def square_max(dd, w=1024, h=768):
    """Reading 'max-area': the largest centred square whose side is a multiple of d_d."""
    k = int((min(w, h) - 1) // dd)
    half = k * dd / 2
    return (w / 2 - half, h / 2 - half, w / 2 + half, h / 2 + half)


def square(dd, w=1024, h=768):
    """The thesis's data grid (adopted reading, see section 'Readings of the tolerance claims'):
    data points symmetric about the principal point (w/2, h/2), which lies at the centre of a
    grid cell, ``y = h/2 ± (j + ½) d_d`` inside the image, so an even number of points per axis;
    d_d = 84 gives the thesis's (134, 6)-(890, 762) (L1742)."""
    j = int(np.floor((h / 2) / dd - 0.5))
    half = (j + 0.5) * dd
    return (w / 2 - half, h / 2 - half, w / 2 + half, h / 2 + half)


def grid(region, step):
    x0, y0, x1, y1 = region
    X, Y = np.meshgrid(np.arange(np.ceil(x0), x1 + 1e-9, step), np.arange(np.ceil(y0), y1 + 1e-9, step))
    return np.stack([X.ravel(), Y.ravel()], -1)


def phi_stats(m, t, q, variant="metric"):
    Lt = t.backproject(q)
    if variant == "metric":
        La = m.backproject(q)
    else:
        uv = m.to_uv(q)
        S = m.surface()(uv[:, 0], uv[:, 1])
        La = plucker.enforce_constraint(S) if variant == "forstner" else plucker.euclidean_normalise(S)
        La[~m.valid_pixels(q)] = np.nan
    ok = np.all(np.isfinite(La), -1) & np.all(np.isfinite(Lt), -1)
    a = np.degrees(np.arccos(np.clip(np.sum(La[ok, :3] * Lt[ok, :3], -1), -1, 1)))
    return a, La[ok], Lt[ok]


def d_e(La, Lt, Pc):
    def proj(L):
        F = plucker.foot_point(L)
        return F + np.sum((Pc - F) * L[:, :3], -1)[:, None] * L[:, :3]
    return np.linalg.norm(proj(La) - proj(Lt), axis=-1) * 1e3


def section_accuracy(step):
    rows = []
    cases = [
        ("thesis-pinhole", 84, 4, "mean 0.0032, std 0.0010, max 0.0050 (L1760)", None),
        ("thesis-pinhole", 90, 6, "m+2σ ≤ 5.7e-4 claimed (L1801)", TOL_0001),
        ("thesis-hypercatadioptric", 84, 4, "mean 1.2624, std 0.7015, max 2.7209 (L1809)", None),
        ("thesis-hypercatadioptric", 72, 8, "m+2σ ≤ 0.0573 claimed (L1813)", TOL_01),
        ("thesis-hypercatadioptric", 56, 12, "m+2σ ≤ 5.7e-4 claimed (L1813)", TOL_0001),
        ("thesis-conic", 84, 4, "mean 2.8734, std 6.0171 (L1837)", None),
        ("thesis-conic", 10, 64, "m+2σ ≤ 0.573 claimed (L1839)", TOL_1),
        ("thesis-conic-realistic", 48, 14, "mean 0.2684, std 0.9353 (L1887)", None),
        ("thesis-conic-realistic", 30, 16, "m+2σ ≤ 0.573 claimed (L1941)", TOL_1),
    ]
    Pc_h = None
    for name, dd, n, ref, tol in cases:
        t = camera(name)
        reg = square(dd)
        t0 = time.perf_counter()
        m = SurfaceModel.from_model(t, region=reg, spacing=dd, control=(n, n))
        tb = time.perf_counter() - t0
        a, La, Lt = phi_stats(m, t, grid(reg, step))
        extra = ""
        if name == "thesis-hypercatadioptric":
            if Pc_h is None:
                Lall = t.backproject(grid((0, 0, 1023, 767), 8))
                Pc_h = caustic_centre(Lall[np.all(np.isfinite(Lall), -1)])[0]
            de = d_e(La, Lt, Pc_h)
            extra = f"d_e mean {de.mean():.4f} std {de.std():.4f} max {de.max():.4f} mm"
        m2s = a.mean() + 2 * a.std()
        verdict = "" if tol is None else ("meets" if m2s <= tol else "misses")
        rows.append([name, dd, f"{n}x{n}", f"{a.mean():.4g}", f"{a.std():.4g}", f"{a.max():.4g}",
                     f"{m2s:.3g}", ref, verdict, extra, f"{tb:.1f}"])
    body = ("Surface models built from the presets' exact rays on the cell-centred data grid "
            "(an even number of data points per axis, symmetric about the principal point; d_d = 84 "
            "gives the thesis's (134, 6)-(890, 762), L1742; see 'Readings' below), "
            f"|φ_e| (4.2.4) over every {step:g}-th pixel that is valid in the camera. Hypercatadioptric "
            f"caustic centre (all image rays): {np.round(Pc_h * 1e3, 3).tolist()} mm (thesis "
            "(0, 0, 51.28) mm); thesis d_e at 84/4×4: mean 0.0261, std 0.0141, max 0.0641 mm.\n\n")
    body += table(["camera", "d_d", "control", "mean °", "std °", "max °", "mean+2σ °", "thesis",
                   "tolerance", "d_e", "build s"], rows)
    return body


def _fit_direct(t, reg, dd, nc, norm="euclid", moment_scale=1.0):
    """Surface fitted to the camera's rays on the d_d grid over ``reg`` without the model class
    (for readings the class does not offer): ``norm`` 'euclid' (|d| = 1, the thesis's L1688) or
    'sphere' (|L| = 1 with moments in units of ``moment_scale`` m, e.g. 1e-3 for mm)."""
    xs, ys = SurfaceModel.data_grid(reg, dd)
    X, Y = np.meshgrid(xs, ys)
    L = plucker.euclidean_normalise(plucker.nearest_valid(t.backproject(np.stack([X, Y], -1))))
    L[..., 3:] /= moment_scale
    if norm == "sphere":
        L = L / np.linalg.norm(L, axis=-1, keepdims=True)
    s = fit_surface(L, (nc, nc))
    return s, (xs, ys)


def _phi_direct(t, s, reg, q):
    x0, y0, x1, y1 = reg
    S = s((q[:, 0] - x0) / (x1 - x0), (q[:, 1] - y0) / (y1 - y0))
    La = plucker.nearest_valid(S)
    Lt = t.backproject(q)
    ok = np.all(np.isfinite(La), -1) & np.all(np.isfinite(Lt), -1)
    return np.degrees(np.arccos(np.clip(np.sum(La[ok, :3] * Lt[ok, :3], -1), -1, 1)))


def section_readings(step):
    """Task: why do the 0.001 % / 0.1 % parameter choices of L1801 and L1813 not reproduce?
    Every reading of the construction is applied to the thesis's 4×4 cases (which must still
    match L1760/L1809) and to its three chosen parameter sets."""
    cams = {n: camera(n) for n in ("thesis-pinhole", "thesis-hypercatadioptric")}
    claims = [("thesis-pinhole", 84, 4, None), ("thesis-hypercatadioptric", 84, 4, None),
              ("thesis-pinhole", 90, 6, TOL_0001), ("thesis-hypercatadioptric", 72, 8, TOL_01),
              ("thesis-hypercatadioptric", 56, 12, TOL_0001)]

    def pixels(reg, inset=0.0):
        x0, y0, x1, y1 = reg
        return grid((x0 + inset, y0 + inset, x1 - inset, y1 - inset), step)

    readings = [
        ("max-area square, n+1 control, every pixel (previous)", square_max, 0, "euclid", 1.0, "all"),
        ("max-area, evaluated at the data points only", square_max, 0, "euclid", 1.0, "data"),
        ("max-area, interior pixels only (≥ d_d from the border)", square_max, 0, "euclid", 1.0, "inset"),
        ("max-area, '6×6' read as n = 6 (n+1 = 7 control points)", square_max, 1, "euclid", 1.0, "all"),
        ("max-area, spherically normalised data (moments in m)", square_max, 0, "sphere", 1.0, "all"),
        ("max-area, spherically normalised data (moments in mm)", square_max, 0, "sphere", 1e-3, "all"),
        ("max-area, criterion mean |φ_e| instead of mean + 2σ", square_max, 0, "euclid", 1.0, "mean"),
        ("max-area, criterion max |φ_e|", square_max, 0, "euclid", 1.0, "max"),
        ("cell-centred, criterion max |φ_e|", square, 0, "euclid", 1.0, "max"),
        ("cell-centred grid (principal point at a cell centre), every pixel — adopted", square, 0, "euclid", 1.0, "all"),
    ]
    rows = []
    for label, sq, dn, norm, ms, ev in readings:
        r = [label]
        for name, dd, n, tol in claims:
            t = cams[name]
            reg = sq(dd)
            s, (xs, ys) = _fit_direct(t, reg, dd, n + dn, norm, ms)
            if ev == "data":
                X, Y = np.meshgrid(xs, ys)
                q = np.stack([X.ravel(), Y.ravel()], -1)
            else:
                q = pixels(reg, dd if ev == "inset" else 0.0)
            a = _phi_direct(t, s, reg, q)
            if tol is None:
                r.append(f"{a.mean():.4g} / {a.std():.4g} / {a.max():.4g}")
            else:
                v = {"mean": a.mean(), "max": a.max()}.get(ev, a.mean() + 2 * a.std())
                r.append(f"{v:.3g} ({'meets' if v <= tol else 'misses'})")
        rows.append(r)
    body = ("Each reading of §4.2.1's construction applied to the two 4×4 cases (mean / std / max "
            "|φ_e| °; thesis: pinhole 0.0032 / 0.0010 / 0.0050 (L1760), hypercatadioptric 1.2624 / "
            "0.7015 / 2.7209 (L1809)) and to the three parameter choices (mean + 2σ °, the "
            "criterion of L1779; tolerances 0.001 % = 5.7e-4°, 0.1 % = 0.0573°). Evaluated on every "
            f"{step:g}-th pixel of the region. The caustic-centre convention affects only d_e "
            "(reproduced at 84/4×4 in the accuracy table), and whether the fitted vector is "
            "constraint-corrected before φ_e changes |φ_e| of these two cameras by < 1 % (constraint table), so neither "
            "is a candidate.\n\n")
    body += table(["reading", "pinhole 84/4×4", "hyper 84/4×4", "pinhole 90/6×6 (≤ 5.7e-4)",
                   "hyper 72/8×8 (≤ 0.0573)", "hyper 56/12×12 (≤ 5.7e-4)"], rows)
    # other readings of the hypercatadioptric geometry (000 §4.2.1.2, brief §2.1)
    from raycal.sim.mirrors import hyperbolic
    from raycal.sim.presets import PINHOLE_000
    a = 0.0125
    b20 = float(np.sqrt(0.020 ** 2 - a * a))
    rows_g = []
    for label, b, off in [("√(a²+b²) = 20 mm, camera 10 mm beyond F2 (preset)", b20, 0.010),
                          ("camera 10 mm nearer the mirror than F2", b20, -0.010),
                          ("b = 20 mm (instead of √(a²+b²))", 0.020, 0.010),
                          ("camera at F2 (central)", b20, 0.0)]:
        t = hyperbolic(a, b, PINHOLE_000, (1024, 768), camera_offset=off, origin=[0.0, 0.0, 0.0])
        Lall = t.backproject(grid((0, 0, 1023, 767), 16.0))
        Pc = caustic_centre(Lall[np.all(np.isfinite(Lall), -1)])[0] * 1e3
        r = [label, f"{Pc[2]:.2f}"]
        for dd, n, tol in [(84, 4, None), (72, 8, TOL_01), (56, 12, TOL_0001)]:
            reg = square(dd)
            sf, _ = _fit_direct(t, reg, dd, n)
            av = _phi_direct(t, sf, reg, pixels(reg))
            r.append(f"{av.mean():.4g} / {av.std():.4g} / {av.max():.4g}" if tol is None else
                     f"{av.mean() + 2 * av.std():.3g} ({'meets' if av.mean() + 2 * av.std() <= tol else 'misses'})")
        rows_g.append(r)
    body += ("\n\nOther readings of the hypercatadioptric geometry (cell-centred grid): only the preset "
             "reproduces the caustic centre (thesis z = 51.28 mm, L1811) and the 4×4 numbers "
             "(1.2624 / 0.7015 / 2.7209), and no geometry brings 12×12/56 within 0.001 %.\n\n")
    body += table(["geometry", "caustic centre z mm", "84/4×4 mean / std / max °", "72/8×8 (≤ 0.0573)",
                   "56/12×12 (≤ 5.7e-4)"], rows_g)
    # minimality under the adopted grid: the thesis picks the smallest n+1 (and the largest d_d)
    rows = []
    for name, dd, n, tol, lab in [("thesis-pinhole", 90, 5, TOL_0001, "0.001 %"), ("thesis-pinhole", 90, 6, TOL_0001, "0.001 %"),
                                  ("thesis-pinhole", 96, 6, TOL_0001, "0.001 %"),
                                  ("thesis-hypercatadioptric", 72, 7, TOL_01, "0.1 %"), ("thesis-hypercatadioptric", 72, 8, TOL_01, "0.1 %"),
                                  ("thesis-hypercatadioptric", 80, 8, TOL_01, "0.1 %"),
                                  ("thesis-hypercatadioptric", 56, 11, TOL_001, "0.01 %"), ("thesis-hypercatadioptric", 56, 12, TOL_001, "0.01 %"),
                                  ("thesis-hypercatadioptric", 60, 12, TOL_001, "0.01 %"),
                                  ("thesis-hypercatadioptric", 64, 12, TOL_001, "0.01 %"),
                                  ("thesis-hypercatadioptric", 56, 14, TOL_0001, "0.001 %"),
                                  ("thesis-hypercatadioptric", 28, 12, TOL_0001, "0.001 %")]:
        t = cams[name]
        tolv = {"0.001 %": TOL_0001, "0.1 %": TOL_01, "0.01 %": TOL_001}[lab]
        reg = square(dd)
        s, (xs, _) = _fit_direct(t, reg, dd, n)
        a = _phi_direct(t, s, reg, pixels(reg))
        v = a.mean() + 2 * a.std()
        reg2 = square_max(dd)
        s2, _ = _fit_direct(t, reg2, dd, n)
        v2 = _phi_direct(t, s2, reg2, pixels(reg2)).mean()
        rows.append([name, dd, f"{n}×{n}", len(xs), str(tuple(reg)), lab, f"{v:.3g}", "meets" if v <= tolv else "misses",
                     f"{v2:.3g}", "meets" if v2 <= tolv else "misses"])
    body += ("\n\nNeighbouring choices under the adopted reading (cell-centred grid, mean + 2σ) and "
             "under the only other reading that meets two claims (max-area square, criterion = mean): "
             "the thesis takes the smallest control grid and then the largest d_d that meet the "
             "tolerance, so its choice should meet it while one control point fewer, or a coarser "
             "grid, misses.\n\n")
    body += table(["camera", "d_d", "control", "data points/axis", "region (adopted)", "tolerance",
                   "adopted: mean+2σ °", "", "max-area: mean °", ""], rows)
    return body


def section_limit(step):
    """The approximation limit of a control grid: the least-squares fit to ever denser data over
    the region of d_d = 56 converges to the best surface of that spline space, so no data
    spacing can do better than the d_d -> 0 column."""
    t = camera("thesis-hypercatadioptric")
    reg = square(56)
    q = grid(reg, step)
    rows, best = [], {}
    for n in (12, 14, 16, 20):
        row = [f"{n}x{n}"]
        for dd in (56.0, 28.0, 14.0, 7.0):
            if (reg[2] - reg[0]) / dd + 1 < n:
                row.append("—")
                continue
            m = SurfaceModel.from_model(t, region=reg, spacing=dd, control=(n, n), mask_step=0.0)
            a, _, _ = phi_stats(m, t, q)
            v = a.mean() + 2 * a.std()
            best[n] = v
            row.append(f"{v:.3g}" + (" (meets)" if v <= TOL_0001 else ""))
        rows.append(row)
    body = ("Hypercatadioptric preset, region of d_d = 56 "
            f"{tuple(float(v) for v in reg)}, mean + 2σ of |φ_e| (°) over every {step:g}-th pixel, "
            "for control grids (rows) fitted to data at spacing d_d (columns). L1813 claims 12×12 at "
            f"d_d = 56 meets 0.001 % (5.7e-4°): the 12×12 space cannot (its limit, {best[12]:.3g}°, is "
            f"{best[12] / TOL_0001:.1f}× the tolerance); of these grids only 20×20 meets 0.001 %. 0.01 % (5.73e-3°) is met by 12×12 "
            "at d_d = 56 with the thesis's margin pattern (see the tables above).\n\n")
    body += table(["control", "d_d = 56", "28", "14", "7"], rows)
    return body


def section_sweep(step):
    """Figs. 4.2.8 / 4.2.11: the smallest control grid meeting 0.001 % (mean + 2σ ≤ 5.7e-4°)."""
    rows = []
    for name in ("thesis-pinhole", "thesis-hypercatadioptric"):
        t = camera(name)
        for dd in (28, 56, 90):
            found = None
            for n in range(4, 33, 2):
                reg = square(dd)
                xs, _ = SurfaceModel.data_grid(reg, dd)
                if n > len(xs):
                    break
                m = SurfaceModel.from_model(t, region=reg, spacing=dd, control=(n, n))
                a, _, _ = phi_stats(m, t, grid(reg, step * 2))
                if a.mean() + 2 * a.std() <= TOL_0001:
                    found = (n, a.mean() + 2 * a.std())
                    break
            rows.append([name, dd, "-" if found is None else found[0],
                         "-" if found is None else f"{found[1]:.3g}"])
    body = ("Smallest n + 1 (square grids, even counts) meeting the 0.001 % tolerance on the "
            "cell-centred grid. The thesis reads 6 at d_d = 90 (pinhole, reproduced) and 12 at "
            "d_d = 56 (hypercatadioptric: not reproduced, 12 meets 0.01 % instead; see "
            "'Readings').\n\n")
    return body + table(["camera", "d_d", "min n+1", "mean+2σ °"], rows)


def section_constraint(step):
    rows = []
    for name, dd, n in [("thesis-hypercatadioptric", 56, 12), ("thesis-hypercatadioptric", 84, 4),
                        ("thesis-conic-realistic", 30, 16)]:
        t = camera(name)
        reg = square(dd)
        m = SurfaceModel.from_model(t, region=reg, spacing=dd, control=(n, n))
        q = grid(reg, step * 2)
        r = [name, dd, f"{n}x{n}"]
        for v in ("metric", "forstner", "raw"):
            a, _, _ = phi_stats(m, t, q, v)
            r.append(f"{a.mean():.4g} / {a.mean() + 2 * a.std():.4g}")
        rows.append(r)
    body = ("Constraint enforcement in back projection, |φ_e| mean / mean+2σ (°): the metric "
            "minimum-norm correction used by the model, Förstner's symmetric rotation (2.1.6)-(2.1.7), "
            "and the uncorrected spline direction.\n\n")
    return body + table(["camera", "d_d", "control", "metric", "Förstner", "raw d"], rows)


def cov_error(Cp, Cm):
    return float(np.mean(np.linalg.norm(Cp - Cm, axis=(-1, -2)) / np.linalg.norm(Cm, axis=(-1, -2))))


def maha(mu_p, mu_mc, C_mc):
    d = mu_p - mu_mc
    return float(np.mean(np.sqrt(np.abs(np.einsum("ni,nij,nj->n", d, np.linalg.pinv(C_mc), d)))))


def section_mc(runs):
    rng = np.random.default_rng(1)
    rows = []
    # curve: 7 data points -> 4 control points, 101 curve points (L2019, L2037)
    uq = np.linspace(0, 1, 7)
    Q = np.stack([np.cos(3 * uq), np.sin(2 * uq)], -1)
    sig = 0.01
    c = fit_curve(Q, 4, cov=sig ** 2)
    P_mc = np.einsum("aq,rqd->rad", c.A_I, Q[None] + sig * rng.normal(size=(runs, 7, 2)))
    S = c.control_cov()
    blk = lambda S, D, n: np.stack([S[D * a:D * a + D, D * a:D * a + D] for a in range(n)])
    Smc = np.stack([np.cov(P_mc[:, a].T, bias=True) for a in range(4)])
    rows.append(["curve", "control points", f"{100 * cov_error(blk(S, 2, 4), Smc):.2f} %",
                 f"{maha(c.ctrl, P_mc.mean(0), Smc):.4f}", "2.21 % / 0.0034"])
    u = np.linspace(0, 1, 101)
    Cm = np.einsum("na,rad->rnd", design_matrix(u, c.knots), P_mc)
    D = Cm - Cm.mean(0)
    Sc_mc = np.einsum("rnk,rnl->nkl", D, D) / runs
    rows.append(["curve", "spline points", f"{100 * cov_error(c.point_cov(u), Sc_mc):.2f} %",
                 f"{maha(c(u), Cm.mean(0), Sc_mc):.4f}", "2.57 % / 0.0043"])
    # surface: 7x7 2-D data -> 5x5 control points, 101x101 grid (L2041-2048)
    g = np.linspace(0, 1, 7)
    U, V = np.meshgrid(g, g)
    Q = np.stack([100 * U + 5 * np.sin(3 * V), 80 * V + 3 * U * V], -1)
    s = fit_surface(Q, (5, 5), cov=0.25)
    P_mc = np.einsum("ja,rabd,ib->rjid", s.A_Iv, Q[None] + 0.5 * rng.normal(size=(runs, 7, 7, 2)), s.A_Iu)
    S = s.control_cov()
    Pf = P_mc.reshape(runs, 25, 2)
    Smc = np.einsum("rak,ral->akl", Pf - Pf.mean(0), Pf - Pf.mean(0)) / runs
    rows.append(["surface", "control points", f"{100 * cov_error(blk(S, 2, 25), Smc):.2f} %",
                 f"{maha(s.ctrl.reshape(25, 2), Pf.mean(0), Smc):.4f}", "1.56 % / 0.0114"])
    gg = np.linspace(0, 1, 101)
    UU, VV = np.meshgrid(gg, gg)
    uu, vv = UU.ravel()[::7], VV.ravel()[::7]
    Nu, Nv = design_matrix(uu, s.knots_u), design_matrix(vv, s.knots_v)
    Cm = np.einsum("nj,ni,rjid->rnd", Nv, Nu, P_mc)
    D = Cm - Cm.mean(0)
    Sc_mc = np.einsum("rnk,rnl->nkl", D, D) / runs
    rows.append(["surface", "spline points (every 7th of 101×101)",
                 f"{100 * cov_error(s.point_cov(uu, vv), Sc_mc):.2f} %",
                 f"{maha(s(uu, vv), Cm.mean(0), Sc_mc):.4f}", "1.33 % / 0.0132"])
    # back-projected rays of an uncertain surface model (6x6 data covariances, 9x10 grid, 5x5)
    from raycal.core import _spline
    t = camera("thesis-pinhole")
    reg = (100.0, 50.0, 910.0, 770.0)
    X, Y = np.meshgrid(np.linspace(reg[0], reg[2], 10), np.linspace(reg[1], reg[3], 9))
    L = plucker.transform(t.backproject(np.stack([X, Y], -1)), np.eye(3), np.array([0.003, -0.002, 0.001]))
    Cr = np.diag([1.0, 0.5, 2.0, 1.5]) * 1e-8
    m = SurfaceModel.from_rays(L, t.image_size, reg, (5, 5), cov=reduced_to_cov(L, np.broadcast_to(Cr, (9, 10, 4, 4))))
    q = grid(reg, 90.0)
    Lq, Cq = m.backproject_cov(q)
    sf = m.surface()
    uv = np.ascontiguousarray(m.to_uv(q))
    out = np.empty((runs, len(q), 6))
    chol = np.linalg.cholesky(Cr)
    for r0 in range(0, runs, 1000):
        k = min(1000, runs - r0)
        Ln = from_reduced(np.broadcast_to(L, (k,) + L.shape), rng.normal(size=(k, 9, 10, 4)) @ chol.T)
        ctrl = np.einsum("ja,rabd,ib->rjid", sf.A_Iv, Ln, sf.A_Iu)
        for r in range(k):
            out[r0 + r] = _spline.backproject(np.ascontiguousarray(ctrl[r]), m._knots_u, m._knots_v, 3,
                                              m.config["rho"], uv, False)[0]
    D = out - out.mean(0)
    C_mc = np.einsum("rnk,rnl->nkl", D, D) / runs
    rows.append(["surface model", f"back-projected rays ({len(q)} pixels, 6×6)",
                 f"{100 * cov_error(Cq, C_mc):.2f} %", f"{maha(Lq, out.mean(0), C_mc):.4f}", "(not in thesis)"])
    body = (f"Propagated covariances vs {runs:,} Monte Carlo runs (the data perturbed, the spline "
            "refitted each run). covError = mean over the matrices of ‖Σ_prop − Σ_MC‖_F / ‖Σ_MC‖_F; "
            "mahaDist = mean Mahalanobis distance of the propagated mean from the MC mean. Ray "
            "covariances are propagated through the constraint correction by its Jacobian (rank 4; "
            "pinv for mahaDist).\n\n")
    return body + table(["object", "quantity", "covError", "mahaDist", "thesis (covError / mahaDist)"], rows)


def points_at(m, q, dist=10.0):
    L = m.backproject(q)
    ok = np.all(np.isfinite(L), -1)
    C = m.caustic_centre()
    F, d = plucker.foot_point(L[ok]), L[ok, :3]
    b = np.sum((F - C) * d, -1)
    c = np.sum((F - C) ** 2, -1) - dist ** 2
    return q[ok], F + (-b + np.sqrt(b * b - c))[:, None] * d


def section_forward(quick):
    rows = []
    cases = [("thesis-pinhole", 42, 8, "3.95e-9 px, no failures"),
             ("thesis-hypercatadioptric", 42, 8, "1.09e-9 px, no failures"),
             ("thesis-conic", 4, 12, "3.2 % failures, 3.22e-4 px"),
             ("thesis-conic", 4, 40, "< 1 % failures")]
    for name, dd, n, ref in cases:
        t = camera(name)
        reg = square(dd)
        m = SurfaceModel.from_model(t, region=reg, spacing=dd, control=(n, n))
        m.rebuild_seeds()
        q, P = points_at(m, grid(reg, 5.0 if quick else 2.0))
        t0 = time.perf_counter()
        qa, ns = m.project_all(P)
        dt = time.perf_counter() - t0
        e1 = np.linalg.norm(qa[:, 0] - q, axis=-1)
        ea = np.nanmin(np.where(np.isfinite(qa[..., 0]), np.linalg.norm(qa - q[:, None], axis=-1), np.inf), axis=1)
        f1 = ~(e1 <= 1.0)
        fa = ~(ea <= 1e-3)
        rows.append([name, dd, f"{n}x{n}", len(q), f"{100 * f1.mean():.2f} %", f"{np.mean(e1[~f1]):.3g}",
                     f"{100 * fa.mean():.2f} %", f"{np.max(ea[~fa]):.3g}", f"{100 * np.mean(ns > 1):.2f} %",
                     f"{1e6 * dt / len(q):.2f}", ref])
    body = ("Back-project every pixel of a grid, take the point 10 m from the caustic centre along the "
            "model's ray, forward-project (C++ damped Gauss–Newton from the inverse-grid seeds). "
            "'first': the returned solution, failure = error > 1 px (the thesis's criterion); 'any': "
            "the original pixel is not among the distinct solutions found to 1e-3 px. 'multi': points "
            "with more than one exact solution (folds of the under-resolved conic surface near the tip).\n\n")
    return body + table(["camera", "d_d", "control", "points", "fail (first)", "mean err px (first)",
                         "fail (any, 1e-3 px)", "max err px (any)", "multi", "µs/point", "thesis"], rows)


def section_speed(n_points):
    import cv2

    from raycal.models import registry
    R = registry.get("rational").example_model()
    w, h = R.image_size
    m = SurfaceModel.from_model(R, region=(0.0, 0.0, w - 1.0, h - 1.0), spacing=(w - 1) / 38,
                                control=(25, 30))
    m.rebuild_seeds()
    rng = np.random.default_rng(0)
    q = np.stack([rng.uniform(0, w - 1, n_points), rng.uniform(0, h - 1, n_points)], -1)
    L = R.backproject(q)
    P = plucker.foot_point(L) + rng.uniform(0.3, 30.0, n_points)[:, None] * L[:, :3]
    ok = np.all(np.isfinite(P), -1)
    P, q = np.ascontiguousarray(P[ok]), np.ascontiguousarray(q[ok])
    cvm = R.to_opencv()
    K, D = cvm["K"], cvm["dist"]
    best = {}

    def timeit(key, f):
        t0 = time.perf_counter()
        out = f()
        best[key] = min(best.get(key, np.inf), time.perf_counter() - t0)
        return out

    from raycal.core import _spline
    sizes = sorted({min(10 ** 5, len(P)), len(P)})
    for n in sizes:
        Pn, qn = P[:n], q[:n]
        for _ in range(3):
            qc = timeit(("cv2.projectPoints", n), lambda: cv2.projectPoints(Pn.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)[0])
            timeit(("cv2.undistortPoints", n), lambda: cv2.undistortPoints(qn.reshape(-1, 1, 2), K, D))
            qs = timeit(("surface project", n), lambda: m.project(Pn))
            timeit(("surface backproject", n), lambda: m.backproject(qn))
            timeit(("surface backproject, 1 thread", n), lambda: _spline.backproject_pixels(
                m._ctrl, m._knots_u, m._knots_v, 3, m.config["rho"], qn, m._region_arr, m._mask_u8, 0.0, 1))
    # the thesis's method: multi-start Nelder-Mead on the cost (4.3.8) (32×32 seeds, L2166),
    # here only a 8x8 seed grid and 30 points, so a lower bound of its cost
    from scipy.optimize import minimize
    S = m.surface()

    def cost(uv, X):
        Lr = plucker.nearest_valid(S(np.clip(uv[0], 0, 1), np.clip(uv[1], 0, 1)), m.config["rho"])
        return float(np.sum((np.cross(X, Lr[:3]) - Lr[3:]) ** 2))

    t0 = time.perf_counter()
    nm = 30
    seeds = [(a, b) for a in np.linspace(0.05, 0.95, 8) for b in np.linspace(0.05, 0.95, 8)]
    for X in P[:nm]:
        res = [minimize(cost, s0, args=(X,), method="Nelder-Mead", options={"maxiter": 10}) for s0 in seeds]
        b = min(res, key=lambda r: r.fun)
        minimize(cost, b.x, args=(X,), method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-20})
    t_nm = (time.perf_counter() - t0) / nm
    err = np.linalg.norm(qs - qc.reshape(-1, 2), axis=-1)
    rows = []
    for (k, n), v in best.items():
        rows.append([k, f"{n:,}", f"{v:.3f}", f"{v / best[('cv2.projectPoints', n)]:.2f}"])
    for n in sizes:
        rows.append(["Nelder–Mead multi-start, 8×8 seeds (Python, extrapolated from 30 points)", f"{n:,}",
                     f"{t_nm * n:.0f}", f"{t_nm * n / best[('cv2.projectPoints', n)]:.0f}"])
    body = (f"Points 0.3–30 m along the rational example camera's rays ({w}×{h}), surface model with "
            f"30×25 control points fitted to it; best of 3 runs, "
            f"{__import__('raycal.core._info', fromlist=['x']).default_threads()} threads on a shared machine. "
            "Targets: forward ≤ 20×, back ≤ 5× the time of cv2.projectPoints (which also fills its "
            "2N×18 Jacobian array, so its time per point grows with N); the column is "
            "time / time of cv2.projectPoints, so values below 1 are faster than OpenCV. "
            f"At {sizes[-1]:,} points: forward {best[('surface project', sizes[-1])] / best[('cv2.projectPoints', sizes[-1])]:.2f}×, "
            f"back {best[('surface backproject', sizes[-1])] / best[('cv2.projectPoints', sizes[-1])]:.2f}× "
            f"({best[('surface backproject', sizes[-1])] / best[('cv2.undistortPoints', sizes[-1])]:.2f}× cv2.undistortPoints). "
            "Back projection is one C++ pass per point (pixel → (u, v), domain and mask test, the "
            "spline from a per-span power-basis table, constraint correction; GIL released). "
            "Surface vs cv2 pixels: "
            f"max difference {err.max():.2g} px (the surface's approximation of the rational camera), "
            f"{np.mean(np.isnan(qs)):.2%} unprojected.\n\n")
    return body + table(["operation", "points", "seconds", "× cv2.projectPoints (same points)"], rows)


def section_ut(samples, quick):
    rng = np.random.default_rng(2)
    t = camera("thesis-hypercatadioptric")
    reg = square(42)
    m = SurfaceModel.from_model(t, region=reg, spacing=42, control=(8, 8))
    x0, y0, x1, y1 = reg
    q, P = points_at(m, grid((x0 + 40, y0 + 40, x1 - 40, y1 - 40), 80.0 if quick else 40.0), dist=1.0)
    S = np.diag([4e-6, 9e-6, 1e-6])
    rs, ra = [], []
    for kappa in (0.0, 1.0):
        qm, Cut = m.project_cov(P, S, kappa=kappa)
        r_s, r_a = [], []
        for k in range(0, len(P), 20):
            Pk = P[k:k + 20]
            smp = Pk[:, None, :] + rng.normal(size=(len(Pk), samples, 3)) @ np.linalg.cholesky(S).T
            qs = m.project(smp.reshape(-1, 3)).reshape(len(Pk), samples, 2)
            D = qs - qm[k:k + 20, None, :]
            Cmc = np.einsum("nrk,nrl->nkl", D, D) / samples
            wu, vu = np.linalg.eigh(Cut[k:k + 20])
            wm, vm = np.linalg.eigh(Cmc)
            su, sm = np.sqrt(wu), np.sqrt(wm)
            r_s.append(np.mean(np.minimum(su, sm) / np.maximum(su, sm), -1))
            au = np.degrees(np.arctan2(vu[:, 1, 1], vu[:, 0, 1])) % 180
            am = np.degrees(np.arctan2(vm[:, 1, 1], vm[:, 0, 1])) % 180
            da = np.abs(au - am)
            da = np.minimum(da, 180 - da)
            r_a.append(1 - da / 90)
        rs.append(np.concatenate(r_s))
        ra.append(np.concatenate(r_a))
    rows = [[f"{k:g}", len(r), f"{r.min():.4f}", f"{r.mean():.4f}", f"{r.max():.4f}", f"{a.min():.3f}", f"{a.mean():.4f}"]
            for k, r, a in zip((0.0, 1.0), rs, ra)]
    body = (f"Hypercatadioptric model (d_d = 42, 8×8), points 1 m from the caustic centre on a pixel grid, "
            f"Σ = diag(2, 3, 1)² mm²; unscented transform vs {samples:,}-sample Monte Carlo, both about the "
            "projection of the mean (4.3.9). r_σ (4.3.10) and r_α (4.3.11).\n\n")
    return body + table(["κ", "points", "r_σ min", "r_σ mean", "r_σ max", "r_α min", "r_α mean"], rows)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="coarser grids and fewer samples")
    args = ap.parse_args()
    step = 4.0 if args.quick else 1.0
    runs = 2000 if args.quick else 10000
    parts = []
    t0 = time.time()
    for title, f in [("Back-projection accuracy (§4.2.1)", lambda: section_accuracy(step)),
                     ("Readings of the tolerance claims (L1779-1813)", lambda: section_readings(4.0 if args.quick else 2.0)),
                     ("Approximation limit of the 12×12 claim (L1813)", lambda: section_limit(step * 2)),
                     ("Control grid for 0.001 % (Figs. 4.2.8, 4.2.11)", lambda: section_sweep(step * 2)),
                     ("Constraint enforcement", lambda: section_constraint(step)),
                     ("Uncertain splines and rays vs Monte Carlo (Table 4.2.2)", lambda: section_mc(runs)),
                     ("Forward projection round trip (§4.3)", lambda: section_forward(args.quick)),
                     ("Speed vs OpenCV", lambda: section_speed(10 ** 5 if args.quick else 10 ** 6)),
                     ("Unscented forward projection vs Monte Carlo (§4.3.1)", lambda: section_ut(2000 if args.quick else 10000, args.quick))]:
        t1 = time.time()
        body = f()
        print(f"[{time.time() - t1:.0f} s] {title}", file=sys.stderr)
        print(body, file=sys.stderr)
        parts.append(f"### {title}\n\n{body}")
    write_section("surface", "Surface model (000 chapter 4)", "\n".join(parts) +
                  f"\nTotal {time.time() - t0:.0f} s.\n")


if __name__ == "__main__":
    main()
