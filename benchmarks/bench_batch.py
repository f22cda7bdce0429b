"""Fleet batch benchmark: throughput (cameras/min) of ``raycal.batch.run`` with 1 and 2 Dask
workers and the scheduling overhead per camera.

Run: ``PYTHONPATH=src python benchmarks/bench_batch.py [--cameras N] [--quick]``. Writes the
``batch`` section of BENCHMARKS.md. The fleet is simulated (``thesis-fisheye190``, 8 views,
kannala-brandt, even/odd held-out). Reference measured in the same run: the same camera tasks
called one after another in this process, without Dask or a database. Overhead per camera =
(batch wall time × workers − Σ task times) / cameras, i.e. the worker time not spent calibrating
(scheduling, serialisation, database commits, hashing); cluster start-up is reported apart.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._report import table, write_section  # noqa: E402
from raycal.batch import load_manifest, run  # noqa: E402
from raycal.batch.db import Database  # noqa: E402
from raycal.batch.simulated import simulate_fleet  # noqa: E402
from raycal.batch.tasks import calibrate_camera  # noqa: E402


def _noop(x):
    return x


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cameras", type=int, default=16)
    ap.add_argument("--quick", action="store_true", help="6 cameras")
    a = ap.parse_args()
    n = 6 if a.quick else a.cameras
    from distributed import Client, LocalCluster
    rows = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        manifest, _ = simulate_fleet(d / "fleet", n, views=8, seed=11)
        m = load_manifest(manifest)
        t0 = time.perf_counter()
        serial = [calibrate_camera(dict(c.to_task(), input_sha256=c.content_hash()))
                  for c in m.cameras]
        t_serial = time.perf_counter() - t0
        assert all(r["status"] == "ok" for r in serial)
        rows.append(["in-process loop (reference)", 1, "-", n / t_serial * 60, 1.0, "-", "-"])
        for workers in (1, 2):
            t0 = time.perf_counter()
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            client = Client(cluster)
            client.run(lambda: __import__("raycal.batch.tasks"))     # warm the workers' imports
            t_start = time.perf_counter() - t0
            url = str(d / f"r{workers}.db")
            t0 = time.perf_counter()
            out = run(manifest, url, client=client)
            wall = time.perf_counter() - t0
            assert out["ok"] == n, out
            busy = sum(r.timings["total_s"] for r in Database(url).results())
            overhead = (wall * workers - busy) / n
            t0 = time.perf_counter()
            client.gather(client.map(_noop, range(200), pure=False))
            noop = (time.perf_counter() - t0) / 200
            client.close()
            cluster.close()
            rows.append([f"raycal.batch.run, LocalCluster", workers, f"{t_start:.1f}",
                         n / wall * 60, t_serial / wall, f"{overhead * 1e3:.0f}",
                         f"{noop * 1e3:.1f}"])
    load = os.getloadavg()[0]
    body = (f"{n} simulated cameras (`thesis-fisheye190` with 1 % focal and 3 px principal-point "
            "jitter, 8 views, 0.3 px noise, kannala-brandt, even/odd held-out), SQLite results "
            "database; each LocalCluster worker is one single-threaded process (Dask sets "
            f"OMP_NUM_THREADS=1 in workers; the reference loop runs with this process's threads). "
            f"Load average at the end: {load:.1f} on {os.cpu_count()} cores.\n\n"
            + table(["run", "workers", "cluster start (s)", "cameras/min", "speed-up vs loop",
                     "overhead per camera (ms)", "empty-task round trip (ms)"], rows)
            + "\nOverhead per camera = (wall × workers − Σ task times) / cameras: the worker time "
            "not spent calibrating (scheduling, transfer, the per-camera database transaction). "
            "On a machine shared with other jobs the speed-up of 2 workers is bounded by the "
            "cores actually free.\n")
    write_section("batch", "Fleet batch calibration (raycal batch)", body)
    print(body)


if __name__ == "__main__":
    main()
