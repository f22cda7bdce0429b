"""Throughput and accuracy of the 001 models against their OpenCV equivalents, in the same run,
and the runtime C2W variants of 001 §3.7 (brief target B-RT3).

    PYTHONPATH=src python3 benchmarks/bench_models_001.py [--n 200000] [--repeat 3]

1. Projection / back projection: ``extended-omni`` (A3 = 0) against ``cv2.omnidir`` (the same
   camera), ``brown-fraser`` (C2 = 0) against ``cv2.projectPoints`` / ``cv2.undistortPoints``
   (the same camera), and ``tschebycheff``, ``legendre``, ``fourier``, ``brown-fryer``,
   ``scaramuzza`` (root and inverse-polynomial projection) with ``cv2.projectPoints`` /
   ``cv2.undistortPoints`` on a 5-coefficient camera of similar strength as speed reference.
   Ratios are raycal throughput / OpenCV throughput (> 1: raycal faster). Round-trip error is
   max |project(backproject(q)) − q| over the valid pixels (OpenCV: through its own projection,
   for rays with z > 0.1).
2. C2W per pixel of a 1280×960 image (1.23 Mpx) of a stereographic (a2 = 1) extended-omni camera:
   Eq 3.47 (square-root free), Eq 3.42 + 3.45 (one square root), Eq 3.42 + 3.43 (two), against
   ``cv2.omnidir.undistortPoints`` (iterative); error of each: max |W2C(C2W(q)) − q| (Eq 3.39).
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
from raycal.models import extended_omni as eo  # noqa: E402
from raycal.models.registry import get  # noqa: E402

Z3 = np.zeros(3)


def best(fn, repeat):
    t, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        t = min(t, time.perf_counter() - t0)
    return t, out


def rays(m, n, rng):
    w, h = m.image_size
    q = np.stack([rng.uniform(-0.5, w - 0.5, n), rng.uniform(-0.5, h - 0.5, n)], -1)
    L = m.backproject(q)
    ok = np.all(np.isfinite(L), -1)
    return q[ok], L[ok, :3] * rng.uniform(1, 10, (ok.sum(), 1))


def section_models(n, repeat, rng):
    rows = []
    eom = get("extended-omni")([500.0, 1.1, 641.3, 478.6, -0.05, 0.004, 0.0, 2e-4, -1.5e-4],
                               (1280, 960))
    bfm = get("brown-fraser")([1010.0, 1.0008, 642.1, 478.3, -0.28, 0.09, -0.012, 4e-4, -3e-4, 0.0],
                              (1280, 960))
    mei = eom.to_mei()
    Km, Dm = np.array(mei["K"]), np.array(mei["D"]).reshape(1, 4)
    Kb = np.array([[bfm.params[1] * bfm.params[0], 0, bfm.params[2]], [0, bfm.params[0], bfm.params[3]],
                   [0, 0, 1.0]])
    Db = np.array([bfm.params[4], bfm.params[5], bfm.params[8], bfm.params[7], bfm.params[6]])
    cv_pinhole = (lambda P: cv2.projectPoints(P, Z3, Z3, Kb, Db)[0][:, 0],
                  lambda q: cv2.undistortPoints(q[:, None], Kb, Db)[:, 0])
    cv_omni = (lambda P: cv2.omnidir.projectPoints(P[:, None], Z3, Z3, Km, mei["xi"], Dm)[0][:, 0],
               lambda q: cv2.omnidir.undistortPoints(q[:, None], Km, Dm, np.array([mei["xi"]]), np.eye(3))[:, 0])
    sc = get("scaramuzza").example_model()
    scp = get("scaramuzza")(sc.params, sc.image_size, config=dict(sc.config, projection="inverse-poly"))
    cases = [("extended-omni", eom, cv_omni, "cv2.omnidir (same camera)", eom),
             ("brown-fraser", bfm, cv_pinhole, "cv2 5-coef (same camera)", bfm)]
    for name in ("brown-fryer", "tschebycheff", "legendre", "fourier"):
        cases.append((name, get(name).example_model(), cv_pinhole, "cv2 5-coef (speed ref.)", bfm))
    cases.append(("scaramuzza (roots)", sc, cv_omni, "cv2.omnidir (speed ref.)", eom))
    cases.append(("scaramuzza (inverse poly)", scp, cv_omni, "cv2.omnidir (speed ref.)", eom))
    for name, m, (cvp, cvu), ref, refm in cases:
        q, P = rays(m, n, rng)
        tp, _ = best(lambda: m.project(P), repeat)
        tu, L = best(lambda: m.backproject(q), repeat)
        ok = np.all(np.isfinite(L), -1)
        rt = float(np.max(np.linalg.norm(m.project(L[ok, :3]) - q[ok], axis=-1)))
        qr, Pr = rays(refm, n, rng)
        tcp, _ = best(lambda: cvp(Pr), repeat)
        tcu, und = best(lambda: cvu(qr), repeat)
        # OpenCV returns z = 1 normalised coordinates: compare only rays with z > 0.1
        Pc = np.concatenate([und, np.ones((len(und), 1))], -1)
        keep = np.all(np.isfinite(Pc), -1) & (Pr[:, 2] / np.linalg.norm(Pr, axis=-1) > 0.1)
        rt_cv = float(np.max(np.linalg.norm(cvp(Pc[keep]) - qr[keep], axis=-1)))
        rows.append([name, ref, len(P) / tp / 1e6, (len(P) / tp) / (len(Pr) / tcp),
                     len(q) / tu / 1e6, (len(q) / tu) / (len(qr) / tcu), rt, rt_cv])
    return table(["model", "reference", "project Mpts/s", "ratio vs ref", "backproject Mpts/s",
                  "ratio vs ref", "round trip max px", "ref round trip max px"], rows)


def section_c2w(repeat):
    a1, w, h = 320.0, 1280, 960
    x, y = np.meshgrid(np.arange(w, dtype=np.float64) - 639.5, np.arange(h, dtype=np.float64) - 479.5)
    x, y = x.ravel(), y.ravel()
    closed = eo.angular_c2w(x, y, a1, 1.0, form="3.43")
    rows = []
    K = np.array([[a1, 0, 639.5], [0, a1, 479.5], [0, 0, 1.0]])
    q = np.stack([x + 639.5, y + 479.5], -1)[:, None]
    tref, und = best(lambda: cv2.omnidir.undistortPoints(q, K, np.zeros((1, 4)), np.array([1.0]), np.eye(3)),
                     repeat)
    und = und[:, 0]
    ocv = np.concatenate([und, np.ones((len(und), 1))], -1)
    fwd = closed[:, 2] > 0.1
    xy = np.stack([x, y], -1)
    for label, fn in [("Eq 3.47 (no square root)", lambda: eo.sqrt_free_c2w(x, y, a1)),
                      ("Eq 3.42 + 3.45 (one root)", lambda: eo.angular_c2w(x, y, a1, 1.0, form="3.45")),
                      ("Eq 3.42 + 3.43 (two roots)", lambda: eo.angular_c2w(x, y, a1, 1.0, form="3.43"))]:
        t, d = best(fn, repeat)
        err = np.linalg.norm(eo.angular_w2c(d, a1, 1.0) - xy, axis=-1).max()
        rows.append([label, len(x) / t / 1e6, tref / t, err])
    err_cv = np.linalg.norm(eo.angular_w2c(ocv[fwd], a1, 1.0) - xy[fwd], axis=-1).max()
    rows.append(["cv2.omnidir.undistortPoints (reference)", len(x) / tref / 1e6, 1.0, err_cv])
    fov = np.degrees(2 * np.arccos(closed[:, 2].min()))
    return table(["C2W", "Mpx/s", "speed vs cv2", "max reprojection error px"], rows) + (
        f"\n1280×960 stereographic camera (a1 = {a1} px, a2 = 1), field of view {fov:.0f}° "
        "along the diagonal; cv2's error only over rays with z > 0.1 (it returns z = 1 "
        "normalised coordinates).\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200000)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    body = ("### Projection and back projection\n\n" + section_models(a.n, a.repeat, rng)
            + "\n### C2W variants of 001 §3.7 (B-RT3)\n\n" + section_c2w(a.repeat))
    write_section("models-001", "001 models against OpenCV", body)
    print(body)


if __name__ == "__main__":
    main()
