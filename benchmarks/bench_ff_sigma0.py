"""σ̂0 of a covariance-weighted calibration with a model that passes the model-error test (issue
11): per camera and model, the model-error verdict (:func:`raycal.analysis.model_error.model_error`,
α = 5 %), the fit's own σ̂0 (``X+ff``: its weighted residuals over its effective redundancy,
:mod:`raycal.calibrate.freefunction.redundancy`; the base's σ̂0 beside it), the field's effective
parameters and the wall time. On the repository subset (tests/data/real) and the full sets.

    RAYCAL_DATA=/path/to/shared/data PYTHONPATH=src python benchmarks/bench_ff_sigma0.py [--subset-only] [--surface]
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
from raycal.errors import InputError  # noqa: E402

CASES = {"MiniOmni": ["scaramuzza", "scaramuzza+ff"], "opencv-left": ["pinhole", "pinhole+ff"],
         "Fisheye2": ["kannala-brandt", "kannala-brandt+ff"]}


def row(label, root, camera, model, image_fixed=False):
    obs = _obs(root, camera)
    t0 = time.perf_counter()
    res = calibrate(obs, model, force=True, image_fixed=image_fixed)
    dt = time.perf_counter() - t0
    try:
        me = model_error(res)
    except InputError as e:           # a test without power (the fit absorbs the offsets)
        me = {"verdict": "untestable", "p_value": float("nan"), "why": str(e)}
    own = res.info.get("free_function", {}).get("sigma0") or {}
    md = res.model.metadata
    ts = md.get("target_sigma_mm") or md.get("base_target_sigma_mm") or {}
    gate = res.info.get("free_function_gate")
    print(label, camera, model, res.sigma0, me["p_value"], flush=True)
    return [label, camera, model, str(len(obs.views)), f"{res.rms_px:.4f}",
            f"{me['verdict']} (p = {me['p_value']:.2g})", f"{res.sigma0:.2f}",
            f"{md['base_sigma0']:.2f}" if "base_sigma0" in md else "–",
            f"{own['field_effective_params']:.1f}" if "field_effective_params" in own else "–",
            f"{own['redundancy']:.0f}" if "redundancy" in own else str(md.get("redundancy", "–")),
            (f"{ts['value']:.3f}" if ts.get("estimated") else "not estimated")
            + (" (base)" if "base_target_sigma_mm" in md else ""),
            _field(res, gate)] + ([_image_fixed(md)] if image_fixed else []) + [f"{dt:.1f}"]


def _image_fixed(md):
    """The image-fixed field (``--image-fixed``): on with its σ and support, else why not."""
    r = md.get("image_fixed") or {}
    if r.get("determined"):
        return (f"on: {r['sigma_px']:.3f} ± {r['sigma_sd_px'] or float('nan'):.3f} px, ℓ {r['length_px']:.1f} px "
                f"(σ̂0 without {md['sigma0_without_image_fixed']:.2f})")
    if "p_value" in r:
        sm = " (smooth shared error in the decomposition)" if r["smooth"]["in_decomposition"] else ""
        return f"off: p = {r['p_value']:.2g} at ℓ {r['length_px']:.1f} px{sm}"
    return "off: " + r.get("reason", "–")


def _field(res, gate):
    """What the refinement did: no field where the base fits (the gate), a zero field where the
    held-out views were not improved, else the field applied."""
    if gate is None:
        return "–"
    if not gate["applied"]:
        return "none (base fits)"
    method = res.model.metadata.get("free_function", {}).get("field", "")
    return "zero (held-out views not improved)" if method.startswith("zero") else "applied"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--subset-only", action="store_true")
    ap.add_argument("--surface", action="store_true", help="also --model surface on the MiniOmni subset (minutes)")
    ap.add_argument("--cameras", default=",".join(CASES))
    ap.add_argument("--section", default="ff_sigma0", help="BENCHMARKS.md section to write")
    ap.add_argument("--image-fixed", action="store_true", help="calibrate with image_fixed=True "
                    "(the image-fixed field as a variance component, calibrate/image_variance.py)")
    ap.add_argument("--models", default="", help="only these models (comma list; default: every "
                    "model of each camera) — e.g. the plain ones, the +ff rows unchanged")
    a = ap.parse_args()
    only = set(filter(None, a.models.split(",")))
    rows = []
    for label, root in (("subset", SUBSET),) + (() if a.subset_only else (("full", DATA),)):
        for cam in a.cameras.split(","):
            extra = ["surface"] if a.surface and cam == "MiniOmni" and label == "subset" else []
            for m in CASES[cam] + extra:
                if not only or m in only:
                    rows.append(row(label, root, cam, m, a.image_fixed))
    head = ["data", "camera", "model", "views", "RMS px", "model-error test", "σ̂0", "base σ̂0",
            "field eff. params", "redundancy", "target σ mm", "field"] + (
                ["image-fixed field"] if a.image_fixed else []) + ["s"]
    text = table(head, rows) + NOTE + (IMAGE_FIXED_NOTE if a.image_fixed else "")
    print(text)
    title = ("σ̂0 with a model that fits: the free-function layer's own σ̂0 (bench_ff_sigma0, "
             "issue 11)")
    write_section(a.section, title + ("" if a.section == "ff_sigma0" else f" — {a.section}"), text)


NOTE = """
Calibrations weighted by the detector's covariances (`cov_px`), defaults otherwise (`--warp auto`,
target σ estimated where the residuals repeat by point id). *model-error test*: the verdict at
α = 5 % (`calibrate --json` `model_error`); *σ̂0*: the fit's own — for `X+ff` its weighted
residuals (nominal or warped board: the refinement does not adjust target points) over its
effective redundancy `tr((I − H)²)`, the field's RBFs counted between 0 and 1 under their ridge
prior (`calibrate/freefunction/redundancy.py`); *base σ̂0*: the base model's (what `X+ff`
reported before); *target σ*: estimated by variance components (the `X+ff` base keeps the
nominal or warped board, the board the refinement fits); *field*: the model-error gate's and
the held-out check's decision. The model-error test of a fit with estimated target points (the
plain models' default) is of that fit's own target-point adjustment: residuals of the corrected
points, the corrections as unknowns with their priors (`analysis/model_error.py`).
"""

IMAGE_FIXED_NOTE = """*image-fixed field* (`--image-fixed`, `calibrate/image_variance.py`): the field shared by the views within one corner spacing, on where the REML likelihood-ratio test keeps it (p < 0.001) — then *σ̂0* is the generalised one with it in the stochastic model (the fit's own in brackets), the fit itself unchanged; off, σ̂0 is the fit's own. The decomposition behind it: section image_variance.
"""


if __name__ == "__main__":
    main()
