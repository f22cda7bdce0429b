"""Calibration on real data, against the published results and OpenCV in the same run.

1. OCamCalib sets (``urban_subpixel`` corners): per-point RMS over **all** corners with plain
   least squares (the published RMS definition), and raycal's default robust fit (inlier RMS,
   outliers rejected); published best (Urban 2015) and OpenCV (calibrateCamera 5/8, fisheye,
   omnidir) on the same corners.
2. BabelCalib ov_plane / ov_cube: calibrate on train, evaluate on test with the held-out protocol
   (intrinsics fixed, robust per-view pose) — every raycal model and every OpenCV calibrator.
3. Timing: each calibrator's wall time; ratios raycal / OpenCV on the same data.

Run: ``PYTHONPATH=src python benchmarks/bench_calibrate_real.py`` (``--timing``: refresh only the
timing table, best of 3 runs each).
"""
from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
warnings.simplefilter("ignore")

from _opencv_calib import OPENCV  # noqa: E402
from _report import ROOT, table, write_section  # noqa: E402

from raycal import observations  # noqa: E402
from raycal.analysis.evaluate import evaluate  # noqa: E402
from raycal.calibrate import calibrate  # noqa: E402
from raycal.errors import InputError  # noqa: E402
from raycal.models import registry  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
OCAM_MODELS = ("kannala-brandt", "mei", "double-sphere", "eucm", "scaramuzza", "extended-omni",
               "pinhole", "rational", "rational-thinprism", "rational-tilted")
TARGETS = {"Fisheye2": 0.094, "KaidanOmni": 0.313, "MiniOmni": 0.521, "Ladybug": 0.359}
SKIP = {"surface", "free-function", "blobs", "panomorph", "catadioptric"}


def all_models():
    return [n for n in registry.names() if n not in SKIP and not n.endswith("+ff")]


def _run(f):
    t = time.perf_counter()
    try:
        out = f()
        return out, time.perf_counter() - t, None
    except (InputError, np.linalg.LinAlgError, ValueError, FloatingPointError) as e:
        return None, time.perf_counter() - t, f"{type(e).__name__}: {str(e)[:80]}"
    except Exception as e:           # OpenCV's cv2.error and friends
        return None, time.perf_counter() - t, f"{type(e).__name__}: {str(e).splitlines()[0][:80] if str(e) else ''}"


def ocamcalib_section(log):
    rows = []
    timing = []
    summary = {}
    for cam, target in TARGETS.items():
        path = DATA / "ocamcalib" / cam / "urban_subpixel.obs.json"
        obs = observations.load(path)
        ref = json.loads((DATA / "ocamcalib" / cam / "reference.json").read_text())
        pub = ref["results"]["urban_subpixel"]["rms_per_point_px"]
        best = (np.inf, None)
        for name in OCAM_MODELS:
            ls, t_ls, err = _run(lambda: calibrate(obs, name, loss="linear", reject=False))
            rb, t_rb, err2 = _run(lambda: calibrate(obs, name))
            r_ls = ls.rms_px if ls else float("nan")
            if ls and ls.n_outliers:        # points the model cannot project: not an all-points fit
                r_ls_txt = f"{r_ls:.4f} ({ls.n_outliers} unprojectable)"
            else:
                r_ls_txt = f"{r_ls:.4f}" if ls else err
                if ls and r_ls < best[0]:
                    best = (r_ls, name)
            rows.append([cam, name, r_ls_txt, f"{rb.rms_px:.4f} / {rb.n_outliers}" if rb else err2,
                         f"{t_ls:.2f}"])
            log(f"{cam} {name}: LS {r_ls_txt}, robust {rows[-1][3]} ({t_ls:.1f} s)")
        cv = {}
        for cname, f in OPENCV.items():
            res, dt, err = _run(lambda: f(obs))
            if res is not None:
                m, _, dt_cv = res
                rms = _train_rms_fixed(m, obs)
                cv[cname] = (rms, dt_cv)
                rows.append([cam, cname, f"{rms:.4f}", "", f"{dt_cv:.2f}"])
            else:
                rows.append([cam, cname, f"fails: {err}", "", f"{dt:.2f}"])
            log(f"{cam} {cname}: {rows[-1][2]}")
        best_cv = min((v[0] for v in cv.values()), default=float("nan"))
        summary[cam] = {"best_raycal": best[1], "rms": best[0], "target": target, "published": pub,
                        "best_opencv": best_cv, "holds": bool(best[0] <= target)}
        # timing: raycal kannala-brandt / mei vs each OpenCV calibrator on the same corners
        for name in ("kannala-brandt", "mei", "pinhole"):
            _, t_r, _ = _run(lambda: calibrate(obs, name, loss="linear", reject=False))
            for cname, (rms, dt_cv) in cv.items():
                timing.append([cam, name, cname, f"{t_r:.2f}", f"{dt_cv:.3f}", f"{t_r / dt_cv:.1f}"])
    return rows, summary, timing


