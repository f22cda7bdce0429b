"""Detection accuracy: raycal's point-symmetry refinement against OpenCV's own ``cornerSubPix``
and ``findChessboardCornersSB`` output on the same rendered images (pinhole, 190° fisheye,
catadioptric; sensor noise σ = 2 grey levels; optics blur 0 and 0.8 px), the honesty of raycal's
covariances, circular markers, and the real-image checks (OpenCV samples, OCamCalib vs the
published urban_subpixel corners).

    PYTHONPATH=src python benchmarks/bench_detect.py [--views N]
    PYTHONPATH=src python benchmarks/bench_detect.py --speed        # issue 17: time vs OpenCV, stages
    PYTHONPATH=src python benchmarks/bench_detect.py --rendered     # the rendered tables only
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import table, write_section  # noqa: E402
from raycal import targets  # noqa: E402
from raycal.detect import detect_chessboard  # noqa: E402
from raycal.detect.circles import correct_centres, detect_circle_grid  # noqa: E402
from raycal.detect.covariance import mahalanobis2  # noqa: E402
from raycal.sim import presets  # noqa: E402
from test_detect_chessboard import facing_pose, fisheye190, render_view  # noqa: E402

# the full real sets (outside the repository); RAYCAL_DATA overrides, e.g. from a worktree
DATA = Path(os.environ.get("RAYCAL_DATA", ROOT.parent / "shared" / "data"))


def nn_err(px, truth):
    d = np.linalg.norm(px[:, None] - truth[None], axis=-1)
    return d.min(1)


REPS = 3   # timing: best of REPS interleaved runs per image (the machine is shared)


def _sb(img, cols, rows):
    ok, c = cv2.findChessboardCornersSB(img, (cols, rows), cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
    return c.reshape(-1, 2) if ok else None


def _classic(img, cols, rows):
    ok, c = cv2.findChessboardCorners(img, (cols, rows), cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if ok:
        c = cv2.cornerSubPix(img, c, (5, 5), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4))
    return c.reshape(-1, 2) if ok else None


def timed_methods(img, cols, rows, mirrored):
    """``{method: (result, best time)}`` for raycal and the OpenCV references, runs interleaved."""
    fns = {"raycal": lambda: detect_chessboard(img, cols, rows, mirrored=mirrored),
           "OpenCV SB (ACCURACY)": lambda: _sb(img, cols, rows),
           "OpenCV classic + cornerSubPix 11×11": lambda: _classic(img, cols, rows)}
    out = {k: (None, np.inf) for k in fns}
    for _ in range(REPS):
        for k, f in fns.items():
            t = time.perf_counter()
            r = f()
            out[k] = (r, min(out[k][1], time.perf_counter() - t))
    return out


def cases(n):
    rng = np.random.default_rng(2026)
    tgt = targets.chessboard(9, 6, 0.03)
    tc = targets.chessboard(9, 6, 0.04)
    pin, fe, cat = presets.camera("thesis-pinhole"), fisheye190(), presets.camera("thesis-conic-catadioptric")
    out = []
    for k in range(n):
        px = (rng.uniform(350, 670), rng.uniform(250, 510))
        out.append(("pinhole", False, pin, tgt, facing_pose(pin, px, 0.6, tgt, rng.normal(0, 0.4, 2), rng.uniform(-1, 1))))
        px = (rng.uniform(200, 820), rng.uniform(180, 580))
        out.append(("fisheye190", False, fe, tgt, facing_pose(fe, px, 0.35, tgt, rng.normal(0, 0.3, 2), rng.uniform(-1, 1))))
        ang = rng.uniform(0, 2 * np.pi)
        px = (512 + 190 * np.cos(ang), 384 + 190 * np.sin(ang))
        out.append(("catadioptric", True, cat, tc, facing_pose(cat, px, 0.9, tc, rng.normal(0, 0.2, 2), rng.uniform(-0.5, 0.5))))
    return out


def chessboard_study(n, blur):
    acc = {}
    for k, (name, mir, cam, tgt, (rv, tv)) in enumerate(cases(n)):
        res = render_view(cam, tgt, rv, tv, blur_sigma=blur, noise_sigma=2.0, seed=100 + k)
        if len(res.ids) != 54:
            continue
        tm = timed_methods(res.image, 9, 6, mir)
        row = acc.setdefault(name, {})
        det, tr = tm.pop("raycal")
        if det is not None:
            truth = dict(zip(res.ids.tolist(), res.pixels))
            e = np.array([det.pixels[i] - truth[int(d)] for i, d in enumerate(det.ids)])
            row.setdefault("raycal", []).append((np.linalg.norm(e, axis=1), tr, mahalanobis2(e, det.cov_px)))
        for meth, (px, dt) in tm.items():
            if px is not None:
                row.setdefault(meth, []).append((nn_err(px, res.pixels), dt, None))
    rows = []
    for name, d in acc.items():
        ref_t = np.mean([x[1] for x in d.get("OpenCV SB (ACCURACY)", [])]) if d.get("OpenCV SB (ACCURACY)") else np.nan
        for meth, lst in d.items():
            e = np.concatenate([x[0] for x in lst])
            m2 = np.concatenate([x[2] for x in lst]) if lst[0][2] is not None else None
            rows.append([name, meth, f"{len(lst)}/{n}", float(np.median(e)), float(np.percentile(e, 99)),
                         float(m2.mean()) if m2 is not None else "—",
                         float(np.mean([x[1] for x in lst]) / ref_t)])
    return rows


def circle_study():
    rows = []
    tgt = targets.circle_grid(6, 5, 0.03, 0.009)
    cam = presets.camera("thesis-pinhole")
    res = render_view(cam, tgt, np.zeros(3), np.array([-0.065, -0.04, 0.6]), margin=60, blur_sigma=0.8,
                      noise_sigma=2.0, seed=3)
    for meth in ("correlation", "ellipse", "combined"):
        det = detect_circle_grid(res.image, tgt, method=meth)
        truth = dict(zip(res.ids.tolist(), res.pixels))
        e = np.array([np.linalg.norm(det.pixels[i] - truth[int(d)]) for i, d in enumerate(det.ids)])
        rows.append(["pinhole fronto-parallel", meth, "—", float(np.median(e)), float(e.max())])
    fe = fisheye190()
    rv, tv = facing_pose(fe, (250, 250), 0.3, tgt, (0.7, 0.3), 0.4)
    res, win = render_view(fe, tgt, rv, tv, margin=60, return_window=True, blur_sigma=0.8, noise_sigma=2.0, seed=4)
    truth = dict(zip(res.ids.tolist(), res.pixels))
    det = detect_circle_grid(res.image, tgt)
    for lab, d in (("none", det), ("true pose", correct_centres(det, win, tgt, rv, tv)),
                   ("pose 0.01 rad / 1 % off", correct_centres(det, win, tgt, rv + 0.01, tv * 1.01))):
        e = np.array([np.linalg.norm(d.pixels[i] - truth[int(k)]) for i, k in enumerate(d.ids)])
        rows.append(["190° fisheye, ~45° oblique", "combined", lab, float(np.median(e)), float(e.max())])
    return rows


def _sigma0(paths, tgt, model, mirrored):
    """σ̂0 of a calibration weighted by the detector's covariances (1 when they are honest)."""
    from raycal.calibrate import calibrate
    from raycal.detect import detect_images
    res = calibrate(detect_images(paths, tgt, mirrored=mirrored, progress_desc="σ̂0"), model)
    return f"{res.sigma0:.2f} ({model}, RMS {res.rms_px:.3f} px)"


