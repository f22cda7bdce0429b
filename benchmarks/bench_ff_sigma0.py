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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import table, write_section  # noqa: E402
from bench_target_variance import DATA, SUBSET, _obs  # noqa: E402
from raycal.analysis.model_error import model_error  # noqa: E402
from raycal.calibrate import calibrate  # noqa: E402
from raycal.errors import InputError  # noqa: E402

CASES = {"MiniOmni": ["scaramuzza", "scaramuzza+ff"], "opencv-left": ["pinhole", "pinhole+ff"],
         "Fisheye2": ["kannala-brandt", "kannala-brandt+ff"]}


def row(label, root, camera, model, image_fixed=False, flex="none", per_view=False):
    obs = _obs(root, camera)
    t0 = time.perf_counter()
    fl = "none" if model.endswith("+ff") else flex     # the +ff refinement takes no flex
    res = calibrate(obs, model, force=True, image_fixed=image_fixed, flex=fl)
    dt = time.perf_counter() - t0
    try:
        me = model_error(res)
    except InputError as e:           # a test without power (the fit absorbs the offsets)
        me = {"verdict": "untestable", "p_value": float("nan"), "why": str(e)}
    extra = []
    if flex != "none":
        extra.append(_flex(res.model.metadata.get("flex")))
    if per_view:
        t1 = time.perf_counter()
        try:
            g = model_error(res, per_view=True)
            pv = g["per_view"]
            extra += [f"{g['verdict']} (p = {g['p_value']:.2g})", f"{g['sigma0']:.2f}",
                      (f"{pv['per_view_sigma_px']:.3f} ± {pv['per_view_sigma_sd_px'] or float('nan'):.3f}"
                       f" at ℓ {pv['length_px']:.0f} ({'in' if pv['in_model'] else 'out'}, "
                       f"p = {pv['p_value']:.2g})"),
                      f"{pv['shared_sigma_px']:.3f}", f"{pv['excess_sigma_px']:.3f}",
                      f"{time.perf_counter() - t1:.0f}"]
            print("  gls", g["verdict"], g["p_value"], g["sigma0"], pv, flush=True)
        except InputError as e:
            extra += [f"untestable: {e}"] + ["–"] * 5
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
            _field(res, gate)] + ([_image_fixed(md)] if image_fixed else []) + extra + [f"{dt:.1f}"]


def _flex(r):
    """The per-view flex (``--flex``): its degree and the F tests, the views' RMS displacement."""
    if not r:
        return "–"
    tests = ", ".join(f"deg {t['degree']}: p = {t['p_value']:.2g}" for t in r.get("tests", []))
    if not r.get("estimated"):
        return f"off ({tests or r.get('reason', '')})"
    rms = [v["rms_mm"] for v in r["views"].values()]
    return (f"degree {r['degree']} ({tests}); RMS {np.median(rms):.3f} mm median, "
            f"{max(rms):.3f} max")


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
    ap.add_argument("--add-models", default="", help="models to add to every camera's list "
                    "(comma list), e.g. rational")
    ap.add_argument("--flex", default="none", help="calibrate with this per-view flex "
                    "(calibrate/flex.py; none|quadratic|cubic|auto; not for the +ff rows)")
    ap.add_argument("--per-view", action="store_true", help="also the model-error test with "
                    "the per-view smooth component in its stochastic model (calibrate/view_variance.py)")
    a = ap.parse_args()
    only = set(filter(None, a.models.split(",")))
    rows = []
    for label, root in (("subset", SUBSET),) + (() if a.subset_only else (("full", DATA),)):
        for cam in a.cameras.split(","):
            extra = ["surface"] if a.surface and cam == "MiniOmni" and label == "subset" else []
            added = [m for m in a.add_models.split(",") if m and m not in CASES[cam]]
            for m in CASES[cam] + added + extra:
                if not only or m in only:
                    rows.append(row(label, root, cam, m, a.image_fixed, a.flex, a.per_view))
    head = ["data", "camera", "model", "views", "RMS px", "model-error test", "σ̂0", "base σ̂0",
            "field eff. params", "redundancy", "target σ mm", "field"] + (
                ["image-fixed field"] if a.image_fixed else []) + (
                ["per-view flex"] if a.flex != "none" else []) + (
                ["GLS test (per-view component)", "GLS σ̂0", "per-view σ px", "shared σ px",
                 "excess σ px", "GLS s"] if a.per_view else []) + ["s"]
    text = table(head, rows) + NOTE + (IMAGE_FIXED_NOTE if a.image_fixed else "") + (
        FLEX_NOTE if a.flex != "none" or a.per_view else "")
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

FLEX_NOTE = """*per-view flex* (`--flex`, `calibrate/flex.py`): the board's out-of-plane shape per view (quadratic: 3, cubic: 7 coefficients per view), the degree an F test keeps at p < 0.001, its coefficients among the unknowns of the fit and of the model-error test; the `+ff` rows take no flex. *GLS test* (`model_error(per_view=True)`, `calibrate/view_variance.py`): the model-error test with a per-view smooth component (Wendland field within ℓ between corners of the same view, ℓ 2/4/8 corner spacings) in its stochastic model where the likelihood-ratio test keeps it (p < 0.001), estimated by REML beside a field shared by the views, a white excess and the board's σ (the shared field and the excess stay out of the test's model: they are what it is to show); *GLS σ̂0* with the detector's covariances, the board's σ and the per-view component; *per-view / shared / excess σ*: the REML decomposition.
"""


if __name__ == "__main__":
    main()