def _train_rms_fixed(model, obs):
    """Per-point RMS of an OpenCV model on its training corners (poses re-fitted by raycal with
    plain LS, i.e. the same RMS definition as raycal's)."""
    ev = evaluate(model, obs, robust=False)
    return ev["rms_px"]


def babelcalib_section(log):
    rows = []
    summary = {}
    for split in ("ov_plane", "ov_cube"):
        tr = observations.load(DATA / "babelcalib" / split / "train.obs.json")
        te = observations.load(DATA / "babelcalib" / split / "test.obs.json")
        best_r, best_c = (np.inf, None), (np.inf, None)
        for name in all_models():
            res, dt, err = _run(lambda: calibrate(tr, name))
            if res is None:
                rows.append([split, name, err, "", "", f"{dt:.1f}"])
            else:
                ev, _, err2 = _run(lambda: evaluate(res.model, te))
                if ev is None:
                    rows.append([split, name, f"{res.rms_px:.4f}", err2, "", f"{dt:.1f}"])
                else:
                    rows.append([split, name, f"{res.rms_px:.4f}", f"{ev['rms_px']:.4f}",
                                 f"{ev['rms_inliers_px']:.4f}", f"{dt:.1f}"])
                    if ev["rms_px"] < best_r[0]:
                        best_r = (ev["rms_px"], name)
            log(f"{split} {name}: {rows[-1][2:]}")
        for cname, f in OPENCV.items():
            res, dt, err = _run(lambda: f(tr))
            if res is None:
                rows.append([split, cname, f"fails: {err}", "", "", f"{dt:.1f}"])
            else:
                m, _, dt_cv = res
                ev, _, err2 = _run(lambda: evaluate(m, te))
                trn = _train_rms_fixed(m, tr)
                if ev is None:
                    rows.append([split, cname, f"{trn:.4f}", err2, "", f"{dt_cv:.2f}"])
                else:
                    rows.append([split, cname, f"{trn:.4f}", f"{ev['rms_px']:.4f}",
                                 f"{ev['rms_inliers_px']:.4f}", f"{dt_cv:.2f}"])
                    if ev["rms_px"] < best_c[0]:
                        best_c = (ev["rms_px"], cname)
            log(f"{split} {cname}: {rows[-1][2:]}")
        summary[split] = {"best_raycal": best_r[1], "test_rms": best_r[0], "best_opencv": best_c[1],
                          "opencv_test_rms": best_c[0], "holds": bool(best_r[0] <= best_c[0])}
    return rows, summary


def rich_section(log, degree=6):
    """Higher-degree OCamCalib polynomial (``--config degree=N``) on the OCamCalib sets."""
    rows = []
    for cam, target in TARGETS.items():
        obs = observations.load(DATA / "ocamcalib" / cam / "urban_subpixel.obs.json")
        res, dt, err = _run(lambda: calibrate(obs, "scaramuzza", config={"degree": degree},
                                              loss="linear", reject=False))
        rows.append([cam, f"scaramuzza degree {degree}", f"{res.rms_px:.4f}" if res else err,
                     res.n_outliers if res else "", res.converged if res else "", target,
                     bool(res and res.n_outliers == 0 and res.rms_px <= target), f"{dt:.1f}"])
        log(str(rows[-1]))
    body = ("Plain least squares over all `urban_subpixel` corners (published RMS definition).\n\n"
            + table(["camera", "model", "all points LS", "unprojectable", "converged", "target", "holds",
                     "seconds"], rows))
    write_section("calibrate_real_rich", "Calibration on real data: rich polynomial model", body)


TIMING_HEAD = "### Timing (same corners, same run): raycal (all-points LS, incl. initialisation) / OpenCV\n"


