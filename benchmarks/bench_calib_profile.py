"""Where a default calibration's CPU time goes (issue 17): exclusive CPU time per pipeline stage.

For the three rows of ``bench_speed`` (kannala-brandt on Fisheye2, pinhole and rational on
Ladybug; OCamCalib ``urban_subpixel`` corners, robust defaults, one thread), timers wrapped
around the pipeline's functions charge the process's CPU time (``time.process_time``) to the
innermost running stage (a stage's callees that are stages themselves are charged to those):
initialisation (generic, ray fit, perspective start, nested start, start poses), the joint
robust solves, the board warp ``auto``, data snooping, the target-variance test, covariance,
checks, statistics, and what the CLI adds after ``calibrate`` (model-error test, JSON). Also
the LM runs by problem type with their iteration counts. Best of ``--repeats`` calibrations
by total; the stage table of that calibration.

Run: ``PYTHONPATH=src python benchmarks/bench_calib_profile.py [--repeats N]``.
"""
from __future__ import annotations

import os
import sys
import time
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))
warnings.simplefilter("ignore")

from _report import ROOT, table  # noqa: E402

from raycal import observations  # noqa: E402

DATA = Path(os.environ.get("RAYCAL_DATA") or ROOT.parent / "shared" / "data") / "ocamcalib"
if not DATA.exists():
    DATA = Path("/work/shared/data/ocamcalib")
CASES = [("Fisheye2", "kannala-brandt"), ("Ladybug", "pinhole"), ("Ladybug", "rational")]


class Stages:
    """Exclusive CPU time per stage (the innermost wrapped function running is charged)."""

    def __init__(self):
        self.t = defaultdict(float)
        self.stack = []
        self.lm = defaultdict(lambda: [0, 0, 0.0])     # problem type → runs, iterations, CPU s
        self.undo = []

    def wrap(self, mod, name, stage):
        f = getattr(mod, name)

        def w(*a, **k):
            now = time.process_time()
            if self.stack:
                self.t[self.stack[-1][0]] += now - self.stack[-1][1]
            self.stack.append([stage, now])
            try:
                return f(*a, **k)
            finally:
                end = time.process_time()
                st, t0 = self.stack.pop()
                self.t[st] += end - t0
                if self.stack:
                    self.stack[-1][1] = end
        setattr(mod, name, w)
        self.undo.append((mod, name, f))

    def wrap_lm(self, mod):
        f = mod.levenberg_marquardt

        def w(problem, *a, **k):
            t0 = time.process_time()
            out = f(problem, *a, **k)
            e = self.lm[type(problem).__name__]
            e[0] += 1
            e[1] += int(out[3])
            e[2] += time.process_time() - t0
            return out
        mod.levenberg_marquardt = w
        self.undo.append((mod, "levenberg_marquardt", f))

    def restore(self):
        for mod, name, f in reversed(self.undo):
            setattr(mod, name, f)


def profile_once(obs, model):
    import raycal.analysis.model_error as me
    import raycal.analysis.statistics as stats
    import raycal.calibrate as cal
    import raycal.calibrate.domain as domain
    import raycal.calibrate.init as init
    import raycal.calibrate.nested as nested
    import raycal.calibrate.pose as pose
    import raycal.calibrate.quality as quality
    import raycal.calibrate.snooping as snooping
    import raycal.calibrate.target_variance as tv
    import raycal.calibrate.warp as warp
    import raycal.calibrate.zhang as zhang
    import raycal.solver.lm as lm
    S = Stages()
    S.wrap(init, "generic_init", "init: generic (centre grid, linear fits)")
    S.wrap(init, "fit_model_to_rays", "init: model fit to the rays")
    S.wrap(zhang, "perspective_start", "init: perspective start (Zhang)")
    S.wrap(nested, "nested_start", "init: nested start (glue)")
    S.wrap(pose, "estimate_poses", "init: start poses (PnP hypotheses + LM)")
    S.wrap(cal, "_refine", "robust joint solve (rounds + polish)")
    S.wrap(warp, "_refine_targets", "board warp auto (test + re-solve)")
    S.wrap(snooping, "snoop", "data snooping")
    S.wrap(tv, "estimate_target_sigma", "target-variance test")
    S.wrap(lm, "_covariance", "covariance")
    for n in ("check_view_geometry", "detection_scatter", "fit_failure"):
        S.wrap(quality, n, "checks (geometry, scatter, broken fit)")
    S.wrap(cal, "_check_parallel", "checks (geometry, scatter, broken fit)")
    S.wrap(stats, "report", "statistics report + domain")
    S.wrap(domain, "outside_domain", "statistics report + domain")
    S.wrap_lm(lm)
    try:
        t0 = time.process_time()
        res = cal.calibrate(obs, model)
        total = time.process_time() - t0
        t1 = time.process_time()
        me.model_error(res)
        t_me = time.process_time() - t1
        t1 = time.process_time()
        import json
        json.dumps(res.to_json(), default=str)
        t_js = time.process_time() - t1
    finally:
        S.restore()
    tt = dict(S.t)
    tt["calibrate glue (start selection, result)"] = total - sum(tt.values())
    return total, tt, dict(S.lm), res, t_me, t_js


def main():
    repeats = int(sys.argv[sys.argv.index("--repeats") + 1]) if "--repeats" in sys.argv else 3
    from raycal.calibrate import calibrate
    out = {}
    with threadpool_limits(1):
        for cam, model in CASES:
            obs = observations.load(DATA / cam / "urban_subpixel.obs.json")
            from raycal.analysis.model_error import model_error
            model_error(calibrate(obs, model))        # warm-up (imports, caches)
            best = None
            for _ in range(repeats):
                r = profile_once(obs, model)
                if best is None or r[0] < best[0]:
                    best = r
            out[(cam, model)] = best
            total, tt, lmr, res, t_me, t_js = best
            print(f"{cam} {model}: {total * 1e3:.0f} ms CPU, RMS {res.rms_px:.4f} / "
                  f"{res.n_outliers}, {res.info['iterations']} it; model_error {t_me * 1e3:.0f} ms, "
                  f"JSON {t_js * 1e3:.0f} ms", flush=True)
            for k, (n, it, t) in sorted(lmr.items(), key=lambda kv: -kv[1][2]):
                print(f"    LM {k}: {n} runs, {it} iterations, {t * 1e3:.0f} ms", flush=True)
    stages = sorted({s for v in out.values() for s in v[1]},
                    key=lambda s: -max(v[1].get(s, 0) for v in out.values()))
    rows = [[s] + [f"{v[1].get(s, 0) * 1e3:.0f} ({100 * v[1].get(s, 0) / v[0]:.0f} %)"
                   for v in out.values()] for s in stages]
    rows.append(["**total `calibrate`**"] + [f"**{v[0] * 1e3:.0f}**" for v in out.values()])
    rows.append(["LM runs / iterations / CPU ms (inside the stages above)"] + [
        f"{sum(e[0] for e in v[2].values())} / {sum(e[1] for e in v[2].values())} / "
        f"{sum(e[2] for e in v[2].values()) * 1e3:.0f}" for v in out.values()])
    rows.append(["CLI after `calibrate`: model-error test / JSON"] + [
        f"{v[4] * 1e3:.0f} / {v[5] * 1e3:.0f}" for v in out.values()])
    print(table(["stage (exclusive CPU ms)"] + [f"{c} {m}" for c, m in out], rows))


if __name__ == "__main__":
    main()
