"""Imperfect targets (issue 14): board warp recovery and honest covariances with uncertain points.

**Warp study** (``--study warp``): a distorted pinhole camera (1280×960, f = 1000 px, k1 = −0.2)
and a 17×11-corner board of 50 mm pitch (0.8 m × 0.5 m) on the hemispheres of the
``panomorph`` scene (0.75–1.25 m, tilt ≤ 40°), 30 views, σ = 0.2 px. Per seed the *same* poses and pixel
noise image (a) the flat board and (b) the board warped by the paraboloid of sag 1 mm along x
and 1 mm along y (:mod:`raycal.targets.warp`). Calibrations: (a) with ``warp="auto"``, (b) with
``warp="auto"`` and with ``warp="none"``. Reported: the warp's z-scores ``(ŝ − s)/σ̂`` (within
3σ?), the RMS over seeds of each intrinsic's error and of the projection error against the
true camera (grid of rays), warped-and-estimated relative to flat (target ≤ 1.10), and the
held-out RMS (``raycal.evaluate`` on 30 fresh flat-board views of another seed) with and
without the warp estimated. Also: how often ``auto`` switches the warp on for the flat board,
and the flat board calibrated with the warp estimated (``paraboloid``: what the two unknowns
cost). The pixel noise is drawn per (seed, view, point id) and is the same on the flat and the
warped board (paired): the error ratios compare estimates of the same noise.

**Target-σ study** (``--study target-sigma``): the thesis-pinhole camera, 20 fixed views of its
9×6 board (40 mm), σ = 0.05 px (given to the solver as ``sigma_px``), the board's points made
with σ = 50 µm per coordinate — a new board and new pixel noise per trial. Each trial calibrates
with the target σ modelled (points as unknowns with prior, :mod:`raycal.calibrate.warp`) and
without (``target_sigma=0``), both with ``warp="none"`` (the board is flat), each started from
the true camera. Reported: predicted/Monte-Carlo ratio of covariance traces of
fx, fy, cx, cy, of all parameters in units of their Monte-Carlo σ, and of the projections of 20
fixed rays (targets 0.8–1.25 when modelled); ``--unknown-sigma`` runs it without
``sigma_px`` instead (the pixel σ estimated by variance components; its own section).

Run: ``PYTHONPATH=src python benchmarks/bench_warp.py [--study warp|target-sigma|both]
[--seeds 20] [--trials 100]``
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

from raycal.analysis.evaluate import evaluate  # noqa: E402
from raycal.calibrate import calibrate  # noqa: E402
from raycal.models import registry  # noqa: E402
from raycal.observations import Observations, Target, View  # noqa: E402
from raycal.sim import presets  # noqa: E402
from raycal.sim.observe import observe  # noqa: E402

BOARD = (17, 11, 0.05)
SAG = (1e-3, 1e-3)
#: board poses: the hemispheres at 0.75, 1.0 and 1.25 m (tilt ≤ 40°) of this preset
SCENE = "panomorph"


def warp_truth():
    return registry.get("pinhole")([1000.0, 1000.0, 640.0, 480.0, -0.2, 0.08, 5e-4, -3e-4, 0.0],
                                   (1280, 960))


def ray_grid(truth, n=(5, 4), margin=0.1):
    w, h = truth.image_size
    q = np.stack(np.meshgrid(np.linspace(margin * w, (1 - margin) * w, n[0]),
                             np.linspace(margin * h, (1 - margin) * h, n[1])), -1).reshape(-1, 2)
    return truth.backproject(q)[:, :3]


def paired_noise(obs, noise, seed):
    """``obs`` (exact pixels) with Gaussian noise of σ ``noise`` px drawn per (seed, view, point
    id): the flat and the warped board of a seed get the same noise at every common point even
    where the warp moves a point across the image border (the simulator's own stream would
    shift), so their estimates differ by the warp's effect, not by other noise."""
    M = len(next(iter(obs.targets.values())).ids)
    views = []
    for v, vw in enumerate(obs.views):
        e = noise * np.random.default_rng([seed, v, 0x5714]).standard_normal((M, 2))
        views.append(View(vw.image, vw.target, vw.ids, vw.pixels + e[vw.ids], vw.cov_px, vw.extra))
    return Observations(obs.image_size, obs.targets, views)


