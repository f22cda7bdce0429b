"""``raycal compare A.json B.json [--distance M]``: ray-by-ray difference of two model files
(CONVENTIONS.md §3; the mathematics is :mod:`raycal.analysis.compare`)."""
from __future__ import annotations

HELP = "compare two camera models over a dense pixel grid (ray angle, distance, reprojection)"
#: shown at the end of --help
EXAMPLE = """raycal compare sim/truth.json kb.json --distance 5"""


def add_arguments(p):
    p.add_argument("a", help="model file A (the reference; points are taken along its rays)")
    p.add_argument("b", help="model file B")
    p.add_argument("--distance", type=float, default=10.0, help="metres along A's ray (default 10)")
    p.add_argument("--grid", type=int, default=128, help="grid points along the longer image side")
    p.add_argument("--align", choices=("none", "rotation", "rigid"), default="none",
                   help="move B's rays onto A's first: the best rotation (a generic model's "
                        "frame is a gauge), or rotation and translation (non-central); "
                        "reported under 'align' (default none: each model's own frame)")


def run(args) -> dict:
    import math

    from ..analysis.compare import compare
    from ..errors import InputError
    from ..io.modelfile import load
    if not math.isfinite(args.distance) or args.distance <= 0:
        raise InputError("--distance must be a positive number of metres")
    if args.grid < 2:
        raise InputError("--grid must be at least 2")
    r = compare(load(args.a), load(args.b), args.distance, args.grid, align=args.align)
    # JSON has no NaN: a model that cannot reproject any point reports null
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()}


def format_text(r):
    print(f"{r['pixels']} pixels valid in both models")
    print(f"  ray angle     mean {r['mean_deg']:.6g}°  std {r['std_deg']:.3g}°  p95 {r['p95_deg']:.3g}°  max {r['max_deg']:.3g}°")
    print(f"  ray distance  mean {r['mean_mm']:.6g} mm  max {r['max_mm']:.3g} mm  (at {r['distance_m']:g} m)")
    if r["mean_px"] is not None:
        print(f"  reprojection  mean {r['mean_px']:.6g} px  max {r['max_px']:.3g} px")
    a = r.get("align")
    if a:
        t_mm = 1000.0 * sum(x * x for x in a["t_m"]) ** 0.5
        print(f"  B moved onto A ({a['kind']}): rotation {a['rotation_deg']:.4g}°, "
              f"translation {t_mm:.4g} mm")