SIGMA0_MODELS = {"Fisheye2": "kannala-brandt", "MiniOmni": "scaramuzza"}


def real_study():
    rows = []
    files = sorted((DATA / "opencv_samples").glob("left*.jpg"))
    complete = sum(1 for f in files if (lambda d: d is not None and d.n == 54)(
        detect_chessboard(cv2.imread(str(f), 0), 9, 6)))
    rows.append(["OpenCV samples left (9×6)", f"{complete}/{len(files)} complete", "—",
                 _sigma0(files, targets.chessboard(9, 6, 0.025), "pinhole", False)])
    for sub in ("Fisheye2", "KaidanOmni", "MiniOmni", "Ladybug"):
        d = json.loads((DATA / "ocamcalib" / sub / "urban_subpixel.obs.json").read_text())
        pts = np.array(next(iter(d["targets"].values()))["points"])
        nx, ny = len(np.unique(pts[:, 0])), len(np.unique(pts[:, 1]))
        found, meds = 0, []
        for v in d["views"]:
            det = detect_chessboard(cv2.imread(str(DATA / "ocamcalib" / sub / v["image"]), 0), nx, ny, mirrored=None)
            if det is not None:
                found += 1
                meds.append(np.median(nn_err(det.pixels, np.array(v["pixels"]))))
        s0 = "—"
        if sub in SIGMA0_MODELS:
            s0 = _sigma0([DATA / "ocamcalib" / sub / v["image"] for v in d["views"]],
                         targets.chessboard(nx, ny, float(next(iter(d["targets"].values()))["spacing"])),
                         SIGMA0_MODELS[sub], None)
        rows.append([f"OCamCalib {sub} ({nx}×{ny})", f"{found}/{len(d['views'])} boards",
                     f"{np.median(meds):.3f}" if meds else "—", s0])
    return rows


