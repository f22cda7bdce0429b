"""Simulation laboratory benchmark: exactness of the ray-traced cameras, the thesis's caustic
centre, and rendered-image corner accuracy measured by OpenCV's detector.

Run: ``PYTHONPATH=src python benchmarks/bench_sim.py [--quick]``. Writes the ``sim`` section of
BENCHMARKS.md. References measured in the same run: the thesis value (000 L1811) for the caustic
centre, ``cv2.projectPoints`` for projection timing, ``cv2.findChessboardCornersSB`` (with
``CALIB_CB_ACCURACY``) as the independent corner measurement and its own run time as the timing
reference for rendering.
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
from raycal.geometry import plucker, so3  # noqa: E402
from raycal.observations import chessboard_target  # noqa: E402
from raycal.sim import poses, presets, render  # noqa: E402


def exactness(n):
    rows = []
    K = np.array([[1200.0, 0, 512], [0, 1200.0, 384], [0, 0, 1]])
    for name in ("thesis-hypercatadioptric", "thesis-conic", "thesis-conic-realistic", "thesis-conic-catadioptric"):
        m = presets.camera(name)
        w, h = m.image_size
        q = np.random.default_rng(0).uniform([-0.5, -0.5], [w - 0.5, h - 0.5], (n, 2))
        L = m.backproject(q)
        ok = np.all(np.isfinite(L), -1)
        P = plucker.foot_point(L[ok]) + 5.0 * L[ok, :3]
        t0 = time.perf_counter(); q2 = m.project(P); tr = time.perf_counter() - t0
        Pc = np.random.default_rng(1).uniform([-1, -1, 2], [1, 1, 4], (ok.sum(), 3))
        t0 = time.perf_counter()
        for _ in range(5):
            cv2.projectPoints(Pc, np.zeros(3), np.zeros(3), K, None)
        tc = (time.perf_counter() - t0) / 5
        err = np.linalg.norm(q2 - q[ok], axis=-1)
        rows.append([name, int(ok.sum()), float(np.nanmax(err)), int(np.isnan(err).sum()),
                     f"{tr / max(tc, 1e-9):.0f}×"])
    return table(["preset", "points", "max |project(backproject(q)) − q| px", "failures",
                  "forward time / cv2.projectPoints"], rows)


def caustic():
    m = presets.camera("thesis-hypercatadioptric")
    rows = []
    for step in (1, 2, 8, 84):
        x, y = np.meshgrid(np.arange(0, 1024, float(step)), np.arange(0, 768, float(step)))
        L = m.backproject(np.stack([x.ravel(), y.ravel()], -1))
        Pc = plucker.closest_point(L) * 1000
        d = plucker.point_distance(L, Pc / 1000) * 1000
        rows.append([f"every {step} px", f"({Pc[0]:.4f}, {Pc[1]:.4f}, {Pc[2]:.4f})", float(d.max()),
                     float(Pc[2] - 51.28)])
    return table(["pixel sample", "caustic centre (mm, pinhole frame)", "max ray distance (mm)",
                  "z − thesis 51.28 mm"], rows)


def detection(n_views):
    cam = presets.camera("thesis-pinhole")
    tg = chessboard_target(9, 6, 0.04)
    P = poses.hemispheres(cam, tg, n_views, (0.6, 0.8, 1.0), max_tilt_deg=50, seed=4)
    rows = []
    for noise in (0.0, 0.5, 2.0):
        errs, tr, td, found = [], 0.0, 0.0, 0
        for k, p in enumerate(P):
            t0 = time.perf_counter()
            res = render.render_target(cam, tg, p[:3], p[3:], supersample=2, blur_sigma=0.7,
                                       noise_sigma=noise, seed=k)
            tr += time.perf_counter() - t0
            t0 = time.perf_counter()
            ok, c = cv2.findChessboardCornersSB(res.image, (9, 6), flags=cv2.CALIB_CB_ACCURACY)
            td += time.perf_counter() - t0
            if not ok:
                continue
            found += 1
            c = c.reshape(-1, 2)
            d = np.linalg.norm(c[:, None] - res.pixels[None], axis=-1)
            errs.append(d.min(1))
        e = np.concatenate(errs) if errs else np.array([np.nan])
        rows.append([noise, f"{found}/{len(P)}", float(np.median(e)), float(np.percentile(e, 95)),
                     float(e.max()), f"{tr / max(td, 1e-9):.1f}×"])
    return table(["sensor noise σ (grey levels)", "boards found", "median error px", "p95 px",
                  "max px", "render time / SB time"], rows)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    n = 2000 if a.quick else 20000
    v = 4 if a.quick else 12
    body = ("Ray-traced catadioptric presets: forward projection (multi-start Gauss–Newton) against "
            "exact back projection (reflection), points 5 m along random pixels' rays.\n\n"
            + exactness(n)
            + "\nCaustic centre of `thesis-hypercatadioptric` (least-squares point of all rays; "
              "thesis 000 L1811: (0, 0, 51.28) mm). The value depends on the pixel sample.\n\n"
            + caustic()
            + f"\nRendered `thesis-pinhole` boards (9×6, 40 mm, {v} poses on hemispheres, tilt ≤ 50°, "
              "supersample 2, blur σ 0.7 px) measured by OpenCV `findChessboardCornersSB` "
              "(CALIB_CB_ACCURACY) against the exact corner projections.\n\n"
            + detection(v))
    write_section("sim", "Simulation laboratory (issue 3)", body)
    print(body)


if __name__ == "__main__":
    main()
