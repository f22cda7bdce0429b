"""``raycal calibrate OBS.json --model NAME -o MODEL.json``: calibrate a camera model."""
from __future__ import annotations

import math
import sys

HELP = "calibrate a camera model from an observation file (robust, with uncertainty)"
#: shown at the end of --help
EXAMPLE = """raycal calibrate obs.json --model kannala-brandt -o kb.json
raycal calibrate obs.json --model auto --json -o best.json
raycal calibrate obs.json --model pinhole --fix k3 --loss linear --no-reject -o plain.json"""


def add_arguments(p):
    p.add_argument("observations", metavar="OBS.json", help="observation file (raycal-observations/1)")
    p.add_argument("--model", required=True, metavar="NAME",
                   help="model name (pinhole, rational, kannala-brandt, mei, double-sphere, "
                        "scaramuzza, ...; NAME+ff adds the free-function refinement; 'auto' picks "
                        "the model with the lowest k-fold held-out error; 'surface' calibrates the "
                        "generic surface model: --config control=30x24, spacing=28, "
                        "central=auto|true|false, init=mei,kannala-brandt, mirror=true for a "
                        "camera behind a mirror, axial=auto|true|false; method=thesis runs the thesis's "
                        "pipeline: d_d=28, ray_step=6, frame=start|plane)")
    p.add_argument("-o", "--output", required=True, metavar="MODEL.json", help="model file to write")
    p.add_argument("--fix", default="", metavar="P1,P2",
                   help="comma-separated parameter names held at their initial values")
    p.add_argument("--loss", default="huber", choices=("huber", "cauchy", "linear"),
                   help="robust loss (default huber)")
    p.add_argument("--no-reject", action="store_true", help="keep every point (no outlier rejection)")
    p.add_argument("--folds", type=int, default=4,
                   help="--model auto: number of cross-validation folds (≥ 2)")
    p.add_argument("--force", action="store_true",
                   help="write the model even if the fit is clearly broken (too many points "
                        "rejected, RMS far above the corners' scatter); its metadata records why")
    p.add_argument("--config", action="append", default=[], metavar="KEY=VALUE",
                   help="model setting, e.g. --config degree=6 for scaramuzza (repeatable; JSON values)")
    p.add_argument("--warp", default="auto", choices=("none", "paraboloid", "auto"),
                   help="board warp per planar target (mrcal's paraboloid, sag in mm): auto (default) "
                        "keeps it where the data determine it and flatness is rejected at p < 0.001")
    p.add_argument("--flex", default="none", choices=("none", "quadratic", "cubic", "auto"),
                   help="the board's own out-of-plane shape in each view (per-view flex, "
                        "coefficients in mm): auto keeps the degree an F test keeps at p < 0.001; "
                        "none (default) takes the board as rigid between views")
    p.add_argument("--target-sigma", type=float, default=None, metavar="MM",
                   help="σ of every target point coordinate to model (mm; default: what the "
                        "observation file's targets state as point_sigma/point_cov, else estimated "
                        "from the data where the residuals repeat at the same board point; 0: none)")
    p.add_argument("--image-fixed", action="store_true",
                   help="estimate an error fixed in the image and shared by the views (a mirror's "
                        "or lens's surface error) as a variance component beside the detector's "
                        "cov_px; in sigma0 and the covariance where the data determine it")
    p.add_argument("--per-view-test", action="store_true",
                   help="the model-error test with a per-view smooth error (corners of a view "
                        "correlated between neighbours) in its stochastic model where the data "
                        "keep it (GLS; cov_px data; not with --flex)")
    p.add_argument("--uncertainty-plot", metavar="PNG", help="also write a projection-uncertainty map")
    p.add_argument("--no-snooping", action="store_true",
                   help="skip the data snooping (Baarda/Pope tests of the standardised residuals) "
                        "after the robust stage; the rejected points and views, with their test "
                        "values, go to MODEL.rejected.json beside the model")


def rejected_path(output):
    """The file beside the model listing the rejected points and views: ``MODEL.rejected.json``."""
    from pathlib import Path
    p = Path(output)
    return p.with_name((p.stem if p.suffix == ".json" else p.name) + ".rejected.json")