def covariance_grid(n):
    """Mean squared Mahalanobis error of raycal's corners (ideal 2) over blur × noise, pinhole and
    190° fisheye boards of :func:`cases` (supersample 4)."""
    rows = []
    for blur in (0.5, 1.0, 1.5):
        row = [f"{blur}"]
        for noise in (0.5, 2.0, 4.0):
            m2 = []
            for k, (name, mir, cam, tgt, (rv, tv)) in enumerate(cases(n)):
                if name == "catadioptric":
                    continue
                res = render_view(cam, tgt, rv, tv, blur_sigma=blur, noise_sigma=noise, seed=200 + k)
                det = detect_chessboard(res.image, 9, 6, mirrored=mir)
                if det is None:
                    continue
                truth = dict(zip(res.ids.tolist(), res.pixels))
                e = np.array([det.pixels[i] - truth[int(d)] for i, d in enumerate(det.ids)])
                m2.append(mahalanobis2(e, det.cov_px))
            row.append(float(np.concatenate(m2).mean()) if m2 else "—")
        rows.append(row)
    return rows


def _classic_11(img, cols, rows):
    """The issue's reference: classic detector + cornerSubPix 11×11 (30 iterations, 0.01 px)."""
    ok, c = cv2.findChessboardCorners(img, (cols, rows), cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if ok:
        c = cv2.cornerSubPix(img, c, (11, 11), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01))
    return c.reshape(-1, 2) if ok else None


def _large(img, size=(6016, 4016), zoom=6.0):
    """A 6016×4016 image (the mrcal tour's size) holding ``img`` zoomed ``zoom``× (cubic) at its
    centre on a mid-grey background, with 2 grey levels of noise."""
    big = cv2.resize(img, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_CUBIC)
    out = np.full((size[1], size[0]), 128.0)
    y0, x0 = (size[1] - big.shape[0]) // 2, (size[0] - big.shape[1]) // 2
    out[y0:y0 + big.shape[0], x0:x0 + big.shape[1]] = big
    out += np.random.default_rng(5).normal(0, 2.0, out.shape)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def speed_rows(reps=REPS):
    """Detection time on the OpenCV sample left*.jpg (9×6, 640×480): raycal, SB and classic +
    cornerSubPix interleaved, best of ``reps`` per image, mean over the images, one thread; then one
    6016×4016 image holding left01 zoomed 6× (raycal and SB once each: SB takes minutes there)."""
    from threadpoolctl import threadpool_limits
    files = sorted((DATA / "opencv_samples").glob("left*.jpg"))
    imgs = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    fns = {"raycal": lambda im: detect_chessboard(im, 9, 6),
           "SB": lambda im: _sb(im, 9, 6),
           "classic": lambda im: _classic_11(im, 9, 6)}
    nthreads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(1):
            tot = dict.fromkeys(fns, 0.0)
            cpu = dict.fromkeys(fns, 0.0)      # process time: what a loaded machine does not inflate
            found = 0
            for im in imgs:
                best = dict.fromkeys(fns, np.inf)
                bcpu = dict.fromkeys(fns, np.inf)
                for _ in range(reps):
                    for k, f in fns.items():
                        t, c = time.perf_counter(), time.process_time()
                        r = f(im)
                        best[k] = min(best[k], time.perf_counter() - t)
                        bcpu[k] = min(bcpu[k], time.process_time() - c)
                        if k == "raycal" and _ == 0:
                            found += r is not None and r.n == 54
                for k in fns:
                    tot[k] += best[k] / len(imgs)
                    cpu[k] += bcpu[k] / len(imgs)
            rows = [[f"OpenCV left 640×480 ({found}/{len(imgs)} complete), wall", f"{tot['raycal'] * 1e3:.1f}",
                     f"{tot['SB'] * 1e3:.1f}", f"{tot['classic'] * 1e3:.1f}",
                     f"{tot['raycal'] / tot['SB']:.2f}", f"{tot['raycal'] / tot['classic']:.2f}"],
                    ["same, CPU (process time)", f"{cpu['raycal'] * 1e3:.1f}",
                     f"{cpu['SB'] * 1e3:.1f}", f"{cpu['classic'] * 1e3:.1f}",
                     f"{cpu['raycal'] / cpu['SB']:.2f}", f"{cpu['raycal'] / cpu['classic']:.2f}"]]
            # cost vs size: the same board zoomed 6× in a 6016×4016 image (board area ×36, image
            # area ×79) against left01 itself (OpenCV's detectors on the full 24 Mpx take minutes
            # under load and are not run)
            big = _large(imgs[0])
            tb, t1 = np.inf, np.inf
            for _ in range(2):
                t = time.perf_counter()
                det = detect_chessboard(big, 9, 6)
                tb = min(tb, time.perf_counter() - t)
                t = time.perf_counter()
                detect_chessboard(imgs[0], 9, 6)
                t1 = min(t1, time.perf_counter() - t)
            rows.append([f"6016×4016, left01 zoomed 6× ({det.n if det is not None else 0}/54 corners, "
                         f"method {det.extra['method'] if det is not None else '—'})",
                         f"{tb * 1e3:.1f}", "—", "—", "—",
                         f"{tb / t1:.1f}× raycal on left01"])
    finally:
        cv2.setNumThreads(nthreads)
    return rows


