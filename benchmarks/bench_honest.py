"""Honest results (issue 11): the margins of the broken-fit checks and of ``--model auto``.

1. Every set × model: per-coordinate RMS of the default robust fit against the corners' own
   scatter (:func:`raycal.calibrate.quality.detection_scatter`), points lost, and the verdict
   (``force=True`` so that refused fits are measured too). The refusal limits (10× the scatter,
   20 % of the points, 1 % of the diagonal) are not tuned to these figures; the table shows how
   far good fits stay from them.
2. OpenCV's 13 left views: ``--model auto`` between pinhole and rational (fold MSEs, one
   standard error, choice) and how far the two differ over the image, in px and in σ.

Run: ``PYTHONPATH=src python benchmarks/bench_honest.py`` (reads ``../shared/data``, or
``$RAYCAL_DATA``).
"""
from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
warnings.simplefilter("ignore")

from _report import ROOT, table, write_section  # noqa: E402

from raycal import observations  # noqa: E402
from raycal.analysis.select import DISAGREE_SIGMA, disagreement, select_model  # noqa: E402
from raycal.calibrate import calibrate  # noqa: E402
from raycal.calibrate.quality import detection_scatter  # noqa: E402
from raycal.errors import InputError  # noqa: E402

DATA = Path(os.environ.get("RAYCAL_DATA", ROOT.parent / "shared" / "data"))
MODELS = ("pinhole", "rational", "kannala-brandt", "mei", "scaramuzza", "extended-omni")


def left13():
    from raycal.detect import detect_images
    from raycal.targets import chessboard
    return detect_images(sorted((DATA / "opencv_samples").glob("left*.jpg")), chessboard(9, 6, 0.025))


def main():
    sets = {"OpenCV left (13)": left13()}
    for cam in ("Fisheye2", "KaidanOmni", "Ladybug", "MiniOmni"):
        sets[cam] = observations.load(DATA / "ocamcalib" / cam / "urban_subpixel.obs.json")
    rows = []
    for sname, obs in sets.items():
        s = detection_scatter(obs)
        for m in MODELS:
            try:
                r = calibrate(obs, m, force=True)
            except InputError as e:
                rows.append([sname, f"{s:.3f}", m, "–", "–", "–", f"error: {str(e)[:60]}"])
                continue
            pc = r.rms_px / np.sqrt(2)
            rows.append([sname, f"{s:.3f}", m, f"{pc:.4f}", f"{pc / s:.2f}",
                         f"{r.n_outliers}/{obs.n_points}",
                         "refused: " + r.fit_failure if r.fit_failure else "accepted"
                         + (f" (undetermined: {', '.join(r.undetermined)})" if r.undetermined else "")])
            print(rows[-1], flush=True)
    t1 = table(["set", "scatter px", "model", "RMS/coord px", "ratio", "lost", "verdict"], rows)
    obs = sets["OpenCV left (13)"]
    sel = select_model(obs, ["pinhole", "rational"], k=4)
    srows = [[t["model"], t["n_params"], f"{t['cv_rms_px']:.5f}",
              ", ".join(f"{x:.5f}" for x in t["fold_mse"]), f"{t['excess_mse_px2']:.2e}",
              f"{t['se_best_mse_px2']:.2e}"] for t in sel["table"]]
    t2 = table(["model", "params", "held-out RMS px", "fold MSE px²", "excess MSE", "1 SE (best)"], srows)
    a = calibrate(obs, "pinhole").model
    b = calibrate(obs, "rational").model
    dist, q, sig, nsig = disagreement(a, b)
    text = (f"{t1}\n\nOpenCV left (13 views), `--model auto` between pinhole and rational "
            f"(4 folds): chosen **{sel['model']}**, as good as the best: {sel['as_good']}.\n\n{t2}\n\n"
            f"Largest disagreement (in σ) of the two full fits over a 25×25 pixel grid: {dist:.1f} px at "
            f"({q[0]:.0f}, {q[1]:.0f}), combined projection σ {sig:.1f} px ({nsig:.1f} σ): "
            + ("beyond" if nsig > DISAGREE_SIGMA else "within")
            + f" the {DISAGREE_SIGMA:.0f} σ warning limit."
            + ("" if not sel["warnings"] else "\n\nWarnings: " + "; ".join(sel["warnings"])))
    write_section("honest", "Honest results: broken-fit margins and model selection (bench_honest)",
                  text, "PYTHONPATH=src python benchmarks/bench_honest.py")


if __name__ == "__main__":
    main()
