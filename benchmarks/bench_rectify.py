"""Rectification speed, memory and accuracy: raycal's on-the-fly table runtime vs cv2.remap.

For a 1280×960 camera (OpenCV 5-coefficient pinhole, strong barrel; and the same camera with a
free-function layer of 001 §7.3 blobs), ``rect = Rectifier(model)`` prepares separable tables
once; we time ``rect(image)`` against ``cv2.remap`` with the CV_16SC2 fixed-point maps made from
``rect.maps()`` (``cv2.convertMaps``), mono8 and RGB8, single-threaded (``cv2.setNumThreads(1)``,
``threads=1``) and with all cores, each into a new array and into a given one (``out=`` /
``dst=``: no allocation, no page faults); best of many interleaved runs (the machine is shared:
one thread is timed by the calling thread's CPU time, which a descheduled run does not inflate;
all threads by wall time).
Memory: the runtime's tables vs the CV_16SC2 + CV_16UC1 maps. Accuracy: max / mean absolute
difference to a float64 bilinear remap of the same map, and to the exact float64 model map.

    PYTHONPATH=src python benchmarks/bench_rectify.py [--reps 40]
"""
from __future__ import annotations

import os
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks._report import table, write_section  # noqa: E402


def _image(w, h, channels, seed=0):
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
    base = (base - base.min()) / np.ptp(base)
    img = np.stack([np.roll(base, 31 * c, axis=1) for c in range(channels)], -1) if channels > 1 else base
    return np.round(img * 255).astype(np.uint8)


def best_interleaved(fa, fb, reps=40, clock=time.perf_counter):
    """Best times of ``reps`` alternating single calls of ``fa`` and ``fb`` on ``clock``, and the
    median ratio of adjacent pairs (robust where the best run of either is a rare quiet slot)."""
    ta, tb = [], []
    for _ in range(reps):
        for f, acc in ((fa, ta), (fb, tb)):
            t0 = clock()
            f()
            acc.append(clock() - t0)
    return min(ta), min(tb), float(np.median(np.array(ta) / np.array(tb)))


def cameras():
    from raycal.tables import fit_field
    from raycal.models import registry
    from raycal.models.freefunction import FreeFunctionModel
    pin = registry.get("pinhole")([1000.0, 1000.0, 639.5, 479.5, -0.28, 0.08, 5e-4, -3e-4, -0.01], (1280, 960))
    w, h = pin.image_size

    def blobs(q):
        x, y = q[..., 0], q[..., 1]
        out = np.zeros(q.shape)
        for cx, cy, s in ((0.33 * w, 0.55 * h, 1.0), (0.7 * w, 0.4 * h, -1.0)):
            r = np.hypot(x - cx, y - cy) / 175.0
            out[..., 1] += s * 8.0 * np.where(r < 1, 1 - 3 * r ** 2 + 2 * r ** 3, 0.0)
        return out

    ffm = FreeFunctionModel.wrap(pin, fit_field(blobs, w, h, 16, 4, "svd"))
    return [("pinhole (k1 = −0.28)", pin), ("pinhole+ff (8 px blobs)", ffm)]


