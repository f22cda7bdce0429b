"""Detection CPU time of two raycal trees in one process (issue 17): the tree given by --before
(e.g. `git worktree add --detach DIR main` built with tools/dev-build) is loaded as a second
package beside this one, and both are interleaved per image with OpenCV classic + cornerSubPix and
SB on the OpenCV sample left*.jpg (9×6), one thread, best of --repeats CPU time per image, mean
over the images; the two trees' corners (ids, positions) and covariances are asserted equal to
1e-12 relative. Prints the ratios (BENCHMARKS.md "Detection speed (issue 17, third round)",
"(issue 17, fourth round)" and "(issue 17, fifth round)")."""
from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
DATA = Path(__import__("os").environ.get("RAYCAL_DATA", "/work/shared/data"))


def _load_package(name, root):
    spec = importlib.util.spec_from_file_location(name, str(root / "__init__.py"),
                                                  submodule_search_locations=[str(root)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _classic(im):
    ok, c = cv2.findChessboardCorners(im, (9, 6), cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if ok:
        c = cv2.cornerSubPix(im, c, (11, 11), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01))
    return c


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", required=True, type=Path, help="root of the built tree to compare with")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    from threadpoolctl import threadpool_limits
    _load_package("raycal_before", a.before / "src" / "raycal")
    import raycal.detect.chessboard as after
    import raycal_before.detect.chessboard as before
    fns = {"before": lambda im: before.detect_chessboard(im, 9, 6),
           "after": lambda im: after.detect_chessboard(im, 9, 6), "classic": _classic,
           "SB": lambda im: cv2.findChessboardCornersSB(im, (9, 6), cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)}
    imgs = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in sorted((DATA / "opencv_samples").glob("left*.jpg"))]
    cv2.setNumThreads(1)
    tot = dict.fromkeys(fns, 0.0)
    worst = {"px": 0.0, "cov": 0.0}
    with threadpool_limits(1):
        for im in imgs:
            d0, d1 = fns["before"](im), fns["after"](im)
            assert np.array_equal(d0.ids, d1.ids)
            # positions bit-identical or within 1e-12 relative, covariances within 1e-12 relative
            dpx = np.abs(d0.pixels - d1.pixels).max()
            dcov = np.abs(d0.cov_px - d1.cov_px).max() / np.abs(d0.cov_px).max()
            assert dpx <= 1e-12 * np.abs(d0.pixels).max() and dcov <= 1e-12, (dpx, dcov)
            worst["px"], worst["cov"] = max(worst["px"], dpx), max(worst["cov"], dcov)
            best = dict.fromkeys(fns, np.inf)
            for _ in range(a.repeats):
                for k, f in fns.items():
                    t = time.process_time()
                    f(im)
                    best[k] = min(best[k], time.process_time() - t)
            for k in fns:
                tot[k] += best[k] / len(imgs)
    print(f"largest difference after − before: positions {worst['px']:.2e} px, covariances "
          f"{worst['cov']:.2e} relative")
    print("CPU ms per image:", {k: round(v * 1e3, 2) for k, v in tot.items()})
    print(f"ratio to classic + cornerSubPix: {tot['before'] / tot['classic']:.2f} → {tot['after'] / tot['classic']:.2f}; "
          f"to SB: {tot['before'] / tot['SB']:.3f} → {tot['after'] / tot['SB']:.3f}")


if __name__ == "__main__":
    main()
