"""Speed for production (issue 17): calibration time against OpenCV on the same corners, and where
raycal's time goes.

1. Ratios: raycal ``calibrate`` (robust defaults) and the OpenCV calibrator of the same model,
   interleaved in one process, one thread (threadpoolctl), best of ``--repeats`` each:
   kannala-brandt / ``cv2.fisheye.calibrate`` on Fisheye2, pinhole / ``cv2.calibrateCamera`` and
   rational / ``cv2.calibrateCamera`` RATIONAL on Ladybug (OCamCalib ``urban_subpixel`` corners).
   The machine is shared: only the ratios measured in the same run are meaningful.
2. Breakdown (``--profile``): wall time of one calibration split into its stages by timers
   wrapped around the pipeline's functions (no cProfile overhead on the hot loops): generic
   initialisation, perspective start, per-view start poses, the joint solve (residual + Jacobian
   evaluation, normal-equation assembly, damped Schur steps), covariance and the report.

Run: ``PYTHONPATH=src python benchmarks/bench_speed.py [--profile] [--repeats N] [--write]``.
"""
from __future__ import annotations

import os
import sys
import time
import warnings
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))
warnings.simplefilter("ignore")

from _report import ROOT, table, write_section  # noqa: E402

from raycal import observations  # noqa: E402
from raycal.calibrate import calibrate  # noqa: E402

# the full real sets (outside the repository); RAYCAL_DATA overrides (as in bench_detect)
DATA = Path(os.environ.get("RAYCAL_DATA") or next(
    (p for p in (ROOT.parent / "shared" / "data", ROOT.parents[1] / "shared" / "data") if p.exists()),
    ROOT.parent / "shared" / "data")) / "ocamcalib"
CRIT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)


def _lists(obs):
    return ([obs.object_points(v).astype(np.float64) for v in obs.views],
            [np.asarray(v.pixels, np.float64) for v in obs.views])


def cv_fisheye(obs):
    """``cv2.fisheye.calibrate`` from f = w/4 (from OpenCV's own w/2 guess its extrinsic
    initialisation asserts on Fisheye2, BENCHMARKS "Calibration on real data")."""
    X, q = _lists(obs)
    w, h = obs.image_size
    K = np.array([[w / 4, 0, (w - 1) / 2], [0, w / 4, (h - 1) / 2], [0, 0, 1.0]])
    fl = (cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
          | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS)
    rms = cv2.fisheye.calibrate([x.reshape(-1, 1, 3) for x in X], [p.reshape(-1, 1, 2) for p in q],
                                obs.image_size, K, np.zeros(4), flags=fl, criteria=CRIT)[0]
    return float(rms)


def cv_camera(obs, flags=0):
    X, q = _lists(obs)
    w, h = obs.image_size
    K = np.array([[w / 2, 0, (w - 1) / 2], [0, w / 2, (h - 1) / 2], [0, 0, 1.0]])
    rms = cv2.calibrateCamera([x.astype(np.float32) for x in X], [p.astype(np.float32) for p in q],
                              obs.image_size, K, None, flags=flags, criteria=CRIT)[0]
    return float(rms)


CASES = [
    ("Fisheye2", "kannala-brandt", "cv2.fisheye.calibrate", cv_fisheye),
    ("Ladybug", "pinhole", "cv2.calibrateCamera", cv_camera),
    ("Ladybug", "rational", "cv2.calibrateCamera RATIONAL",
     lambda o: cv_camera(o, cv2.CALIB_RATIONAL_MODEL)),
]


def _best(f, repeats, clock=time.perf_counter):
    best, out = np.inf, None
    for _ in range(repeats):
        t = clock()
        out = f()
        best = min(best, clock() - t)
    return best, out


def ratios(repeats, log):
    rows = []
    for cam, model, cname, cvf in CASES:
        obs = observations.load(DATA / cam / "urban_subpixel.obs.json")
        calibrate(obs, model)                     # warm-up (imports, caches)
        t_r = t_c = u_r = u_c = np.inf
        for _ in range(repeats):                  # interleaved: the same machine load for both
            a, res = _best(lambda: calibrate(obs, model), 1)
            b, rms_cv = _best(lambda: cvf(obs), 1)
            t_r, t_c = min(t_r, a), min(t_c, b)
            # CPU time of the process (one thread): less sensitive to a loaded machine
            a, _ = _best(lambda: calibrate(obs, model), 1, time.process_time)
            b, _ = _best(lambda: cvf(obs), 1, time.process_time)
            u_r, u_c = min(u_r, a), min(u_c, b)
        rows.append([cam, model, f"{res.rms_px:.4f} / {res.n_outliers}",
                     f"{int(res.info['iterations'])}", cname, f"{rms_cv:.4f}",
                     f"{t_r * 1e3:.0f}", f"{t_c * 1e3:.1f}", f"{t_r / t_c:.2f}",
                     f"{u_r * 1e3:.0f}", f"{u_c * 1e3:.1f}", f"{u_r / u_c:.2f}"])
        log(" | ".join(rows[-1]))
    return rows