def timing_rows(log, repeats=3):
    """raycal (kannala-brandt, mei, pinhole; plain LS incl. initialisation) and every OpenCV
    calibrator on each OCamCalib set's corners; the best of ``repeats`` runs of each (the
    machine is shared)."""
    rows = []
    for cam in TARGETS:
        obs = observations.load(DATA / "ocamcalib" / cam / "urban_subpixel.obs.json")
        cv = {}
        for cname, f in OPENCV.items():
            best = None
            for _ in range(repeats):
                res, _, err = _run(lambda: f(obs))
                if res is None:
                    break
                best = res[2] if best is None else min(best, res[2])
            if best is not None:
                cv[cname] = best
        for name in ("kannala-brandt", "mei", "pinhole"):
            ts = []
            for _ in range(repeats):
                res, t_r, err = _run(lambda: calibrate(obs, name, loss="linear", reject=False))
                ts.append(t_r)
            t_r = min(ts)
            txt = f"{t_r:.2f}" if res is not None else f"{t_r:.2f} ({err})"
            for cname, dt_cv in cv.items():
                rows.append([cam, name, cname, txt, f"{dt_cv:.3f}", f"{t_r / dt_cv:.1f}"])
            log(f"timing {cam} {name}: {txt} s")
    return rows


def timing_only(log):
    """Refresh only the timing table of the ``calibrate_real`` section (the rest is kept)."""
    from _report import REPORT
    rows = timing_rows(log)
    text = REPORT.read_text()
    a = text.index("<!-- begin calibrate_real -->")
    b = text.index("<!-- end calibrate_real -->")
    sec = text[a:b]
    body = sec.split("\n", 3)[3]                    # after marker, title, blank line
    body = body.split("\n", 2)[2] if body.startswith("*") else body   # drop the old stamp
    head = body[:body.index(TIMING_HEAD)] if TIMING_HEAD in body else body + "\n"
    body = (head + TIMING_HEAD + "\nBest of 3 runs each; the other tables of this section are from "
            "the last full run.\n\n" + table(["camera", "raycal model", "OpenCV", "raycal s", "OpenCV s",
                                             "ratio"], rows))
    write_section("calibrate_real", "Calibration on real data (raycal vs published and OpenCV)", body)


def main():
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    if "--rich" in sys.argv:
        rich_section(log)
        return
    if "--timing" in sys.argv:
        timing_only(log)
        return
    o_rows, o_sum, timing = ocamcalib_section(log)
    b_rows, b_sum = babelcalib_section(log)
    body = ["### OCamCalib sets, `urban_subpixel` corners (per-point RMS, px)\n",
            "`all points LS`: plain least squares over every corner (the published definition); "
            "`robust`: raycal's default (Huber + outlier rejection), RMS over inliers / number "
            "rejected. OpenCV rows: its calibrated intrinsics, poses re-fitted by least squares, "
            "same RMS.\n",
            table(["camera", "model", "all points LS", "robust (inliers / outliers)", "seconds"], o_rows),
            "\n**Targets** (best all-points raycal model vs the issue's target, published Urban 2015, "
            "best OpenCV):\n",
            table(["camera", "best raycal", "RMS", "target", "holds", "published", "best OpenCV"],
                  [[c, s["best_raycal"], s["rms"], s["target"], s["holds"], s["published"], s["best_opencv"]]
                   for c, s in o_sum.items()]),
            "\n### BabelCalib held-out (train → test; intrinsics fixed, per-view robust pose)\n",
            "test RMS over all test points; `test inl.`: over the points the robust pose kept.\n",
            table(["split", "model", "train RMS", "test RMS", "test inl.", "seconds"], b_rows),
            "\n" + table(["split", "best raycal", "test RMS", "best OpenCV", "test RMS", "raycal ≤ OpenCV"],
                         [[k, s["best_raycal"], s["test_rms"], s["best_opencv"], s["opencv_test_rms"], s["holds"]]
                          for k, s in b_sum.items()]),
            "\n" + TIMING_HEAD,
            table(["camera", "raycal model", "OpenCV", "raycal s", "OpenCV s", "ratio"], timing)]
    write_section("calibrate_real", "Calibration on real data (raycal vs published and OpenCV)", "\n".join(body))
    print(json.dumps({"ocamcalib": o_sum, "babelcalib": b_sum}, indent=1))


if __name__ == "__main__":
    main()