def parse_config(args) -> dict:
    """``--config KEY=VALUE`` settings (JSON values, else strings), validated against the model
    before any work is done (:func:`raycal.models.config.validate_config`)."""
    import json

    from ..errors import InputError
    from ..models import registry
    from ..models.config import validate_config
    config = {}
    for kv in args.config:
        if "=" not in kv:
            raise InputError(f"--config {kv!r}: expected KEY=VALUE, e.g. degree=6")
        k, v = kv.split("=", 1)
        try:
            config[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            config[k.strip()] = v
    if config:
        if args.model == "auto":
            raise InputError("--config sets one model's settings; give --model NAME with it, not auto")
        base = args.model.removesuffix("+ff")
        if base == "surface":      # the surface pipeline's own settings (control, spacing, …)
            from ..calibrate.surface import parse_config as surface_settings
            surface_settings(config)
        else:
            validate_config(registry.get(base), config)
    return config


def run(args) -> dict:
    from .. import observations
    from ..calibrate import calibrate
    from ..io.modelfile import save
    from .outputs import check_distinct, check_output_file, require_module
    check_output_file("-o", args.output, [args.observations])
    check_output_file("-o (rejected points)", rejected_path(args.output), [args.observations])
    if args.uncertainty_plot:
        check_output_file("--uncertainty-plot", args.uncertainty_plot, [args.observations])
        check_distinct(("-o", args.output), ("--uncertainty-plot", args.uncertainty_plot))
        require_module("matplotlib", "--uncertainty-plot")
    config = parse_config(args)
    from ..errors import InputError
    if args.model == "auto" and args.folds < 2:
        raise InputError(f"--folds {args.folds}: --model auto needs at least 2 cross-validation folds")
    if args.target_sigma is not None and not (math.isfinite(args.target_sigma)
                                              and args.target_sigma >= 0):
        raise InputError("--target-sigma must be a non-negative number of millimetres")
    if args.per_view_test and args.flex != "none":
        raise InputError("--per-view-test linearises on the nominal board: it takes the per-view "
                         "error that --flex models; drop one of them")
    obs = observations.load(args.observations)
    if args.per_view_test and any(v.cov_px is None for v in obs.views):
        raise InputError(f"--per-view-test: {args.observations} has views without cov_px; the "
                         "per-view component is estimated beside known pixel covariances only")
    name = args.model
    extra = {}
    if name == "auto":
        from ..analysis.select import select_model
        from ..progress import write
        sel = select_model(obs, k=args.folds, log=write)
        name = sel["model"]
        extra["selection"] = {"table": [{k: (None if isinstance(v, float) and not math.isfinite(v)
                                             else v) for k, v in t.items() if k != "fold_mse"}
                                        for t in sel["table"]],
                              "as_good": sel["as_good"], "warnings": sel["warnings"]}
    fixed = tuple(s.strip() for s in args.fix.split(",") if s.strip())
    res = calibrate(obs, name, fixed=fixed, config=config or None, loss=args.loss,
                    reject=not args.no_reject, force=args.force, warp=args.warp,
                    target_sigma=None if args.target_sigma is None else 1e-3 * args.target_sigma,
                    snooping=not args.no_snooping, image_fixed=args.image_fixed,
                    flex=args.flex)
    save(res.model, args.output)
    from ..calibrate.snooping import rejected_file
    from ..io.atomic import atomic_write_text
    import json
    atomic_write_text(rejected_path(args.output),
                      json.dumps(rejected_file(res, args.observations), indent=1, allow_nan=False) + "\n")
    if args.uncertainty_plot and res.model.covariance is not None:
        from ..analysis.uncertainty import plot_uncertainty
        plot_uncertainty(res.model, args.uncertainty_plot, observations=obs)
    out = res.to_json()
    out["model"] = res.model.kind if not name.endswith("+ff") else name
    out["warp"] = res.model.metadata.get("warp", {})
    if res.model.metadata.get("flex") is not None:
        out["flex"] = res.model.metadata["flex"]
    if res.model.metadata.get("target_points") is not None:
        out["target_points"] = res.model.metadata["target_points"]
    if res.model.metadata.get("target_sigma_mm") is not None:
        out["target_sigma_mm"] = res.model.metadata["target_sigma_mm"]
    if "image_fixed" in res.model.metadata:
        out["image_fixed"] = res.model.metadata["image_fixed"]
    from ..analysis.model_error import model_error
    try:
        out["model_error"] = model_error(res, per_view=args.per_view_test)
    except InputError:             # too few points over the image to test: null, not a failure
        out["model_error"] = None
    out["snooping"] = res.info.get("snooping")
    out.update(extra)
    ff = _free_function_summary(res)
    if "free_function_gate" in res.info:      # X+ff: the model-error test before / after the field
        ff = dict(ff or {}, gate=res.info["free_function_gate"])
    if ff is not None:
        out["free_function"] = ff
    if res.fit_failure:
        print(f"raycal calibrate: warning: broken fit written because of --force: {res.fit_failure}",
              file=sys.stderr)
    if res.info.get("domain_warning"):
        print("raycal calibrate: warning: " + res.info["domain_warning"], file=sys.stderr)
    if res.undetermined:
        print("raycal calibrate: warning: the data do not determine "
              + ", ".join(res.undetermined) + " (σ = inf in the model file)", file=sys.stderr)
    if not args.json:
        out["_summary"] = res.summary()
    return out


def _free_function_summary(res) -> dict | None:
    """What the ``+ff`` refinement changed: RMS before/after and whether its distortion field was
    kept (it is replaced by zero when it does not improve whole held-out views)."""
    info = res.info.get("free_function")
    if not info:
        return None
    passes = info.get("passes") or [{}]
    method = str(passes[-1].get("method", ""))
    cv = (info.get("cv_views") or [{}])[-1]
    num = lambda x: float(x) if x is not None and math.isfinite(float(x)) else None  # noqa: E731
    return {"rms_before_px": num(info.get("base_rms_px")), "rms_after_px": num(res.rms_px),
            "field": "rejected" if method.startswith("zero") else "kept", "method": method,
            "held_out_with_field_px": num(cv.get("with_field_rms_px")),
            "held_out_without_field_px": num(cv.get("without_rms_px"))}


def format_text(r):
    print(r.get("_summary", ""))
    ff = r.get("free_function")
    if ff:
        fmt = lambda x: "n/a" if x is None else f"{x:.4f}"  # noqa: E731
        held = ""
        if ff["held_out_with_field_px"] is not None:
            held = (f" (held-out views {fmt(ff['held_out_with_field_px'])} px with the field, "
                    f"{fmt(ff['held_out_without_field_px'])} px without)")
        elif ff["field"] == "kept":
            held = " (not checked on held-out views: too few views for it)"
        verdict = ("field kept" if ff["field"] == "kept" else
                   "field rejected: it did not improve held-out views, the tables are zero")
        print(f"free-function refinement: RMS {fmt(ff['rms_before_px'])} -> "
              f"{fmt(ff['rms_after_px'])} px; {verdict}{held}")
    for t, w in (r.get("warp") or {}).items():
        if w.get("estimated"):
            sx, sy = w["sigma_mm"]
            print(f"board warp {t}: sag {w['sag_mm'][0]:.3f} ± {sx if sx is not None else float('inf'):.3f} mm "
                  f"(x), {w['sag_mm'][1]:.3f} ± {sy if sy is not None else float('inf'):.3f} mm (y)")
        else:
            print(f"board warp {t}: flat (not significant, p = {w['p_value']:.3g})")
    ts = r.get("target_sigma_mm")
    if ts and ts.get("estimated"):
        print(f"target points: σ {ts['value']:.3f} ± {ts['sigma']:.3f} mm estimated (their "
              f"residuals repeat in every view, F = {ts['F']:.3g}); σ̂0 {ts['sigma0']:.3g}, "
              f"pixels alone {ts['sigma0_px_group']:.3g}")
    me = r.get("model_error")
    if me:
        gls = " (per-view component in the stochastic model)" if me.get("method") == "gls-F" else ""
        print(f"model-error test{gls}: {me['verdict']} (p = {me['p_value']:.3g}); the model leaves about "
              f"{me['systematic_px']:.3f} px of systematic error over {me['cells']} image cells")
    sn = r.get("snooping")
    if sn:
        print(f"data snooping ({sn['test']}, α = {sn['alpha']:g}, critical {sn['critical']:.2f}): "
              f"{sn['rejected_points']} points and {sn['rejected_views']} views rejected")
