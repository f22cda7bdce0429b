"""Monte Carlo study of the calibration uncertainty (100 seeds per truth, σ = 0.1 px).

Truths: a 195° Kannala–Brandt fisheye (1024×768) and a Mei unified-model camera (1280×800).
Each seed: new board poses and noise (:func:`raycal.calibrate.synthetic.simulate_views`), full
pipeline from scratch (generic initialisation → conversion → robust LM), no σ given (σ0 is
estimated and scales the covariance). Reported:

* coverage: fraction of (seed, parameter) pairs with ``|θ̂ − θ| ≤ 3 σ̂`` (σ̂ the seed's own
  predicted σ), and fraction of seeds where *all* parameters lie within 3σ̂;
* the ratio of covariance traces, predicted / Monte Carlo, of the projection of 20 fixed
  camera-frame rays (mean over rays of the 2×2 predicted covariance vs the empirical covariance
  of the projections across seeds), and of the parameters (trace of mean predicted vs empirical,
  in units of the empirical σ so that every parameter weighs alike).

Reference: the ideal values (99.7 % per parameter, ratios 1). Run:
``PYTHONPATH=src python benchmarks/bench_calibrate_mc.py [--seeds 100]``
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
warnings.simplefilter("ignore")
from _report import table, write_section  # noqa: E402

from raycal.calibrate import calibrate  # noqa: E402
from raycal.calibrate.synthetic import simulate_views  # noqa: E402
from raycal.models import registry  # noqa: E402


def truths():
    kb = registry.get("kannala-brandt")([300.0, 300.5, 511.2, 383.7, 0.012, -0.004, 0.0008, -5e-5],
                                        (1024, 768))
    cls = registry.get("mei")
    vals = {"xi": 0.9, "fx": 560.0, "fy": 561.0, "s": 0.0, "cx": 640.5, "cy": 400.2, "k1": -0.12,
            "k2": 0.03, "p1": 2e-4, "p2": -1e-4}
    mei = cls([vals[n] for n in cls.param_names], (1280, 800))
    return {"kannala-brandt 195°": kb, "mei": mei}


def study(truth, seeds, n_views, log, fixed_geometry=True):
    """``fixed_geometry``: one set of board poses, new noise per seed (what the covariance
    predicts); otherwise new poses and noise per seed (a mixture over geometries)."""
    from raycal.observations import Observations, View
    est, cov, t_all, fails = [], [], [], 0
    obs0, _ = simulate_views(truth, n_views=n_views, sigma_px=0.0, seed=1000)
    rng = np.random.default_rng(7)
    for s in range(seeds):
        if fixed_geometry:
            views = [View(v.image, v.target, v.ids, v.pixels + rng.normal(0, 0.1, v.pixels.shape))
                     for v in obs0.views]
            obs = Observations(obs0.image_size, obs0.targets, views)
        else:
            obs, _ = simulate_views(truth, n_views=n_views, sigma_px=0.1, seed=1000 + s)
        t = time.perf_counter()
        try:
            res = calibrate(obs, truth.kind)
        except Exception as e:  # noqa: BLE001 — counted and reported
            fails += 1
            log(f"seed {s}: {type(e).__name__}: {e}")
            continue
        t_all.append(time.perf_counter() - t)
        est.append(res.model.params)
        cov.append(res.model.covariance)
    est, cov = np.array(est), np.array(cov)
    sd = np.sqrt(np.clip(np.einsum("sii->si", cov), 0, None))
    free = sd.min(axis=0) > 0
    z = (est[:, free] - truth.params[free]) / sd[:, free]
    cover = float(np.mean(np.abs(z) <= 3))
    cover_all = float(np.mean(np.all(np.abs(z) <= 3, axis=1)))
    w, h = truth.image_size
    q = np.stack(np.meshgrid(np.linspace(0.1 * w, 0.9 * w, 5), np.linspace(0.1 * h, 0.9 * h, 4)), -1).reshape(-1, 2)
    P = truth.backproject(q)[:, :3]
    proj, pred = [], []
    for p, C in zip(est, cov):
        uv, Cq = truth.with_params(p, covariance=C).project_cov(P)
        proj.append(uv)
        pred.append(Cq)
    proj, pred = np.array(proj), np.array(pred)
    emp_q = np.mean([np.trace(np.cov(proj[:, i].T)) for i in range(len(q))])
    prd_q = np.mean(np.trace(pred, axis1=-2, axis2=-1))
    e_sd = est[:, free].std(axis=0, ddof=1)
    prd_p = np.mean(np.mean(sd[:, free] ** 2, axis=0) / e_sd ** 2)
    bias = np.abs(est[:, free].mean(axis=0) - truth.params[free]) / (e_sd / np.sqrt(len(est)))
    return {"seeds": seeds, "ok": len(est), "fails": fails, "coverage_3sigma": cover,
            "seeds_all_within_3sigma": cover_all, "projection_trace_ratio": float(prd_q / emp_q),
            "param_variance_ratio": float(prd_p), "max_bias_in_se": float(bias.max()),
            "median_s": float(np.median(t_all)) if t_all else float("nan"),
            "z_abs_max_per_param": dict(zip(np.array(truth.names())[free].tolist(),
                                            np.abs(z).max(axis=0).round(2).tolist()))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--views", type=int, default=10)
    a = ap.parse_args()
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    out = {}
    for name, truth in truths().items():
        for mode in ("fixed geometry", "random geometry"):
            key = f"{name}, {mode}"
            out[key] = study(truth, a.seeds, a.views, log, fixed_geometry=(mode == "fixed geometry"))
            log(f"{key}: {out[key]}")
    rows = [[n, r["ok"], r["fails"], r["coverage_3sigma"], r["seeds_all_within_3sigma"],
             r["projection_trace_ratio"], r["param_variance_ratio"], r["max_bias_in_se"], r["median_s"]]
            for n, r in out.items()]
    body = (f"{a.seeds} seeds per truth, {a.views} views of a 9×6 board, σ = 0.1 px, σ unknown to the "
            "solver (estimated). *Fixed geometry*: one set of board poses, new noise per seed — "
            "the quantity the predicted covariance describes. *Random geometry*: new poses per seed "
            "as well (a mixture over geometries; weak geometries are nonlinear, so first-order "
            "covariances under-predict their spread). Targets: ≥ 95 % within 3σ̂; projection trace "
            "ratio 0.8–1.25.\n\n"
            + table(["truth", "seeds ok", "failures", "param within 3σ̂", "seeds all params within 3σ̂",
                     "projection trace ratio (pred/MC)", "param variance ratio", "max |bias| / s.e.",
                     "median s / calibration"], rows))
    write_section("calibrate_mc", "Calibration uncertainty: Monte Carlo", body)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