# --- stage breakdown -----------------------------------------------------------------------

class Timers:
    """Exclusive wall time per stage: a timer wrapped around a function charges its time to its
    stage and suspends the stage that called it."""

    #: stages timed inside the joint solve; any other stage absorbs everything it calls
    INNER = {"LM steps (Schur solve)", "residuals + Jacobians", "normal equations + robust weights",
             "solver bookkeeping", "covariance", "compiled LM runs (raycal.core._lm)"}

    def __init__(self):
        self.t = defaultdict(float)
        self.n = defaultdict(int)
        self.stack = []

    def wrap(self, mod, name, stage):
        f = getattr(mod, name, None)
        if f is None:                # an older tree (the "before" run) without this function
            return (mod, name, None)

        def w(*a, **k):
            if any(s[0] not in self.INNER for s in self.stack):
                return f(*a, **k)
            now = time.perf_counter()
            if self.stack:
                self.t[self.stack[-1][0]] += now - self.stack[-1][1]
            self.stack.append([stage, now])
            try:
                return f(*a, **k)
            finally:
                end = time.perf_counter()
                st, t0 = self.stack.pop()
                self.t[st] += end - t0
                self.n[st] += 1
                if self.stack:
                    self.stack[-1][1] = end
        setattr(mod, name, w)
        return (mod, name, f)


def breakdown(log):
    import raycal.analysis.statistics as stats
    import raycal.calibrate as cal
    import raycal.calibrate.init as init
    import raycal.calibrate.pose as pose
    import raycal.calibrate.quality as quality
    import raycal.calibrate.zhang as zhang
    import raycal.solver as solver
    import raycal.solver.lm as lm
    try:                              # (not in a tree before the compiled LM run)
        import raycal.solver.lm_native as lm_native
    except ImportError:
        lm_native = None
    out = {}
    for cam, model, _, _ in CASES:
        obs = observations.load(DATA / cam / "urban_subpixel.obs.json")
        calibrate(obs, model)
        T = Timers()
        undo = [T.wrap(init, "generic_init", "generic init"),
                T.wrap(init, "fit_model_to_rays", "generic start: model fit to rays"),
                T.wrap(zhang, "perspective_start", "perspective start (Zhang + fit)"),
                T.wrap(pose, "estimate_poses", "start poses (PnP per view + LM)"),
                T.wrap(pose, "estimate_pose", "start poses (PnP per view + LM)"),
                T.wrap(quality, "check_view_geometry", "checks"),
                T.wrap(quality, "detection_scatter", "checks"),
                T.wrap(quality, "fit_failure", "checks"),
                T.wrap(cal, "_check_parallel", "checks"),
                T.wrap(stats, "report", "statistics report"),
                T.wrap(lm, "_covariance", "covariance"),
                T.wrap(lm, "_step", "LM steps (Schur solve)"),
                T.wrap(lm._Raw, "__init__", "residuals + Jacobians"),   # (a class: its constructor)
                T.wrap(lm, "_evaluate", "normal equations + robust weights"),
                T.wrap(lm_native, "run", "compiled LM runs (raycal.core._lm)"),
                T.wrap(solver, "solve", "solver bookkeeping")]
        t0 = time.perf_counter()
        res = calibrate(obs, model)
        total = time.perf_counter() - t0
        for mod, name, f in undo:
            if f is not None:
                setattr(mod, name, f)
        tt = dict(T.t)
        tt["other (Python glue)"] = total - sum(tt.values())
        log(f"{cam} {model}: {total * 1e3:.0f} ms, {res.info['iterations']} iterations, "
            f"rounds {[h['iterations'] for h in res.info['history']]}")
        out[(cam, model)] = (total, tt, res)
    return out


