"""Start values by parameter role (issue 11): every estimable model calibrated from the same start
procedure on (a) the issue's case — a mild pinhole camera (k1 = −0.05, k2 = 0.01) at 4000×3000
and 640×480, principal point 5 % off centre, which not every model can represent exactly — and
(b) a mild camera of each model's own class (the simulation of ``tests/test_init_roles.py``).
σ = 0.1 px per coordinate: a fit that reaches the truth leaves about σ√2 = 0.141 px per point.

Run: ``PYTHONPATH=src python benchmarks/bench_init_roles.py``
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from _report import table, write_section  # noqa: E402
from test_init_roles import ESTIMABLE, SIGMA, SIZES, mild_truth, off_centre  # noqa: E402

from raycal.calibrate import calibrate  # noqa: E402
from raycal.calibrate.synthetic import simulate_views  # noqa: E402
from raycal.errors import DegenerateError  # noqa: E402
from raycal.models import registry  # noqa: E402


def pinhole_truth(w, h):
    c = off_centre(w, h)
    return registry.get("pinhole")([0.9 * w, 0.9 * w, c[0], c[1], -0.05, 0.01, 0, 0, 0], (w, h))


def run(obs, name):
    t = time.perf_counter()
    try:
        r = calibrate(obs, name)
        return f"{r.rms_px:.4f}", time.perf_counter() - t
    except DegenerateError as e:
        return f"fails: {str(e)[:50]}", time.perf_counter() - t


def main():
    rows = []
    for w, h in SIZES:
        obs_p, _ = simulate_views(pinhole_truth(w, h), n_views=8, sigma_px=SIGMA, seed=1,
                                  distance=(0.3, 0.7))
        for name in ESTIMABLE:
            rp, tp = run(obs_p, name)
            obs_o, _ = simulate_views(mild_truth(registry.get(name), w, h), n_views=6, cols=8,
                                      rows=5, spacing=0.035, sigma_px=SIGMA, seed=7)
            ro, to = run(obs_o, name)
            rows.append([f"{w}x{h}", name, rp, ro, f"{tp + to:.1f}"])
            print(*rows[-1], flush=True)
    body = (__doc__.split("\n\n")[0].replace("\n", " ") + "\n\n"
            + table(["image", "model", "RMS px, mild pinhole truth", "RMS px, own-class truth",
                     "wall s (both)"], rows)
            + "\nThe own-class column is the test's Done-when (≤ 1.5 × 0.141 = 0.212 px); the "
              "pinhole column also measures how well each model represents a pinhole lens "
              "(the four angular projections and `fourier` cannot, exactly).\n")
    write_section("init-roles", "Start values by parameter role (bench_init_roles)", body)


if __name__ == "__main__":
    main()