def stage_profile(passes=2):
    """Where a detection's CPU time goes (process time, exclusive per stage) over the OpenCV left
    images: the detector's steps wrapped by timers for ``passes`` passes."""
    import functools
    import raycal.detect.chessboard as cb
    files = sorted((DATA / "opencv_samples").glob("left*.jpg"))
    imgs = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    T, stack, undo = {}, [], []

    def wrap(name, label):
        f = getattr(cb, name)

        @functools.wraps(f)
        def g(*a, **k):
            t = time.process_time()
            stack.append(0.0)
            try:
                return f(*a, **k)
            finally:
                dt = time.process_time() - t
                T[label] = T.get(label, 0.0) + dt - stack.pop()
                if stack:
                    stack[-1] += dt
        undo.append((name, f))
        setattr(cb, name, g)

    for name, label in (("refine_symmetric", "refinement, its covariance and the grid-extends probes (compiled)"),
                        ("board_noise", "noise autocovariance on the squares (compiled flat-region pass)"),
                        ("corner_covariance", "corner covariances (misfit pooling; lag sums in the refinement)"),
                        ("noise_sigma", "noise σ (board window)"), ("prepare", "smoothing (board window)"),
                        ("xjunction_ok", "X-junction checks"),
                        ("blur_shift_grid", "blur × curvature correction"),
                        ("canonical_order", "orientation"), ("_predict_from_neighbours", "second-chance prediction")):
        wrap(name, label)
    gen = cb._candidates

    def cand(*a, **k):
        it = gen(*a, **k)
        while True:
            t = time.process_time()
            try:
                v = next(it)
            except StopIteration:
                v = None
            T["OpenCV search (classic first)"] = T.get("OpenCV search (classic first)", 0.0) + time.process_time() - t
            if v is None:
                return
            yield v
    cb._candidates = cand
    from threadpoolctl import threadpool_limits
    nthreads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(1):
            t0 = time.process_time()
            for _ in range(passes):
                for im in imgs:
                    cb.detect_chessboard(im, 9, 6)
            total = time.process_time() - t0
    finally:
        cv2.setNumThreads(nthreads)
        cb._candidates = gen
        for name, f in undo:
            setattr(cb, name, f)
    n = passes * len(imgs)
    T["other (Python glue)"] = total - sum(T.values())
    return [[k, f"{v / n * 1e3:.1f}", f"{100 * v / total:.0f} %"] for k, v in sorted(T.items(), key=lambda kv: -kv[1])]


