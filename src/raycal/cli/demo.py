"""``raycal demo``: simulate a camera, render and detect its board, calibrate several models,
compare them with the ground truth and on held-out views."""
from __future__ import annotations

import sys
import time

HELP = "the whole job on a simulated camera: render, detect, calibrate models, compare with truth"
#: shown at the end of --help
EXAMPLE = """raycal demo --synthetic --models pinhole,kannala-brandt"""

DEFAULT_MODELS = "pinhole,kannala-brandt,mei,double-sphere,scaramuzza"


def add_arguments(p):
    p.add_argument("--preset", default="thesis-fisheye190",
                   help="simulated camera (raycal simulate presets; default thesis-fisheye190)")
    p.add_argument("--models", default=DEFAULT_MODELS, help=f"comma-separated (default {DEFAULT_MODELS})")
    p.add_argument("--views", type=int, default=8, help="board views (default 8; 1 in 4 held out)")
    p.add_argument("--synthetic", action="store_true",
                   help="skip rendering and detection: project the corners and add noise (fast)")
    p.add_argument("--noise", type=float, default=0.1, help="--synthetic: corner noise σ in px")
    p.add_argument("--seed", type=int, default=0)


def _log(s):
    print(s, file=sys.stderr, flush=True)


def _observations(cam, args):
    """Board views: rendered images + raycal detection, or projected corners with noise."""
    import numpy as np
    from ..calibrate.synthetic import simulate_views
    from ..observations import Observations, View
    obs, poses = simulate_views(cam, n_views=args.views, cols=9, rows=6, spacing=0.04,
                                distance=(0.3, 0.7), max_tilt_deg=40, sigma_px=args.noise,
                                seed=args.seed, min_points=30)
    if args.synthetic:
        return obs, "projected corners + Gaussian noise"
    try:
        from ..detect import detect_image
        from ..sim.lattice import RayLattice
        from ..sim.render import render_target
    except ImportError:
        return obs, "projected corners + Gaussian noise (rendering/detection not available)"
    tgt = obs.targets["board"]
    views = []
    rays = RayLattice(cam, 2)          # the camera's back-projections, once for all views
    for k, p in enumerate(poses):
        rr = render_target(cam, tgt, p[:3], p[3:], supersample=2, blur_sigma=0.8, noise_sigma=1.5,
                           seed=args.seed + k, rays=rays)
        det = detect_image(rr.image, tgt)
        if det is None or det.n < 12:
            _log(f"view {k}: board not detected")
            continue
        views.append(View(f"render{k:02d}.png", "board", np.asarray(det.ids), np.asarray(det.pixels, float),
                          None))
        _log(f"view {k}: {det.n} corners detected")
    return Observations(cam.image_size, {"board": tgt}, views, "m", "raycal demo"), \
        "rendered images + raycal detection"


def _truth_difference(truth, model, step=16):
    """RMS / max of the reprojection difference: truth rays of a pixel grid projected by the
    estimate, over pixels valid in both (and the fraction valid)."""
    import numpy as np
    w, h = truth.image_size
    X, Y = np.meshgrid(np.arange(step / 2, w, step), np.arange(step / 2, h, step))
    q = np.stack([X.ravel(), Y.ravel()], -1)
    L = truth.backproject(q)
    ok = np.all(np.isfinite(L), 1)
    e = np.linalg.norm(model.project(L[ok, :3]) - q[ok], axis=1)
    fin = np.isfinite(e)
    if not fin.any():
        return float("nan"), float("nan"), 0.0
    return float(np.sqrt(np.mean(e[fin] ** 2))), float(e[fin].max()), float(fin.mean())


def run(args) -> dict:
    import numpy as np
    from ..analysis.evaluate import evaluate
    from ..calibrate import calibrate
    from ..errors import InputError
    from ..sim import presets
    t0 = time.perf_counter()
    cam = presets.camera(args.preset)
    _log(f"camera: {args.preset} ({cam.kind}, {cam.image_size[0]}x{cam.image_size[1]})")
    obs, how = _observations(cam, args)
    V = len(obs.views)
    if V < 5:
        raise InputError(f"only {V} views were detected; rerun with more --views or --synthetic")
    test = list(range(3, V, 4))
    train = [i for i in range(V) if i not in test]
    tr, te = obs.subset(train), obs.subset(test)
    rows = []
    for name in [m.strip() for m in args.models.split(",") if m.strip()]:
        t = time.perf_counter()
        try:
            res = calibrate(tr, name)
            ev = evaluate(res.model, te)
            d_rms, d_max, cover = _truth_difference(cam, res.model)
            rows.append({"model": name, "train_rms_px": res.rms_px, "test_rms_px": ev["rms_px"],
                         "truth_rms_px": d_rms, "truth_max_px": d_max, "truth_coverage": cover,
                         "outliers": res.n_outliers, "seconds": time.perf_counter() - t})
        except InputError as e:
            rows.append({"model": name, "error": str(e), "seconds": time.perf_counter() - t})
        _log(_row_text(rows[-1]))
    ok = [r for r in rows if "error" not in r]
    best = min(ok, key=lambda r: r["test_rms_px"])["model"] if ok else None
    return {"preset": args.preset, "truth": cam.kind, "observations": how, "views": V,
            "train_views": len(train), "test_views": len(test), "points": obs.n_points,
            "models": rows, "best_held_out": best, "seconds": time.perf_counter() - t0}


def _row_text(m) -> str:
    """One model's line of the demo log, labelled (no raw dict)."""
    if "error" in m:
        return f"{m['model']}: fails: {m['error']} ({m['seconds']:.1f} s)"
    return (f"{m['model']}: train RMS {m['train_rms_px']:.4f} px, held-out {m['test_rms_px']:.4f} px, "
            f"vs truth RMS {m['truth_rms_px']:.4f} px (max {m['truth_max_px']:.3f} px over "
            f"{100 * m['truth_coverage']:.0f} % of the image), {m['outliers']} outliers, "
            f"{m['seconds']:.1f} s")


def format_text(r):
    print(f"{r['preset']} (true model {r['truth']}): {r['views']} views, {r['points']} corners from "
          f"{r['observations']}; {r['train_views']} train / {r['test_views']} held out")
    print(f"{'model':>16s} {'train RMS':>10s} {'held-out':>10s} {'truth RMS':>10s} {'truth max':>10s} "
          f"{'valid':>6s} {'time':>6s}")
    for m in r["models"]:
        if "error" in m:
            print(f"{m['model']:>16s}  fails: {m['error']}")
            continue
        print(f"{m['model']:>16s} {m['train_rms_px']:10.4f} {m['test_rms_px']:10.4f} "
              f"{m['truth_rms_px']:10.4f} {m['truth_max_px']:10.3f} {100 * m['truth_coverage']:5.0f}% "
              f"{m['seconds']:5.1f}s")
    print("columns: RMS reprojection error in px per point on the training views and on the held-out "
          "views (poses re-estimated); truth RMS / max: difference in px between the estimate and "
          "the true camera over a pixel grid; valid: share of that grid both models can project; "
          "time: seconds to calibrate")
    print(f"best on held-out views: {r['best_held_out']}  (total {r['seconds']:.0f} s)")
