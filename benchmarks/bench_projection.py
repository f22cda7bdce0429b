"""Projection and back-projection throughput of raycal's OpenCV-equivalent models against OpenCV,
measured in the same run, plus the round-trip accuracy of each back projection.

    PYTHONPATH=src python3 benchmarks/bench_projection.py [--n 100000] [--repeat 3]

For each model (its ``example`` parameters and image size) N pixels are drawn uniformly over the
image; those the model back-projects define the test rays, and points 1–10 m along them the
projection input. References: ``cv2.projectPoints`` / ``cv2.undistortPoints`` (pinhole family),
``cv2.fisheye.projectPoints`` / ``cv2.fisheye.undistortPoints`` (kannala-brandt),
``cv2.omnidir.projectPoints`` / ``cv2.omnidir.undistortPoints`` (mei; also the nearest OpenCV
analogue of the other sphere models, double-sphere and eucm, which OpenCV lacks — for those the
OpenCV column times cv2.omnidir on the unified model with matching xi = 1, so it is a speed
reference only). OpenCV's undistortion runs with its default iteration criteria, as users call it.
Timings are best-of-``repeat``; ratios are raycal throughput / OpenCV throughput (> 1: raycal
faster). OpenCV's Python ``projectPoints`` variants always compute their Jacobians as well, so
raycal's projection is timed both without and with (point and parameter) Jacobians. Round-trip error: max |project(backproject(q)) − q| over the valid pixels, for OpenCV
through its own projectPoints (only where the true ray has z > 0.1, since OpenCV returns z = 1
normalised coordinates).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._report import table, write_section  # noqa: E402
from raycal.models import _native, registry  # noqa: E402

#: models whose non-Jacobian paths run the compiled kernels (raycal.core._models)
NATIVE = {"pinhole", "rational", "rational-thinprism", "rational-tilted", "kannala-brandt", "mei"}
MODELS = ["pinhole", "rational", "rational-thinprism", "rational-tilted", "kannala-brandt",
          "mei", "double-sphere", "eucm"]
Z3 = np.zeros(3)


def best(fn, repeat):
    t = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        t = min(t, time.perf_counter() - t0)
    return t, out


def opencv_pair(m):
    """(project(P) -> uv, unproject(uv) -> (x/z, y/z)) through OpenCV for model m."""
    if m.kind in ("pinhole", "rational", "rational-thinprism", "rational-tilted"):
        o = m.to_opencv()
        K, D = o["K"], o["dist"]
        return (lambda P: cv2.projectPoints(P, Z3, Z3, K, D)[0][:, 0],
                lambda q: cv2.undistortPoints(q[:, None], K, D)[:, 0], True)
    if m.kind == "kannala-brandt":
        o = m.to_opencv()
        K, D = o["K"], o["dist"]
        return (lambda P: cv2.fisheye.projectPoints(P[:, None], Z3, Z3, K, D)[0][:, 0],
                lambda q: cv2.fisheye.undistortPoints(q[:, None], K, D)[:, 0], True)
    if m.kind == "mei":
        o = m.to_opencv()
        K, D, xi = o["K"], o["dist"][None], o["xi"]
        exact = True
    else:                                   # speed reference only: unified model with xi = 1
        fx, fy, cx, cy = m.params[:4]
        K = np.array([[2 * fx, 0, cx], [0, 2 * fy, cy], [0, 0, 1.0]])
        D, xi, exact = np.zeros((1, 4)), 1.0, False
    I3 = np.eye(3)
    return (lambda P: cv2.omnidir.projectPoints(P[None], Z3, Z3, K, xi, D)[0][0],
            lambda q: cv2.omnidir.undistortPoints(q[None], K, D, np.array([[xi]]), I3)[0], exact)


def run(n, repeat, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for name in MODELS:
        m = registry.get(name).example_model()
        w, h = m.image_size
        q = np.stack([rng.uniform(-0.5, w - 0.5, n), rng.uniform(-0.5, h - 0.5, n)], -1)
        L = m.backproject(q)
        ok = np.all(np.isfinite(L), -1)
        q, d = q[ok], L[ok, :3]
        P = d * rng.uniform(1, 10, (len(d), 1))
        cv_proj, cv_unproj, exact = opencv_pair(m)

        t_p, _ = best(lambda: m.project(P), repeat)
        t_pj, _ = best(lambda: m.project(P, jacobians=True), repeat)
        t_b, _ = best(lambda: m.backproject(q), repeat)
        native = _native.available() and name in NATIVE
        if native:                          # the NumPy reference implementation of the same model
            with _native.python_only():
                t_bpy, _ = best(lambda: m.backproject(q), repeat)
            saved, _native.threads = _native.threads, 1     # the compiled kernel on one thread
            t_b1, _ = best(lambda: m.backproject(q), repeat)
            _native.threads = saved
        t_pc, _ = best(lambda: cv_proj(P), repeat)
        t_bc, und = best(lambda: cv_unproj(q), repeat)

        err_rc = np.abs(m.project(m.backproject(q)[:, :3]) - q).max()
        if exact:
            front = d[:, 2] > 0.1
            Pc = np.concatenate([und[front], np.ones((front.sum(), 1))], -1)
            err_cv = float(np.nanmax(np.linalg.norm(cv_proj(Pc) - q[front], axis=-1)))
        else:
            err_cv = float("nan")
        k = len(q)
        rows.append([name, f"{ok.mean():.3f}",
                     f"{k / t_p / 1e6:.2f}", f"{k / t_pc / 1e6:.2f}", t_pc / t_p, t_pc / t_pj,
                     f"{k / t_b / 1e6:.2f}", f"{k / t_bc / 1e6:.2f}", t_bc / t_b,
                     f"{t_bc / t_b1:.3g}" if native else "n/a",
                     f"{t_bc / t_bpy:.3g}" if native else "n/a",
                     f"{err_rc:.1e}", "n/a" if not exact else f"{err_cv:.1e}"])
        print(rows[-1], file=sys.stderr)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="pixels drawn per model")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-write", action="store_true", help="print only, leave BENCHMARKS.md")
    a = ap.parse_args(argv)
    rows = run(a.n, a.repeat)
    header = ["model", "valid px", "project Mpt/s", "OpenCV project Mpt/s", "project ratio",
              "project+Jacobians ratio",
              "backproject Mpt/s", "OpenCV undistort Mpt/s", "backproject ratio",
              "1-thread backproject ratio", "NumPy-reference backproject ratio",
              "raycal round trip px", "OpenCV round trip px"]
    body = (f"{a.n} uniform pixels per model (its `example`), best of {a.repeat}. Ratio = raycal "
            "throughput / OpenCV throughput in the same run (> 1: raycal faster). References: "
            "cv2.projectPoints/undistortPoints (pinhole family), cv2.fisheye (kannala-brandt), "
            "cv2.omnidir (mei); double-sphere and eucm have no OpenCV model, their OpenCV columns "
            "time cv2.omnidir as the nearest analogue (speed only). OpenCV's Python "
            "projectPoints functions always compute their Jacobians too (the binding requests "
            "the output), so 'project+Jacobians ratio' (raycal with point and parameter "
            "Jacobians) is the like-for-like column. The Brown family, kannala-brandt and mei "
            "project and back-project without Jacobians through the compiled kernels "
            "(cpp/include/raycal/central_models.hpp, exact safeguarded Newton, 8-pixel SIMD "
            "blocks; automatic threads: both cores at this batch size); '1-thread backproject "
            "ratio' is the same kernel on one thread (OpenCV's undistortion is single-threaded) "
            "and 'NumPy-reference backproject ratio' their NumPy reference implementation, "
            "against the same OpenCV run. Round trip: max "
            "|project(backproject(q)) − q| over the valid pixels (OpenCV: its undistortion with "
            "default criteria, reprojected by OpenCV, rays with z > 0.1).\n\n"
            + table(header, rows))
    print(body)
    if not a.no_write:
        write_section("projection", "Projection / back-projection throughput vs OpenCV", body)


if __name__ == "__main__":
    main()
