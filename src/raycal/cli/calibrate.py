"""``raycal calibrate OBS.json --model NAME -o MODEL.json``: calibrate a camera model."""
from __future__ import annotations

import sys

HELP = "calibrate a camera model from an observation file (robust, with uncertainty)"


def add_arguments(p):
    p.add_argument("observations", metavar="OBS.json", help="observation file (raycal-observations/1)")
    p.add_argument("--model", required=True, metavar="NAME",
                   help="model name (pinhole, rational, kannala-brandt, mei, double-sphere, "
                        "scaramuzza, ...; NAME+ff adds the free-function refinement; 'auto' picks "
                        "the model with the lowest k-fold held-out error; 'surface' calibrates the "
                        "generic surface model: --config control=30x24, spacing=28, "
                        "central=auto|true|false, init=mei,kannala-brandt)")
    p.add_argument("-o", "--output", required=True, metavar="MODEL.json", help="model file to write")
    p.add_argument("--fix", default="", metavar="P1,P2",
                   help="comma-separated parameter names held at their initial values")
    p.add_argument("--loss", default="huber", choices=("huber", "cauchy", "linear"),
                   help="robust loss (default huber)")
    p.add_argument("--no-reject", action="store_true", help="keep every point (no outlier rejection)")
    p.add_argument("--folds", type=int, default=4, help="--model auto: number of cross-validation folds")
    p.add_argument("--config", action="append", default=[], metavar="KEY=VALUE",
                   help="model setting, e.g. --config degree=6 for scaramuzza (repeatable; JSON values)")
    p.add_argument("--uncertainty-plot", metavar="PNG", help="also write a projection-uncertainty map")


def run(args) -> dict:
    from .. import observations
    from ..calibrate import calibrate
    from ..io.modelfile import save
    obs = observations.load(args.observations)
    name = args.model
    extra = {}
    if name == "auto":
        from ..analysis.select import select_model
        sel = select_model(obs, k=args.folds, log=lambda s: print(s, file=sys.stderr))
        name = sel["model"]
        extra["selection"] = sel["table"]
    fixed = tuple(s.strip() for s in args.fix.split(",") if s.strip())
    config = {}
    for kv in args.config:
        import json
        from ..errors import InputError
        if "=" not in kv:
            raise InputError(f"--config {kv!r}: expected KEY=VALUE, e.g. degree=6")
        k, v = kv.split("=", 1)
        try:
            config[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            config[k.strip()] = v
    try:
        res = calibrate(obs, name, fixed=fixed, config=config or None, loss=args.loss,
                        reject=not args.no_reject)
    except (TypeError, KeyError) as e:
        from ..errors import InputError
        raise InputError(f"--config {config}: not valid for model {name!r} ({e})") from None
    save(res.model, args.output)
    if args.uncertainty_plot and res.model.covariance is not None:
        from ..analysis.uncertainty import plot_uncertainty
        plot_uncertainty(res.model, args.uncertainty_plot, observations=obs)
    out = res.to_json()
    out["model"] = res.model.kind if not name.endswith("+ff") else name
    if not args.json:
        out["_summary"] = res.summary()
    return out


def format_text(r):
    print(r.get("_summary", ""))