def covariance_split(passes=2):
    """CPU ms per image of the board refinement calls that produce covariances, and of the same
    calls repeated without the covariance (iteration and checks only), over the OpenCV left images:
    the difference is what the covariance costs."""
    import raycal.detect.chessboard as cb
    files = sorted((DATA / "opencv_samples").glob("left*.jpg"))
    imgs = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    orig, acc = cb.refine_symmetric, {"with": 0.0, "without": 0.0}

    def rs(prep, pix, rad, **kw):
        t = time.process_time()
        out = orig(prep, pix, rad, **kw)
        if kw.get("want_cov", True):
            acc["with"] += time.process_time() - t
            t = time.process_time()
            orig(prep, pix, rad, **{**kw, "want_cov": False, "want_influence": False, "acov": None})
            acc["without"] += time.process_time() - t
        return out
    from threadpoolctl import threadpool_limits
    cb.refine_symmetric = rs
    nthreads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(1):
            for _ in range(passes):
                for im in imgs:
                    cb.detect_chessboard(im, 9, 6)
    finally:
        cv2.setNumThreads(nthreads)
        cb.refine_symmetric = orig
    n = passes * len(imgs)
    w, wo = acc["with"] / n * 1e3, acc["without"] / n * 1e3
    return [["board refinement with covariance", f"{w:.1f}"], ["the same without covariance", f"{wo:.1f}"],
            ["the covariance (patch map, propagation, noise sums)", f"{w - wo:.1f}"]]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=4, help="views per camera")
    ap.add_argument("--speed", action="store_true", help="only the speed rows (printed, not written)")
    ap.add_argument("--rendered", action="store_true",
                    help="only the rendered accuracy tables and the covariance grid (printed, not written)")
    a = ap.parse_args()
    if a.speed:
        print(table(["images", "raycal ms", "SB ms", "classic + cornerSubPix ms", "raycal / SB",
                     "raycal / classic"], speed_rows()), flush=True)
        print(table(["stage", "CPU ms per image", "share"], stage_profile()), flush=True)
        print(table(["refinement calls", "CPU ms per image"], covariance_split()))
        return
    if a.rendered:
        hdr = ["camera", "method", "found", "median px", "p99 px", "mean Mahalanobis²", "time / SB"]
        for blur in (0.8, 0.0):
            print(f"\n**Optics blur σ = {blur} px**\n")
            print(table(hdr, chessboard_study(a.views, blur)), flush=True)
        print(table(["blur σ px", "noise 0.5", "noise 2", "noise 4"], covariance_grid(a.views)))
        return
    body = ["Rendered 9×6 chessboards (H3's renderer, supersample 4, σ = 2 grey levels), errors against "
            "the exact projections of the corners; OpenCV errors are to the nearest true corner. "
            "Mahalanobis: mean of eᵀC⁻¹e with raycal's per-corner covariance (ideal 2). "
            f"Time: best of {REPS} interleaved runs per image, mean over the found images, as a ratio "
            "to OpenCV SB's mean on the same images.\n"]
    hdr = ["camera", "method", "found", "median px", "p99 px", "mean Mahalanobis²", "time / SB"]
    for blur in (0.8, 0.0):
        body.append(f"\n**Optics blur σ = {blur} px**\n")
        body.append(table(hdr, chessboard_study(a.views, blur)))
    body.append("\nWith blur 0 the box-sampled image is aliased (edge sharper than the pixel grid); raycal's "
                "error stays small; its covariance adds the misfit the refinement's residuals show, "
                "but part of the aliasing error is a shift that no residual shows (Mahalanobis above 2 "
                "on the catadioptric boards, whose squares are smallest). Real optics always blur; the "
                "issue-11 grid below starts at 0.5 px.\n")
    body.append("\n**Circular markers** (6×5 grid, r = 9 mm, σ = 2, blur 0.8 px)\n")
    body.append(table(["scene", "method", "bias correction", "median px", "max px"], circle_study()))
    body.append("\n**Covariance honesty** (issue 11): mean squared Mahalanobis error of raycal's corners "
                "against the exact projections (ideal 2), pinhole and 190° fisheye boards\n")
    body.append(table(["blur σ px", "noise 0.5", "noise 2", "noise 4"], covariance_grid(a.views)))
    body.append("\n**Real images**: boards found, median distance to the published urban_subpixel corners, "
                "and σ̂0 of a calibration weighted by raycal's covariances (1 when they describe the "
                "errors; all views, a model that fits)\n")
    body.append(table(["data", "found", "median px vs urban_subpixel", "σ̂0"], real_study()))
    body.append("\nWhy σ̂0 exceeds 2 there (target-point error repeating in every view; a smooth field on "
                "Fisheye2): `tests/test_corner_covariance.py::test_real_excess_is_target_error`.\n")
    write_section("detect", "Target detection (issue 5)", "\n".join(body))
    print("\n".join(body))


if __name__ == "__main__":
    main()