def warp_study(seeds, views, noise, log, first=0, save=None, merge=()):
    """The warp study over seeds ``first … first + seeds − 1``; ``save``: the per-seed records
    to that file (pickle) instead of only summarising them; ``merge``: summarise the records of
    such files instead of computing (a study split over processes)."""
    import pickle
    if merge:
        parts = [pickle.load(open(f, "rb")) for f in merge]
        rec = {k: [r for p in parts for r in p[k]] for k in ("z", "times")}
        rows = {k: [r for p in parts for r in p["rows"][k]] for k in parts[0]["rows"]}
        return _warp_summary(rows, rec["z"], sum(p["auto_flat_on"] for p in parts), rec["times"],
                             sum(p["seeds"] for p in parts), views, noise)
    out = _warp_seeds(range(first, first + seeds), views, noise, log)
    if save:
        with open(save, "wb") as fh:
            pickle.dump(dict(out, seeds=seeds), fh)
    return _warp_summary(out["rows"], out["z"], out["auto_flat_on"], out["times"], seeds, views,
                         noise)


def _warp_seeds(seed_list, views, noise, log):
    truth = warp_truth()
    P = ray_grid(truth, (9, 7), margin=0.15)
    q_true = truth.project(P)
    names = truth.names()
    rows = {k: [] for k in ("flat", "flat, warp estimated", "warped auto", "warped none")}
    z, auto_flat_on, times = [], 0, []
    for s in seed_list:
        kw = dict(views=views, noise=None, seed=s, scene=SCENE, board=BOARD)
        flat = paired_noise(presets.simulate(truth, **kw).observations, noise, s)
        warped = paired_noise(presets.simulate(truth, board_warp=SAG, **kw).observations, noise, s)
        test = presets.simulate(truth, views=views, noise=noise, seed=10_000 + s,
                                scene=SCENE, board=BOARD).observations
        test_w = presets.simulate(truth, views=views, noise=noise, seed=10_000 + s,
                                  scene=SCENE, board=BOARD, board_warp=SAG).observations
        for key, obs, mode in (("flat", flat, "auto"), ("flat, warp estimated", flat, "paraboloid"),
                               ("warped auto", warped, "auto"), ("warped none", warped, "none")):
            t = time.perf_counter()
            res = calibrate(obs, "pinhole", warp=mode)
            times.append(time.perf_counter() - t)
            m = res.model
            # a flat test board: the model without its board shape (evaluate applies a model's
            # estimated warp to views of the same target name)
            m_flat = m.copy()
            m_flat.metadata = dict(m.metadata, warp={})
            held = evaluate(m_flat, test)["rms_px"]
            proj = float(np.sqrt(np.mean(np.sum((m.project(P) - q_true) ** 2, 1))))
            w = m.metadata["warp"].get("board", {})
            # held-out views of the same warped board, its shape as this calibration estimated
            # it (evaluate applies the model's warp; flat for warp none)
            held_w = evaluate(m, test_w)["rms_px"] if key.startswith("warped") else float("nan")
            rows[key].append({"err": m.params - truth.params, "proj": proj, "held": held,
                              "held_w": held_w,
                              "rms": res.rms_px, "sd": np.sqrt(np.diag(m.covariance)),
                              "warp_on": bool(w.get("estimated"))})
            if key == "flat" and w.get("estimated"):
                auto_flat_on += 1
            if key == "warped auto":
                if w.get("estimated"):
                    z.append([(1e-3 * a - b) / (1e-3 * c) for a, b, c in
                              zip(w["sag_mm"], SAG, w["sigma_mm"])])
                else:
                    z.append([np.inf, np.inf])
        log(f"seed {s}: " + ", ".join(f"{k} proj {v[-1]['proj']:.4f} held {v[-1]['held']:.4f} "
                                      f"dfx {v[-1]['err'][0]:+.3f}"
                                      for k, v in rows.items()) + f"; z {np.round(z[-1], 2)}")
    return {"rows": rows, "z": z, "auto_flat_on": auto_flat_on, "times": times}


