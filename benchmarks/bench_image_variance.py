"""The residual covariance of covariance-weighted calibrations decomposed by variance components
(issue 11; :mod:`raycal.calibrate.image_variance`): per camera and model, on the nominal board,
the shares of the detector's covariances (as given), a per-corner excess, the board-point error
and an image-fixed field (REML, its support profiled), whether the field is switched on, and
σ̂0 of the calibration with and without it in the stochastic model. On the repository subset
(tests/data/real) and the full sets.

    RAYCAL_DATA=/path/to/shared/data PYTHONPATH=src python benchmarks/bench_image_variance.py [--subset-only]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import table, write_section  # noqa: E402
from bench_target_variance import DATA, SUBSET, _obs  # noqa: E402
from raycal.analysis.model_error import model_error  # noqa: E402
from raycal.calibrate import calibrate  # noqa: E402
from raycal.calibrate.image_variance import image_fixed_component  # noqa: E402
from raycal.errors import InputError  # noqa: E402

CASES = {"MiniOmni": ["scaramuzza", "scaramuzza+ff"], "Fisheye2": ["kannala-brandt"],
         "opencv-left": ["pinhole"]}


def _s(c, unit=""):
    if c is None or c.get("sigma") is None:
        return "–"
    sd = f" ± {c['sigma_sd']:.3f}" if c.get("sigma_sd") else ""
    return f"{c['sigma']:.3f}{sd} ({100 * c['share']:.0f} %)"


def row(label, root, camera, model):
    obs = _obs(root, camera)
    res = calibrate(obs, model, target_sigma=0.0, force=True)
    try:
        me = model_error(res)
    except InputError as e:           # a test without power (the fit absorbs the offsets)
        me = {"verdict": "untestable", "p_value": float("nan"), "why": str(e)}
    t0 = time.perf_counter()
    rep = image_fixed_component(res)
    dt = time.perf_counter() - t0
    d = rep["decomposition"]
    sm = rep["smooth"]
    state = "on" if rep["determined"] else "off"
    img = (f"{rep['sigma_px']:.3f} ± {rep['sigma_sd_px'] or 0:.3f} at ℓ {rep['length_px']:.1f} "
           f"(p = {rep['p_value']:.2g})" if "p_value" in rep else "–")
    print(label, camera, model, rep.get("sigma0"), state, flush=True)
    return [label, camera, model, str(len(obs.views)), f"{res.sigma0:.2f}",
            f"{me['verdict']} (p = {me['p_value']:.2g})", f"{rep['spacing_px']:.1f}",
            f"{100 * d['detector']['share']:.1f} %", _s(d["excess"]), _s(d["board"]),
            _s(d.get("smooth_shared")), _s(d.get("smooth_per_view")),
            f"{sm['length_px']:.0f}" if sm["in_decomposition"] else "–",
            img, state, f"{rep['sigma0_without']:.2f}", f"{rep['sigma0']:.2f}", f"{dt:.0f}"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--subset-only", action="store_true")
    ap.add_argument("--cameras", default=",".join(CASES))
    a = ap.parse_args()
    rows = []
    for label, root in (("subset", SUBSET),) + (() if a.subset_only else (("full", DATA),)):
        for cam in a.cameras.split(","):
            for m in CASES[cam]:
                rows.append(row(label, root, cam, m))
    head = ["data", "camera", "model", "views", "σ̂0 nominal", "model-error test", "spacing px",
            "detector share", "excess σ px", "board σ mm", "smooth shared σ px",
            "smooth per-view σ px", "smooth ℓ px", "image-fixed σ px (≤ 1 spacing)", "field",
            "σ̂0 det.+board", "σ̂0 reported", "s"]
    text = table(head, rows) + NOTE
    print(text)
    write_section("image_variance", "Residual variance components and the image-fixed field "
                  "(bench_image_variance, issue 11)", text)


NOTE = """
Calibrations weighted by the detector's covariances on the nominal board (`target_sigma=0`,
`force=True`), linearised at their solution; the residual covariance decomposed by REML
(`calibrate/image_variance.py`) into the detector's covariances *as given* (coefficient 1), a
white per-corner *excess* `σ_e² I`, the *board*-point error `σ_X² J_X J_Xᵀ`, and — where the
likelihood-ratio test (χ², 3 dof, p < 0.001) keeps them — two *smooth* components at 2 or 4
corner spacings (the better): a field *shared* by all views (what a camera model that does not
fit leaves) and one of its own *per view* (board warp, corner errors correlated between
neighbours). Each as σ ± its standard deviation (share of the expected weighted square sum);
*detector share* = the detector covariances' part (1/σ̂0² when nothing else). *image-fixed σ*:
the field shared by the views within one corner spacing (Wendland support ℓ profiled over
1/8 … 1 spacing, beside the other components), its likelihood-ratio p against none (χ², 2 dof);
*field* on where p < 0.001. *σ̂0 det.+board*: the generalised least-squares variance factor
with the detector's covariances and the board's σ only (the excess and the smooth components
are what it is to show); *σ̂0 reported*: with the image-fixed field where it is on (what
`calibrate --image-fixed` reports then; where the field is off `calibrate` keeps the fit's own
σ̂0 untouched), else the same; *s*: the decomposition's wall time (one BLAS thread, shared
machine; 8 dense REML fits of ≈ 2300 observations for the full MiniOmni set).
"""


if __name__ == "__main__":
    main()