def main(argv=None):
    import argparse
    from raycal.runtime.rectify import Rectifier, reference_remap
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=40, help="interleaved runs per timing (best of)")
    reps = ap.parse_args(argv).reps
    threads_all = os.cpu_count() or 1
    rows, acc_rows = [], []
    for label, model in cameras():
        t0 = time.perf_counter()
        rect = Rectifier(model)
        prep = time.perf_counter() - t0
        w, h = rect.size
        mx, my = rect.maps()
        m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        cv_bytes = m1.nbytes + m2.nbytes
        mem = rect.memory()["total_bytes"]
        yy, xx = np.mgrid[0:h, 0:w]
        E = rect.exact_map(np.stack([xx.ravel(), yy.ravel()], 1).astype(float))
        Ex, Ey = E[:, 0].reshape(h, w), E[:, 1].reshape(h, w)
        for ch in (1, 3):
            img = _image(1280, 960, ch)
            buf, cbuf = np.empty_like(img), np.empty_like(img)
            for th in (1, threads_all):
                cv2.setNumThreads(th)
                # one thread runs in the calling thread (raycal threads=1, cv2 setNumThreads(1))
                clock = time.thread_time if th == 1 else time.perf_counter
                for given in (False, True):
                    if given:
                        fa = lambda: rect(img, threads=th, out=buf)                       # noqa: E731
                        fb = lambda: cv2.remap(img, m1, m2, cv2.INTER_LINEAR, dst=cbuf)   # noqa: E731
                    else:
                        fa = lambda: rect(img, threads=th)                                 # noqa: E731
                        fb = lambda: cv2.remap(img, m1, m2, cv2.INTER_LINEAR)             # noqa: E731
                    ta, tb, med = best_interleaved(fa, fb, reps, clock)
                    rows.append([label, "mono8" if ch == 1 else "RGB8", th, "given" if given else "new",
                                 f"{ta * 1e3:.2f}", f"{tb * 1e3:.2f}", f"{ta / tb:.2f}", f"{med:.2f}",
                                 f"{mem}", f"{cv_bytes}",
                                 f"{100 * mem / cv_bytes:.2f} %"])
            out = rect(img).astype(float)
            ref = reference_remap(img, mx, my)
            ref64 = reference_remap(img, Ex, Ey)
            cvo = cv2.remap(img, m1, m2, cv2.INTER_LINEAR).astype(float)
            inner = np.zeros(out.shape[:2], bool)
            inner[2:-2, 2:-2] = True
            valid = inner & (mx >= 0) & (my >= 0) & (mx <= w - 1) & (my <= h - 1)
            d, d64, dcv = (np.abs(a - b)[valid] for a, b in ((out, ref), (out, ref64), (cvo, ref64)))
            acc_rows.append([label, "mono8" if ch == 1 else "RGB8", f"{d.max():.3f}", f"{d.mean():.3f}",
                             f"{d64.max():.3f}", f"{d64.mean():.3f}", f"{dcv.max():.3f}", f"{dcv.mean():.3f}"])
        acc_rows[-1].append(f"n={rect.tables.n}, step {rect.tables.step}, map ≤ {rect.max_error_px:.3f} px, "
                            f"prepared in {prep:.1f} s")
        acc_rows[-2].append("")
    cv2.setNumThreads(-1)
    body = ("Time of `rect(image)` (tables → map on the fly → bilinear) vs `cv2.remap` with CV_16SC2 "
            f"maps from `rect.maps()`, 1280×960, best of {reps} interleaved runs (1 thread: CPU time of "
            "the calling thread; all threads: wall time); output into a new array (`new`) or a given "
            "one (`given`: `out=` / `dst=`); ratio = best / best (< 1: raycal is faster), and the "
            "median ratio of adjacent interleaved pairs. Memory: the runtime's tables (+ row spans) "
            "vs the CV_16SC2 + CV_16UC1 maps. "
            f"Load average at the end of the timings: {os.getloadavg()[0]:.1f}.\n\n")
    body += table(["camera", "image", "threads", "output", "raycal ms", "cv2.remap ms", "ratio", "median pair ratio",
                   "raycal bytes", "cv2 map bytes", "memory"], rows)
    body += ("\nAccuracy in grey levels over the interior where the source is inside the image: "
             "raycal vs a float64 bilinear remap of the same (table) map; raycal vs a float64 remap "
             "of the exact model map; and cv2.remap (1/32 px fixed point) vs that exact remap.\n\n")
    body += table(["camera", "image", "max vs f64(same map)", "mean", "max vs f64(exact map)", "mean",
                   "cv2 max vs exact", "cv2 mean", "tables"], acc_rows)
    write_section("rectify", "Rectification runtime vs cv2.remap (bench_rectify)", body)
    print(body)


if __name__ == "__main__":
    main()