def detection(repeats, log):
    """raycal's chessboard detector vs OpenCV's on the OpenCV sample left*.jpg (9×6), interleaved,
    best of ``repeats`` per image, and its stage breakdown (one pass, timers as above)."""
    import raycal.detect.chessboard as cb
    files = sorted((DATA.parent / "opencv_samples").glob("left*.jpg"))
    imgs = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    fl = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE

    def classic(im):
        ok, c = cv2.findChessboardCorners(im, (9, 6), fl)
        if ok:
            cv2.cornerSubPix(im, c, (11, 11), (-1, -1), crit)

    fns = {"raycal": lambda im: cb.detect_chessboard(im, 9, 6),
           "SB": lambda im: cv2.findChessboardCornersSB(
               im, (9, 6), cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY),
           "classic+cornerSubPix": classic}
    tot = dict.fromkeys(fns, 0.0)
    for im in imgs:
        best = dict.fromkeys(fns, np.inf)
        for _ in range(repeats):
            for k, f in fns.items():
                t = time.perf_counter()
                f(im)
                best[k] = min(best[k], time.perf_counter() - t)
        for k in fns:
            tot[k] += best[k] / len(imgs)
    log(f"detection ms per image: { {k: round(v * 1e3, 1) for k, v in tot.items()} }")
    T = Timers()
    T.INNER = set()                   # every stage below absorbs what it calls
    undo = [T.wrap(cb, "_candidates", "OpenCV candidates (findChessboardCornersSB)"),
            T.wrap(cb, "canonical_order", "orientation"),
            T.wrap(cb, "noise_sigma", "image noise σ"),
            T.wrap(cb, "prepare", "smoothing (prepare)"),
            T.wrap(cb, "refine_symmetric", "symmetric refinement (sampling + LM)"),
            T.wrap(cb, "board_noise", "noise autocovariance on the squares"),
            T.wrap(cb, "corner_covariance", "corner covariances"),
            T.wrap(cb, "grid_extends", "grid-extends check")]
    # the generator's time is spent while the detector iterates it: wrap its body instead
    gen = cb._candidates
    def cand(*a, **k):              # noqa: E306
        it = gen(*a, **k)
        while True:
            T.stack.append(["OpenCV candidates (findChessboardCornersSB)", time.perf_counter()])
            try:
                v = next(it)
            except StopIteration:
                v = None
            st, t0 = T.stack.pop()
            T.t[st] += time.perf_counter() - t0
            if v is None:
                return
            yield v
    cb._candidates = cand
    t0 = time.perf_counter()
    for im in imgs:
        cb.detect_chessboard(im, 9, 6)
    total = time.perf_counter() - t0
    cb._candidates = gen
    for mod, name, f in undo:
        if f is not None and name != "_candidates":
            setattr(mod, name, f)
    tt = dict(T.t)
    tt["other (Python glue)"] = total - sum(tt.values())
    return tot, tt, total, len(imgs)


def main():
    log = lambda s: print(s, flush=True)  # noqa: E731
    repeats = int(sys.argv[sys.argv.index("--repeats") + 1]) if "--repeats" in sys.argv else 3
    body = []
    with threadpool_limits(1):
        rows = ratios(repeats, log)
        body.append("One process, one thread (threadpoolctl), OCamCalib `urban_subpixel` corners; "
                    f"raycal `calibrate` with its robust defaults and OpenCV interleaved in the same "
                    f"run, best of {repeats} each, wall time and the process's CPU time "
                    "(`time.process_time`). The machine is shared by 8 engineers: the absolute "
                    "times move with its load, the ratios less, the CPU ratio least.\n")
        body.append(table(["camera", "raycal model", "raycal RMS / outliers", "LM iterations",
                           "OpenCV", "OpenCV RMS (all points)", "raycal ms", "OpenCV ms",
                           "ratio", "raycal CPU ms", "OpenCV CPU ms", "CPU ratio"], rows))
        if "--profile" in sys.argv:
            bd = breakdown(log)
            stages = sorted({s for _, tt, _ in bd.values() for s in tt},
                            key=lambda s: -max(tt.get(s, 0) for _, tt, _ in bd.values()))
            hdr = ["stage"] + [f"{c} {m} ms (%)" for c, m in bd]
            trs = []
            for s in stages:
                trs.append([s] + [f"{tt.get(s, 0) * 1e3:.0f} ({100 * tt.get(s, 0) / tot:.0f} %)"
                                  for tot, tt, _ in bd.values()])
            trs.append(["total"] + [f"{tot * 1e3:.0f}" for tot, _, _ in bd.values()])
            body.append("\n**Where one calibration's time goes** (exclusive wall time per stage, "
                        "timers around the pipeline's functions, one run):\n")
            body.append(table(hdr, trs))
            for s, _ in [(" | ".join(r), 0) for r in trs]:
                log(s)
        if "--detect" in sys.argv:
            tot, tt, total, n_img = detection(repeats, log)
            r = tot["raycal"]
            body.append("\n**Detection** (`detect_chessboard`, OpenCV sample `left*.jpg`, 9×6, "
                        f"640×480; best of {repeats} per image, mean over the images, interleaved):\n")
            body.append(table(["raycal ms", "SB ms", "classic + cornerSubPix ms", "raycal / SB",
                               "raycal / classic"],
                              [[f"{r * 1e3:.1f}", f"{tot['SB'] * 1e3:.1f}",
                                f"{tot['classic+cornerSubPix'] * 1e3:.1f}",
                                f"{r / tot['SB']:.2f}", f"{r / tot['classic+cornerSubPix']:.0f}"]]))
            body.append("\nWhere detection's time goes (one pass over the images):\n")
            body.append(table(["stage", "ms per image", "share"],
                              [[k, f"{v * 1e3 / n_img:.1f}", f"{100 * v / total:.0f} %"]
                               for k, v in sorted(tt.items(), key=lambda kv: -kv[1])]))
    if "--write" in sys.argv:
        write_section("speed", "Speed (issue 17)", "\n".join(body))
    else:
        print("\n".join(body))


if __name__ == "__main__":
    main()
