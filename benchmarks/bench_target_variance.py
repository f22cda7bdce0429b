"""The target points' σ estimated by variance components on real images (issue 11): per camera,
the σ̂0 of a calibration weighted by raycal's detector covariances with the nominal board, and
with the board's point σ estimated where the residuals repeat at the same board point (overall
σ̂0, the pixel group's own σ̂0, the estimated σ ± its standard deviation, the point-repeat test).
On the repository subset (tests/data/real) and on the full development sets.

    RAYCAL_DATA=/path/to/shared/data PYTHONPATH=src python benchmarks/bench_target_variance.py [--subset-only]
    PYTHONPATH=src python benchmarks/bench_target_variance.py --jpeg   # the detector under JPEG
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import table, write_section  # noqa: E402
from raycal import targets  # noqa: E402
from raycal.calibrate import calibrate  # noqa: E402
from raycal.detect import detect_images  # noqa: E402

DATA = Path(os.environ.get("RAYCAL_DATA", ROOT.parent / "shared" / "data"))
SUBSET = ROOT / "tests" / "data" / "real"
MODELS = {"opencv-left": "pinhole", "Fisheye2": "kannala-brandt", "MiniOmni": "scaramuzza"}


def _obs(root, camera):
    if camera == "opencv-left":
        paths = sorted((root / "opencv_samples").glob("left*.jpg"))
        return detect_images(paths, targets.chessboard(9, 6, 0.025), progress_desc=camera)
    d = json.loads((root / "ocamcalib" / camera / "urban_subpixel.obs.json").read_text())
    t = next(iter(d["targets"].values()))
    pts = np.array(t["points"])
    nx, ny = len(np.unique(pts[:, 0])), len(np.unique(pts[:, 1]))
    paths = sorted((root / "ocamcalib" / camera).glob("*.jpg"))
    return detect_images(paths, targets.chessboard(nx, ny, float(t["spacing"])), mirrored=None,
                         progress_desc=camera)


def row(label, root, camera):
    obs = _obs(root, camera)
    model = MODELS[camera]
    flat = calibrate(obs, model, target_sigma=0.0)
    t0 = time.perf_counter()
    res = calibrate(obs, model)
    dt = time.perf_counter() - t0
    ts = res.model.metadata["target_sigma_mm"]
    est = (f"{ts['value']:.3f} ± {ts['sigma']:.3f}" if ts["estimated"] else "not estimated")
    pxg = ts["sigma0_px_group"] if ts["estimated"] else res.sigma0
    print(label, camera, flush=True)
    return [label, camera, model, str(len(obs.views)), f"{flat.sigma0:.2f}", f"{res.sigma0:.2f}",
            f"{pxg:.2f}", est, f"{ts['F']:.2f} (p = {ts['p_value']:.2g})", f"{dt:.1f}"]


def jpeg_study(seeds=3):
    """Is JPEG compression what the detector's covariance misses on real images? Rendered
    pinhole boards (noise 1 grey level), JPEG-compressed at quality q: the mean squared
    Mahalanobis error of the detected corners against the renderer's exact projections
    (ideal 2) and the error RMS per coordinate against the predicted σ (median)."""
    import cv2
    sys.path.insert(0, str(ROOT / "tests"))
    from test_corner_covariance import _cases
    from test_detect_chessboard import render_view
    from raycal.detect import detect_chessboard
    from raycal.detect.covariance import mahalanobis2
    tgt, cases = _cases()
    cam, (rv, tv) = cases[0]
    rows = []
    for q in (100, 90, 75, 50):
        for blur in (0.7, 1.2):
            m2, err, sd = [], [], []
            for seed in range(seeds):
                res = render_view(cam, tgt, rv, tv, blur_sigma=blur, noise_sigma=1.0, seed=11 + seed)
                img = res.image
                if q < 100:
                    img = cv2.imdecode(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])[1], 0)
                det = detect_chessboard(img, 9, 6)
                if det is None:
                    continue
                truth = dict(zip(res.ids.tolist(), res.pixels))
                e = np.array([det.pixels[i] - truth[int(d)] for i, d in enumerate(det.ids)])
                m2.append(mahalanobis2(e, det.cov_px))
                err.append(e)
                sd.append(np.sqrt(np.trace(det.cov_px, axis1=1, axis2=2) / 2))
            rows.append([str(q) if q < 100 else "none (PNG)", f"{blur}", f"{np.concatenate(m2).mean():.2f}",
                         f"{np.sqrt(np.mean(np.concatenate(err) ** 2)):.4f}",
                         f"{np.median(np.concatenate(sd)):.4f}"])
    text = table(["JPEG quality", "blur σ px", "mean Mahalanobis² (ideal 2)", "error RMS px",
                  "predicted σ px"], rows) + JPEG_NOTE
    print(text)
    write_section("target_variance_jpeg", "Detector covariance under JPEG compression "
                  "(bench_target_variance --jpeg, issue 11)", text)


JPEG_NOTE = """
JPEG compression alone does not make the detector's covariance optimistic (mean Mahalanobis²
within or below the issue's [1.6, 2.6] band at every quality, the covariance growing with the
compression): the corner-to-corner excess of the real OpenCV-left and MiniOmni
residuals over the predicted σ (second differences along the board's rows and columns,
`tests/test_corner_covariance.py` notes) comes from what the renderer does not model.
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--subset-only", action="store_true")
    ap.add_argument("--jpeg", action="store_true", help="only the JPEG study")
    a = ap.parse_args()
    if a.jpeg:
        return jpeg_study()
    rows = [row("subset", SUBSET, c) for c in MODELS]
    if not a.subset_only:
        rows += [row("full", DATA, c) for c in MODELS]
    head = ["data", "camera", "model", "views", "σ̂0 nominal board", "σ̂0", "σ̂0 pixel group",
            "target σ mm", "F by point id", "s"]
    text = table(head, rows) + NOTE
    print(text)
    write_section("target_variance", "Target-point σ by variance components on real images "
                  "(bench_target_variance, issue 11)", text)
    return text


NOTE = """
*σ̂0 nominal board*: the calibration weighted by the detector's covariances with the board taken
as exact (`--target-sigma 0`); *σ̂0*: the default, the board's point σ estimated where the
residuals repeat at the same board point (F test by point id, p < 0.001, ≥ 3 views per point;
`calibrate/target_variance.py`), overall over pixels and point priors; *σ̂0 pixel group*: the
pixel observations alone over their own redundancy (the detector's covariances are not
rescaled: this is their honesty figure); *target σ*: per coordinate, ± the estimate's standard
deviation σ̂/√(2 r). A target σ of the order of a millimetre is a model error common to the
views (the test cannot tell it from the board's), not printing; *s*: the default calibration's
wall time (shared machine).
"""


if __name__ == "__main__":
    main()
