"""Statistics of calibrations (issue 14): data snooping, the model-error test, real data.

1. **Data snooping on simulations**: 1 % gross errors of 3–30 px (uniform magnitude and direction)
   injected into simulated detections (σ = 0.3 px; with the true covariances: Baarda's w-test,
   without: Pope's τ-test); per seed the share of the gross errors flagged, the share of the
   inliers flagged (false positives) and the final RMS over the outlier-free calibration's.
2. **Model-error test on simulations**: the true model must pass at α = 5 % (its size measured on
   ≥ 200 seeds);
   pinhole on the 190° fisheye and Kannala–Brandt on the blob camera (001 §7.3) must be flagged.
3. **Real development sets** (../shared/data): per set and model σ̂0, points rejected by the robust
   stage and by the snooping, rejected views, the model-error verdict (p, systematic px) and the
   board warp of the default ``--warp auto``.

Run: ``PYTHONPATH=src python benchmarks/bench_statistics.py`` (``--sim-only``, ``--real-only``,
``--section snooping|model-error|real`` for one section, ``--seeds N`` for the model-error null
study, default 200).
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
warnings.simplefilter("ignore")

from _report import ROOT, table, write_section  # noqa: E402

from raycal import observations  # noqa: E402
from raycal.analysis.model_error import image_cells, model_error  # noqa: E402
from raycal.calibrate import calibrate  # noqa: E402
from raycal.errors import InputError  # noqa: E402
from raycal.observations import Observations, View  # noqa: E402
from raycal.sim import presets  # noqa: E402

#: the development sets: ../shared/data beside the checkout (or beside a folder of worktrees)
DATA = next((p / "shared" / "data" for p in ROOT.parents if (p / "shared" / "data").is_dir()),
            ROOT.parent / "shared" / "data")
REAL_MODELS = ("pinhole", "rational", "kannala-brandt", "mei", "double-sphere", "scaramuzza")
#: (preset, model, board warp (m) or None): the warped board's snooping runs after the warp stage
SNOOP_CASES = (("thesis-pinhole", "pinhole", None), ("thesis-fisheye190", "kannala-brandt", None))
SNOOP_WARP_CASES = (("thesis-pinhole", "pinhole", (1e-3, 1e-3)),)
SNOOP_SEEDS = 8


def log(s):
    print(s, file=sys.stderr, flush=True)


def inject(obs, frac, lo, hi, seed):
    """Gross errors of magnitude U(lo, hi) px in a uniform direction on a fraction of the points."""
    rng = np.random.default_rng(seed)
    views, flags = [], []
    for v in obs.views:
        q = np.array(v.pixels, float)
        out = rng.uniform(size=len(q)) < frac
        ang = rng.uniform(0, 2 * np.pi, out.sum())
        q[out] += np.stack([np.cos(ang), np.sin(ang)], -1) * rng.uniform(lo, hi, out.sum())[:, None]
        views.append(View(v.image, v.target, v.ids, q, v.cov_px, {}))
        flags.append(out)
    return Observations(obs.image_size, obs.targets, views, obs.units, obs.source), flags


def strip_cov(obs):
    return Observations(obs.image_size, obs.targets, [View(v.image, v.target, v.ids, v.pixels, None, {})
                                                      for v in obs.views], obs.units, obs.source)


def _snoop_seed(preset, model, warp, cov, seed):
    """One seed of the snooping study: ``{"n_out", "flagged", "fp", "ratio", "by_snooping",
    "s", "test", "warp_estimated"}``."""
    sim = presets.simulate(preset, views=12, noise=0.3, seed=seed, board_warp=warp)
    o = sim.observations if cov else strip_cov(sim.observations)
    clean = calibrate(o, model)
    obs, flags = inject(o, 0.01, 3.0, 30.0, 1000 + seed)
    t = time.perf_counter()
    res = calibrate(obs, model)
    dt = time.perf_counter() - t
    f = np.concatenate(flags)
    rj = ~np.concatenate(res.inliers)
    w = (res.model.metadata.get("warp") or {}).get("board") or {}
    return {"n_out": int(f.sum()), "flagged": float(rj[f].mean()) if f.any() else None,
            "fp": float(rj[~f].mean()), "ratio": float(res.rms_px / clean.rms_px),
            "by_snooping": sum(p["stage"] == "snooping" for p in res.info["snooping"]["points"]),
            "s": dt, "test": res.info["snooping"]["test"], "warp_estimated": bool(w.get("estimated"))}


def snooping_section(seeds=SNOOP_SEEDS, cases=SNOOP_CASES, name="statistics_snooping"):
    rows, worst = [], {"flagged": 1.0, "fp": 0.0, "ratio": 0.0}
    n_warp = 0
    for preset, model, warp in cases:
        for cov in (True, False):
            fl_all, fp_all, ratios, n_out, n_sn, t_sn = [], [], [], 0, 0, []
            if ONLY and f"snooping {preset} {cov}" not in ONLY:
                continue
            for seed in range(seeds):
                r = cached(["snooping", preset, model, warp, cov, seed],
                           lambda: _snoop_seed(preset, model, warp, cov, seed))
                if r is None:
                    continue
                n_out += r["n_out"]
                if r["flagged"] is not None:
                    fl_all.append(r["flagged"])
                fp_all.append(r["fp"])
                ratios.append(r["ratio"])
                n_sn += r["by_snooping"]
                t_sn.append(r["s"])
                n_warp += r["warp_estimated"]
            test = r["test"]
            flagged = float(np.mean(fl_all))
            rows.append([preset + ("" if warp is None else " (board warped 1 mm)"), model, test,
                         len(ratios), n_out, f"{100 * flagged:.1f}",
                         f"{100 * min(fl_all):.1f}", f"{100 * np.mean(fp_all):.3f}",
                         f"{100 * max(fp_all):.3f}", f"{np.mean(ratios):.4f}", f"{max(ratios):.4f}",
                         n_sn, f"{np.median(t_sn):.1f}"])
            worst = {"flagged": min(worst["flagged"], min(fl_all)),
                     "fp": max(worst["fp"], max(fp_all)), "ratio": max(worst["ratio"], max(ratios))}
            log(str(rows[-1]))
    if ONLY:
        return
    holds = worst["flagged"] >= 0.95 and worst["fp"] < 0.01 and worst["ratio"] <= 1.1
    body = ("Simulated detections, 12 views, σ = 0.3 px, 1 % of the points moved by 3–30 px "
            "(uniform magnitude and direction). *flagged*: share of the gross errors rejected "
            "(robust stage + snooping; mean and worst seed); *FP*: share of the inliers rejected; "
            "*RMS ratio*: final inlier RMS over the outlier-free calibration's; *by snooping*: "
            "rejections the robust stage had not made (all seeds). "
            + ("" if cases is SNOOP_CASES else
               f"The board warped by a paraboloid of sag 1 mm along x and y; `--warp auto` "
               f"estimated the warp in {n_warp} of {2 * seeds * len(cases)} calibrations, the "
               f"snooping runs after it (on the final model's redundancy). ")
            + "Criterion (issue 14): ≥ 95 % "
            f"flagged, < 1 % FP, ratio ≤ 1.1 in every seed — **{'holds' if holds else 'fails'}** "
            f"(worst: {100 * worst['flagged']:.1f} % flagged, {100 * worst['fp']:.3f} % FP, ratio "
            f"{worst['ratio']:.4f}).\n\n"
            + table(["preset", "model", "test", "seeds", "gross errors", "flagged %", "worst %",
                     "FP %", "worst FP %", "RMS ratio", "worst ratio", "by snooping", "s / fit"], rows))
    write_section(name, "Data snooping on simulations (bench_statistics)" if cases is SNOOP_CASES
                  else "Data snooping after the board warp (bench_statistics)", body)


#: optional JSON-lines file of computed results (``--cache``): a study split over processes
#: (``--only``) and summarised by one last run that finds every entry there
CACHE = None
#: ``--only``: the parts this process computes (into the cache; no section written)
ONLY = ()
#: ``--cache-only``: summarise what the cache holds, compute nothing (parts not there are left out)
CACHE_ONLY = False
_STORED = {}


def cached(key, compute):
    """``compute()`` or its stored result under ``key`` in :data:`CACHE` (JSON-safe values)."""
    import json
    if CACHE is None:
        return compute()
    k = json.dumps(key)
    if CACHE not in _STORED:            # read once (thousands of seeds: not once per look-up)
        _STORED[CACHE] = {}
        if Path(CACHE).exists():
            for line in Path(CACHE).read_text().splitlines():
                try:
                    e = json.loads(line)
                except ValueError:
                    continue
                _STORED[CACHE][e["key"]] = e["value"]
    if k in _STORED[CACHE]:
        return _STORED[CACHE][k]
    if CACHE_ONLY:
        return None
    v = compute()
    with open(CACHE, "a") as fh:
        fh.write(json.dumps({"key": k, "value": v}) + "\n")
    _STORED[CACHE][k] = v
    return v


def _null_seed(preset, model, seed):
    """One seed of the null study: the true model's calibration and its model-error test — from
    the true camera where it is an instance of the model (the least squares minimum the full
    pipeline also reaches, at a fraction of its cost: the test is of that minimum's residuals),
    else by the full pipeline (Kannala–Brandt for the equidistant fisheye)."""
    sim = presets.simulate(preset, views=12, noise=0.1, seed=seed)
    start = sim.camera.copy() if sim.camera.kind == model else model
    return model_error(calibrate(sim.observations, start, force=True))


def _linear_null(preset, model, seed, grid=(8, 6), min_count=5):
    """The exact reference of a null seed: the offset test of the adjustment linearised at the
    truth, where the residual is ``Q ε`` and ``T`` exactly ``χ²(q)`` (Gaussian noise of the given
    covariances), with the cells of the exact pixels and every point (nothing that depends on
    the noise). The test as run — at the calibration's solution, cells of the noisy pixels —
    differs from it by the nonlinearity of the model and the cell changes of a few points:
    ``|p − p_linear|`` measures that, and the rejections of ``p_linear`` are those of an exact
    test on the same seeds. ``None`` where the true camera is not an instance of ``model``."""
    from scipy.stats import chi2
    from raycal.calibrate.problem import ReprojectionProblem
    from raycal.models import registry
    from raycal.solver.redundancy import offset_test
    sim = presets.simulate(preset, views=12, noise=0.1, seed=seed)
    cam, obs = sim.camera, sim.observations
    if cam.kind == model:
        true = cam
    elif (cam.kind, model) == ("equidistant", "kannala-brandt"):      # r = f θ: k1…k4 = 0
        true = registry.get(model)(np.r_[cam.params, np.zeros(4)], cam.image_size)
    else:
        return None
    cells = [image_cells(np.asarray(q, float), obs.image_size, grid) for q in sim.truth.exact_pixels]
    used = np.flatnonzero(np.bincount(np.concatenate(cells), minlength=grid[0] * grid[1]) >= min_count)
    lut = np.full(grid[0] * grid[1], -1)
    lut[used] = np.arange(len(used))
    data = [(obs.object_points(v), np.asarray(v.pixels, float), v.cov_px) for v in obs.views]
    poses = np.asarray(sim.truth.poses, float)
    t = offset_test(ReprojectionProblem(true, data), np.asarray(true.params, float), poses,
                    np.ones(len(poses), bool), [np.ones(len(v.ids), bool) for v in obs.views],
                    np.ones(true.n_params, bool), [lut[c] for c in cells], len(used))
    return {"p_value": float(chi2.sf(t["T"], t["q"])), "q": int(t["q"])}


def model_error_section(seeds=200):
    from scipy.stats import binomtest, kstest
    rows = []
    for preset, model, truth in (("thesis-fisheye190", "kannala-brandt", True),
                                 ("thesis-pinhole", "pinhole", True),
                                 ("thesis-fisheye190", "pinhole", False),
                                 ("thesis-mpc-blobs", "kannala-brandt", False)):
        n = seeds if truth else 5
        verdicts, ps, sysx, method, pairs, broken = [], [], [], None, [], []
        def one(seed):
            try:
                if truth:
                    me = _null_seed(preset, model, seed)
                else:
                    sim = presets.simulate(preset, views=12, noise=0.1, seed=seed)
                    res = calibrate(sim.observations, model, force=True)
                    me = dict(model_error(res), fit_failure=res.info.get("fit_failure"))
            except InputError as e:
                return {"error": str(e)}
            except np.linalg.LinAlgError as e:      # a solver failure is reported, not hidden
                return {"error": f"calibration fails: LinAlgError: {e}"}
            return {k: me.get(k) for k in ("verdict", "p_value", "systematic_px", "method",
                                           "fit_failure")}
        for seed in range(n):
            if ONLY and f"{preset} {model} {seed // 50}" not in ONLY:
                continue
            me = cached(["model-error", preset, model, seed], lambda: one(seed))
            if me is None:
                continue
            if "error" in me:
                verdicts.append(f"error: {me['error']}")
                continue
            verdicts.append(me["verdict"])
            ps.append(me["p_value"])
            if me.get("fit_failure"):
                broken.append(me["fit_failure"])
            if truth:       # the exact reference on the same seed (see _linear_null)
                lin = cached(["model-error-linear", preset, model, seed],
                             lambda: _linear_null(preset, model, seed))
                if lin is not None:
                    pairs.append((me["p_value"], lin["p_value"]))
            sysx.append(me["systematic_px"])
            method = me["method"]
            if seed % 20 == 0:
                log(f"{preset} {model} seed {seed}: rejections {sum(v != 'fits' for v in verdicts)}"
                    f"/{len(verdicts)}")
        if ONLY:
            continue
        fits = sum(v == "fits" for v in verdicts)
        rate = fits / max(len(verdicts), 1)
        want = "fits" if truth else "systematic"
        if truth:
            # an exact test rejects a true model in α of the seeds: the number of rejections
            # against Binomial(n, α) — its 95 % interval of the rejection rate, the two-sided
            # p — and the p-values against U(0, 1) (Kolmogorov–Smirnov)
            bt = binomtest(len(verdicts) - fits, len(verdicts), 0.05)
            ci = bt.proportion_ci(0.95)
            size = f"{100 * (1 - rate):.1f} ({100 * ci.low:.1f}–{100 * ci.high:.1f})"
            binom, ks = f"{bt.pvalue:.2f}", f"{kstest(ps, 'uniform').pvalue:.2f}"
            # the lower tail: the share below 1 % (an exact test: 1 %), its interval
            b1 = binomtest(int(np.sum(np.asarray(ps) < 0.01)), len(ps), 0.01)
            c1 = b1.proportion_ci(0.95)
            tail = f"{100 * b1.k / b1.n:.1f} ({100 * c1.low:.1f}–{100 * c1.high:.1f})"
            if pairs:
                pp = np.asarray(pairs)
                ref = (f"{100 * np.mean(pp[:, 1] < 0.05):.1f} / {100 * np.mean(pp[:, 1] < 0.01):.1f}"
                       f" ({len(pp)})")
                dp = np.abs(pp[:, 0] - pp[:, 1])
                diff = f"{np.median(dp):.4f} / {dp.max():.3f}"
                both = f"{int(np.sum((pp[:, 0] < 0.05) != (pp[:, 1] < 0.05)))}"
            else:
                ref = diff = both = ""
            # the test's size is right when α lies in the interval (a finite set of seeds puts
            # the pass rate on either side of 95 %)
            ok = ci.low <= 0.05 <= ci.high or 1 - rate <= 0.05
        else:
            errs = [v for v in verdicts if v.startswith("error")]
            size = binom = ks = tail = ref = diff = both = ""
            ok = all(v == "systematic" for v in verdicts)
            if errs:        # a calibration that failed is no verdict: said so in the row
                size = f"{len(errs)} of {len(verdicts)} calibrations failed: {errs[0][7:60]}"
            if broken:      # fits calibrate refuses without force=True (a clear refusal)
                size = (f"{len(broken)} of {len(verdicts)} fits refused without force "
                        "(calibrate's fit-failure check)")
        rows.append([preset, model, "true model" if truth else "cannot represent the lens",
                     len(verdicts),
                     method, f"{100 * rate:.1f}", size, binom, tail, ks, ref, diff, both,
                     f"{np.mean(ps):.3f}" if ps else "",
                     f"{np.median(sysx):.4f}" if sysx else "", want, "holds" if ok else "fails"])
        log(str(rows[-1]))
    if ONLY:
        return
    body = ("Simulated detections, 12 views, σ = 0.1 px (covariances given: the χ² form of the "
            "test), α = 5 %. True model: up to "
            f"{seeds} seeds (the *seeds* column: those computed), calibrated from the true camera "
            "where it is the model (pinhole; cheaper, the same least-squares minimum) and by the "
            "full pipeline where it is not (Kannala–Brandt for the equidistant fisheye, k = 0); "
            "the wrong models by the full pipeline, 5 seeds. *passed*: share of "
            "seeds with verdict \"fits\"; *size*: share of seeds the true model is rejected in, "
            "with its exact (Clopper–Pearson) 95 % interval — an exact test has size α = 5 %; "
            "*binomial p*: the number of rejections against Binomial(seeds, α); *p < 1 %*: the "
            "lower tail, share of seeds with p < 0.01 and its interval (exact test: 1 %); *KS p*: "
            "the p-values against U(0, 1); *exact reference*: on the same seeds, the share "
            "below 5 % / 1 % of the p-value of the offset test linearised at the truth with the "
            "cells of the exact pixels — there the residual is Qε and T exactly χ²(q), so this "
            "is an exact test's rejection rate on these noise draws (the seeds it was computed "
            "on in brackets); *Δp to the reference*: median / largest difference of the two p-values "
            "per seed (nonlinearity of the model and the cell changes of points that the noise "
            "moves across a cell border); *verdicts differ*: seeds whose verdict at α = 5 % "
            "the two disagree on; *mean p*: ≈ 0.5 for a right null distribution. Issue 14 "
            "asks the true model to pass in ≥ 95 % of seeds: an exact test at α = 5 % passes it "
            "in 95 % on average, so *holds* means the size is 5 % within the interval (or "
            "below).\n\n"
            + table(["preset", "model", "case", "seeds", "method", "passed %", "size % (95 % CI)",
                     "binomial p", "p < 1 % (95 % CI)", "KS p", "exact reference < 5 % / < 1 %",
                     "Δp to the reference, median / max", "verdicts differ", "mean p",
                     "median systematic px", "required", "holds"],
                    rows))
    write_section("statistics_model_error", "Model-error test on simulations (bench_statistics)", body)


def real_sets():
    """``(name, loader)`` for every real development set."""
    sets = []

    def opencv(side):
        def load():
            from raycal.detect import detect_images
            from raycal.targets import chessboard
            paths = sorted((DATA / "opencv_samples").glob(f"{side}*.jpg"))
            return detect_images(paths, chessboard(9, 6, 0.025))
        return load
    sets.append(("opencv_samples left", opencv("left")))
    sets.append(("opencv_samples right", opencv("right")))
    for cam in ("Fisheye2", "KaidanOmni", "MiniOmni", "Ladybug"):
        p = DATA / "ocamcalib" / cam / "urban_subpixel.obs.json"
        sets.append((f"ocamcalib {cam}", lambda p=p: observations.load(p)))
    sets.append(("omnidir_tutorial", lambda: observations.load(DATA / "omnidir_tutorial" / "omni_calib.obs.json")))
    for split in ("ov_plane", "ov_cube"):
        p = DATA / "babelcalib" / split / "train.obs.json"
        sets.append((f"babelcalib {split} train", lambda p=p: observations.load(p)))
    return sets


def _core_loaded() -> bool:
    import importlib.util
    return importlib.util.find_spec("raycal.core._models") is not None


def warp_cell(res):
    """The board warp of a result as the table shows it: per planar target the estimated sags
    ``sx ± σx, sy ± σy`` mm, or ``flat (p)`` where ``--warp auto`` kept it flat."""
    warp = res.model.metadata.get("warp") or {}
    if not warp:
        return "no planar target"
    out = []
    for t, w in sorted(warp.items()):
        if w.get("estimated"):
            (sx, sy), (ex, ey) = w["sag_mm"], w["sigma_mm"]
            txt = f"{sx:+.3f} ± {ex:.3f}, {sy:+.3f} ± {ey:.3f} mm"
        else:
            txt = f"flat (p = {w['p_value']:.2g})"
        out.append(txt if len(warp) == 1 else f"{t}: {txt}")
    return "; ".join(out)


def _real_row(name, obs, model):
    """One row of the real-data table: ``model`` calibrated on the set ``name``."""
    t = time.perf_counter()
    note = ""
    try:
        res = calibrate(obs, model)
    except InputError:
        try:
            res = calibrate(obs, model, force=True)
            note = " (broken fit, forced)"
        except InputError as e2:
            return [name, model, f"fails: {str(e2)[:70]}"] + [""] * 9
        except np.linalg.LinAlgError as e2:     # a solver failure is reported, not hidden
            return [name, model, f"fails: LinAlgError in the solver: {e2}"] + [""] * 9
    except np.linalg.LinAlgError as e:
        return [name, model, f"fails: LinAlgError in the solver: {e}"] + [""] * 9
    dt = time.perf_counter() - t
    sn = res.info.get("snooping") or {"points": [], "views": [], "test": ""}
    rob = sum(p["stage"] == "robust" for p in sn["points"])
    snp = sum(p["stage"] == "snooping" for p in sn["points"])
    try:
        me = model_error(res)
        verdict = f"{me['verdict']} (p = {me['p_value']:.2g})"
        sysx = f"{me['systematic_px']:.3f}"
    except InputError:
        verdict, sysx = "not testable", ""
    return [name, model + note, f"{res.rms_px:.4f}", f"{res.sigma0:.4g}"
            + ("" if res.sigma_known else " px"), res.n_points, f"{rob} / {snp}",
            len(sn["views"]), sn["test"], verdict, sysx, warp_cell(res), f"{dt:.1f}"]


def real_section(models=REAL_MODELS):
    rows = []
    for name, load in real_sets():
        if ONLY and name not in ONLY and not any(o.startswith(name + "|") for o in ONLY):
            continue
        got = {}

        def data():                      # loaded (detected) once, and only when computed
            if "obs" not in got:
                got["obs"] = load()
            return got["obs"]
        try:
            for model in models:
                if ONLY and name not in ONLY and f"{name}|{model}" not in ONLY:
                    continue
                row = cached(["real", name, model], lambda: _real_row(name, data(), model))
                if row is None:
                    row = [name, model, "not run (the study's time ran out)"] + [""] * 9
                rows.append(row)
                log(str(row))
        except (InputError, OSError) as e:
            rows.append([name, "", f"cannot load: {e}"] + [""] * 9)
    if ONLY:
        return
    body = ("Default robust calibration (Huber, rejection, board warp `auto`, then data snooping at "
            "α = 5 % family-wise) "
            "on each real development set. *σ̂0*: a-posteriori σ of unit weight (px per coordinate "
            "when the detections carry no covariances); *rejected robust / snooping*: points the "
            "robust stage rejected (each re-tested by its prediction) / points only the snooping "
            "rejected; *model error*: verdict of the per-cell offset test and the systematic error "
            "it estimates, on the residuals of the board as estimated (warp included); *warp*: "
            "the board warp of the default `--warp auto` — sag of the board's centre relative to "
            "its edges along x, y with its σ (mm), or *flat* with the p-value of the flatness "
            "test where the warp is not significant (p ≥ 0.001); *s*: "
            f"wall time of the calibration (compiled core {'loaded' if _core_loaded() else 'absent'}"
            ", shared machine).\n\n"
            + table(["set", "model", "RMS px", "σ̂0", "points", "rejected robust / snooping",
                     "views rejected", "test", "model error", "systematic px", "warp", "s"], rows))
    write_section("statistics_real", "Statistics on the real development sets (bench_statistics)", body)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-only", action="store_true")
    ap.add_argument("--real-only", action="store_true")
    ap.add_argument("--seeds", type=int, default=200, help="model-error null study seeds (≥ 200)")
    ap.add_argument("--section", choices=("snooping", "snooping-warp", "model-error", "real"),
                    help="refresh one section only")
    ap.add_argument("--cache", help="JSON-lines file of computed results: reused, appended to")
    ap.add_argument("--cache-only", action="store_true",
                    help="with --cache: summarise what it holds, compute nothing")
    ap.add_argument("--only", nargs="+", default=(),
                    help="compute only these parts into --cache, write no section: real set "
                         "names (or 'SET|MODEL'), 'PRESET MODEL K' for model-error seeds "
                         "50K…50K+49, 'snooping PRESET COV' for a snooping-warp case")
    a = ap.parse_args()
    global CACHE, ONLY, CACHE_ONLY
    CACHE, ONLY, CACHE_ONLY = a.cache, tuple(a.only), a.cache_only
    run = {"snooping": not a.real_only, "snooping-warp": not a.real_only,
           "model-error": not a.real_only, "real": not a.sim_only}
    if a.section:
        run = {k: k == a.section for k in run}
    if run["snooping"]:
        snooping_section()
    if run["snooping-warp"]:
        snooping_section(cases=SNOOP_WARP_CASES, name="statistics_snooping_warp")
    if run["model-error"]:
        model_error_section(a.seeds)
    if run["real"]:
        real_section()


if __name__ == "__main__":
    main()