def _warp_summary(rows, z, auto_flat_on, times, seeds, views, noise):
    truth = warp_truth()
    names = truth.names()
    z = np.array(z)
    summ = {}
    for k, v in rows.items():
        err = np.array([r["err"] for r in v])
        summ[k] = {"rms_err": np.sqrt(np.mean(err ** 2, 0)),
                   "proj_rms": float(np.sqrt(np.mean([r["proj"] ** 2 for r in v]))),
                   "held_mean": float(np.mean([r["held"] for r in v])),
                   "held_w_mean": float(np.mean([r["held_w"] for r in v])),
                   "fit_rms_mean": float(np.mean([r["rms"] for r in v])),
                   "sd_mean": np.mean([r["sd"] for r in v], 0)}
    return {"truth": truth, "names": names, "summary": summ, "z": z, "auto_flat_on": auto_flat_on,
            "rows": rows,
            "seeds": seeds, "views": views, "noise": noise, "median_s": float(np.median(times))}


def target_study(trials, views, noise, tsig, log, sigma_given=True):
    base = presets.simulate("thesis-pinhole", views=views, noise=None, seed=3)
    truth, poses, tgt = base.camera, base.truth.poses, base.target
    target = Target(tgt.name, tgt.kind, tgt.ids, tgt.points, dict(tgt.extra, point_sigma=tsig))
    P = ray_grid(truth)
    out = {"modelled": ([], [], []), "not modelled": ([], [], [])}
    for s in range(trials):
        rng = np.random.default_rng([s, 14])
        Ptrue = target.points + tsig * rng.standard_normal(target.points.shape)
        obs, _ = observe(truth, target, poses, noise=noise, seed=100 + s, true_points=Ptrue)
        if not sigma_given:
            obs = Observations(obs.image_size, obs.targets,
                               [View(v.image, v.target, v.ids, v.pixels) for v in obs.views])
        for key, ts in (("modelled", None), ("not modelled", 0.0)):
            # started from the true camera (the Monte Carlo is of the estimate's spread, not of
            # the initialisation): pose estimation, robust refinement, target-point adjustment
            res = calibrate(obs, truth.copy(), target_sigma=ts, warp="none")
            m = res.model
            uv, Cq = m.project_cov(P)
            out[key][0].append(m.params.copy())
            out[key][1].append(m.covariance.copy())
            out[key][2].append((uv, Cq))
        if s % 5 == 0:
            log(f"trial {s}: fx {out['modelled'][0][-1][0]:.3f} "
                f"σ mod {np.sqrt(out['modelled'][1][-1][0, 0]):.3f} "
                f"σ not {np.sqrt(out['not modelled'][1][-1][0, 0]):.3f}")
    names = truth.names()
    summ = {}
    for key, (est, cov, pr) in out.items():
        est, cov = np.array(est), np.array(cov)
        sd = np.sqrt(np.clip(np.einsum("sii->si", cov), 0, None))
        free = sd.min(axis=0) > 0
        emp = np.cov(est[:, free].T)
        prd = cov[:, free][:, :, free].mean(0)
        k4 = [i for i, n in enumerate(np.array(names)[free]) if n in ("fx", "fy", "cx", "cy")]
        e_sd = np.sqrt(np.diag(emp))
        uv = np.array([p[0] for p in pr])
        Cq = np.array([p[1] for p in pr])
        emp_q = np.mean([np.trace(np.cov(uv[:, i].T)) for i in range(len(P))])
        prd_q = float(np.mean(np.trace(Cq, axis1=-2, axis2=-1)))
        zz = (est[:, free] - truth.params[free]) / sd[:, free]
        summ[key] = {"trace_ratio_fxfycxcy": float(np.trace(prd[np.ix_(k4, k4)]) / np.trace(emp[np.ix_(k4, k4)])),
                     "param_variance_ratio": float(np.mean(np.diag(prd) / e_sd ** 2)),
                     "projection_trace_ratio": float(prd_q / emp_q),
                     "coverage_3sigma": float(np.mean(np.abs(zz) <= 3)),
                     "sd_fx_pred": float(np.sqrt(prd[0, 0])), "sd_fx_mc": float(e_sd[0])}
    return {"trials": trials, "views": views, "noise": noise, "target_sigma": tsig, "summary": summ,
            "sigma_given": sigma_given}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--study", default="both", choices=("warp", "target-sigma", "both"))
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--views", type=int, default=20, help="target-σ study: fixed board views")
    ap.add_argument("--first-seed", type=int, default=0, help="warp study: first seed")
    ap.add_argument("--save", help="warp study: write the per-seed records to this file")
    ap.add_argument("--merge", nargs="+", default=(),
                    help="warp study: summarise these --save files (a study split over processes)")
    ap.add_argument("--unknown-sigma", action="store_true",
                    help="target-σ study without sigma_px instead (pixel σ by variance "
                         "components; its own section)")
    a = ap.parse_args()
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    parts = []
    if a.study in ("warp", "both"):
        r = warp_study(a.seeds, 30, 0.2, log, first=a.first_seed, save=a.save, merge=a.merge)
        if a.save:
            return
        S = r["summary"]
        flat = S["flat"]
        show = ["fx", "fy", "cx", "cy", "k1", "k2"]
        idx = [r["names"].index(n) for n in show]
        rows = []
        i4 = [r["names"].index(n) for n in ("fx", "fy", "cx", "cy")]
        for k in S:
            rel = S[k]["rms_err"][i4] / flat["rms_err"][i4]
            rows.append([k] + [float(S[k]["rms_err"][i]) for i in idx]
                        + [float(rel.max()), float(S[k]["sd_mean"][idx[0]]),
                           float(S[k]["sd_mean"][idx[0]] / flat["sd_mean"][idx[0]]),
                           S[k]["proj_rms"], S[k]["proj_rms"] / flat["proj_rms"], S[k]["held_mean"],
                           S[k]["held_w_mean"], S[k]["fit_rms_mean"]])
        # paired: the warped estimate minus the flat one (same noise) — in the linear model
        # uncorrelated with the flat estimate's error, of variance σ_w² − σ_flat² (the price of
        # the two sag unknowns); observed against that prediction
        d = np.array([a["err"] - b["err"] for a, b in zip(r["rows"]["warped auto"], r["rows"]["flat"])])
        sd_w = np.array([a["sd"] for a in r["rows"]["warped auto"]])
        sd_f = np.array([a["sd"] for a in r["rows"]["flat"]])
        d_obs = np.sqrt(np.mean(d[:, i4] ** 2, 0))
        d_pred = np.sqrt(np.clip(np.mean(sd_w[:, i4] ** 2 - sd_f[:, i4] ** 2, 0), 0, None))
        W = S["warped auto"]
        worst = float((W["rms_err"][i4] / flat["rms_err"][i4]).max())
        proj_rel = W["proj_rms"] / flat["proj_rms"]
        zf = r["z"][np.all(np.isfinite(r["z"]), 1)]
        body = (f"{r['seeds']} seeds, {r['views']} views of a 17×11 board (50 mm, 0.8 m × 0.5 m) "
                f"at 0.75–1.25 m (the panomorph scene), σ = {r['noise']} px, camera pinhole 1280×960 f = 1000 px k1 = −0.2; "
                f"warped board: sag 1 mm along x and 1 mm along y. Error columns: RMS over seeds of "
                f"estimate − truth; *proj*: RMS over seeds and a 9×7 ray grid (15–85 % of the image) of the projection "
                f"difference against the true camera (px); *held-out*: mean `raycal evaluate` RMS "
                f"(px per point) on 30 fresh views (another seed) of a flat board, and of the same "
                f"warped board with the board shape each calibration estimated (flat for "
                f"`warp none`). Median {r['median_s']:.1f} s per "
                f"calibration.\n\n"
                + table(["data, warp", "fx", "fy", "cx", "cy", "k1", "k2",
                         "max of fx…cy / flat", "σ̂ fx (predicted, mean)", "σ̂ fx / flat",
                         "proj px", "proj / flat", "held-out RMS (flat board)",
                         "held-out RMS (warped board, as estimated)", "fit RMS"], rows)
                + f"\nWarp recovered: {len(zf)}/{r['seeds']} seeds estimated it (auto); "
                f"|z| = |ŝ − s|/σ̂ max {np.abs(zf).max():.2f} (x {np.abs(zf[:, 0]).max():.2f}, "
                f"y {np.abs(zf[:, 1]).max():.2f}), mean z ({zf[:, 0].mean():+.2f}, "
                f"{zf[:, 1].mean():+.2f}), within 3σ: {float(np.mean(np.abs(zf) <= 3)):.3f}. "
                f"`auto` switched the warp on for the flat board in {r['auto_flat_on']}/{r['seeds']} "
                f"seeds (rule: p < 0.001). Criterion (issue 14: intrinsics within 10 % of the "
                f"flat-board accuracy): worst of fx, fy, cx, cy error RMS / flat {worst:.3f}, "
                f"projection {proj_rel:.3f} — "
                f"**{'holds' if worst <= 1.10 and proj_rel <= 1.10 else 'fails'}**. Paired "
                f"difference warped auto − flat (fx, fy, cx, cy): RMS "
                f"{', '.join(f'{x:.3f}' for x in d_obs)} px, predicted √(σ̂_w² − σ̂_flat²) "
                f"{', '.join(f'{x:.3f}' for x in d_pred)} px; predicted σ ratio (warp "
                f"estimated / flat) {', '.join(f'{x:.3f}' for x in np.sqrt(np.mean(sd_w[:, i4] ** 2, 0) / np.mean(sd_f[:, i4] ** 2, 0)))}.\n")
        parts.append(("### Board warp\n\n", body))
        log(body)
    if a.study in ("target-sigma", "both"):
        cases = [False] if a.unknown_sigma else [True]
        body = ""
        for given in cases:
            r = target_study(a.trials, a.views, 0.05, 5e-5, log, sigma_given=given)
            S = r["summary"]
            rows = [[k, v["trace_ratio_fxfycxcy"], v["param_variance_ratio"],
                     v["projection_trace_ratio"], v["coverage_3sigma"], v["sd_fx_pred"], v["sd_fx_mc"]]
                    for k, v in S.items()]
            body += (f"{r['trials']} trials, thesis-pinhole, {r['views']} fixed views of the 9×6 board "
                     f"(40 mm), σ = {r['noise']} px "
                     f"({'given as sigma_px' if given else 'unknown: estimated'}), board points "
                     f"with σ = 50 µm per coordinate (new board and pixel noise per trial). Ratios "
                     f"are predicted / Monte Carlo; target 0.8–1.25 when modelled.\n\n"
                     + table(["target σ", "trace ratio fx,fy,cx,cy", "param variance ratio",
                              "projection trace ratio", "params within 3σ̂", "σ fx predicted",
                              "σ fx Monte Carlo"], rows) + "\n")
            log(json.dumps(S, indent=1))
        parts.append(("### Uncertain target points\n\n", body))
    body = "".join(h + b for h, b in parts)
    name = {"warp": "warp_board", "target-sigma": "warp_target_sigma", "both": "warp"}[a.study]
    if a.unknown_sigma and a.study == "target-sigma":
        name += "_unknown"
    title = {"warp": "Imperfect targets: board warp (bench_warp)",
             "target-sigma": "Imperfect targets: uncertain target points (bench_warp"
                             + (", pixel σ unknown)" if a.unknown_sigma else ")"),
             "both": "Imperfect targets: board warp and uncertain target points (bench_warp)"}[a.study]
    write_section(name, title, body)


if __name__ == "__main__":
    main()
