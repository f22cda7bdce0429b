"""Run a manifest on ``dask.distributed`` and record every camera as its task ends.

Resumable and idempotent: a camera is skipped when its recorded row has the same input hash
(:meth:`CameraSpec.content_hash`: inputs' bytes + model + options) and is either ``ok`` with its
model file still matching the recorded sha256, or a deterministic failure (bad input, degenerate,
not built). Internal failures and changed cameras are run again; their row is replaced. Rows are
written by this process only, one transaction per camera, as soon as that camera's task ends — a
killed run loses at most the cameras in flight.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

from ..errors import InputError
from .db import Database
from .manifest import Manifest, load_manifest
from .tasks import _one_line, calibrate_camera, file_sha256

DETERMINISTIC = ("input", "degenerate", "not-built")


def _up_to_date(row, sha: str) -> bool:
    if row is None or row.input_sha256 != sha:
        return False
    if row.status == "failed":
        return row.error_kind in DETERMINISTIC
    try:
        return row.model_sha256 == file_sha256(row.model_path)
    except (OSError, TypeError):
        return False


def _client(client, scheduler, workers):
    """(client, things to close): the given client, one connected to ``scheduler``, or a
    LocalCluster of ``workers`` single-threaded worker processes (no dashboard)."""
    if client is not None:
        return client, []
    from distributed import Client, LocalCluster
    if scheduler:
        try:
            c = Client(scheduler, timeout="30s")
        except (OSError, TimeoutError) as e:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({_one_line(e)}); start "
                             "one with `dask scheduler` and workers with `dask worker ADDR`") from None
        return c, [c]
    n = int(workers or min(2, os.cpu_count() or 1))
    if n < 1:
        raise InputError("--workers must be at least 1")
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=None, scheduler_port=0)
    c = Client(cluster)
    return c, [c, cluster]


def run(manifest, db, *, client=None, scheduler: str | None = None, workers: int | None = None,
        retries: int = 0, on_result=None) -> dict:
    """Calibrate the cameras of ``manifest`` (a path or :class:`Manifest`) into ``db`` (a URL or
    :class:`Database`). ``client``: an existing ``distributed.Client``; else ``scheduler`` (e.g.
    ``tcp://host:8786``); else a LocalCluster with ``workers`` processes. ``retries``: Dask
    retries of a task that raised (lost worker, internal error). ``on_result(row)`` is called
    after each row is committed. Returns ``{"cameras", "ok", "failed", "skipped"}``: ``ok`` and
    ``failed`` count the manifest's cameras by their recorded status after the run (skipped
    ones included), ``skipped`` those not rerun."""
    m = manifest if isinstance(manifest, Manifest) else load_manifest(manifest)
    if int(retries) < 0:
        raise InputError("--retries must be ≥ 0")
    database = db if isinstance(db, Database) else Database(db)
    import raycal
    status = {}
    skipped = 0
    todo = []

    def record(row):
        database.record(row)
        status[row["camera_id"]] = row["status"]
        if on_result is not None:
            on_result(row)

    for cam in m.cameras:
        try:
            sha = cam.content_hash()
        except InputError as e:
            record({"camera_id": cam.id, "serial": cam.serial, "input_sha256": "", "status":
                    "failed", "error_kind": "input", "error": _one_line(e), "model": cam.model,
                    "raycal_version": raycal.__version__, "timings": {}})
            continue
        row = database.get(cam.id)
        if _up_to_date(row, sha):
            status[cam.id] = row.status
            skipped += 1
            continue
        todo.append(dict(cam.to_task(), input_sha256=sha))
    if todo:
        from distributed import as_completed
        c, close = _client(client, scheduler, workers)
        try:
            stamp = int(time.time() * 1e3)       # keys unique per run, never reused results
            futs = {}
            for task in todo:
                f = c.submit(calibrate_camera, task, retries=int(retries), pure=False,
                             key=f"raycal-{task['id']}-{task['input_sha256'][:12]}-{stamp}")
                futs[f] = task
            for f in as_completed(list(futs)):
                task = futs[f]
                try:
                    row = f.result()
                except Exception as e:      # raised in the task after its retries: internal
                    row = {"camera_id": task["id"], "serial": task.get("serial"),
                           "input_sha256": task["input_sha256"], "status": "failed",
                           "error_kind": "internal", "model": task["model"],
                           "error": f"internal error: {type(e).__name__}: {_one_line(e)}",
                           "raycal_version": raycal.__version__, "timings": {}}
                record(row)
        finally:
            for obj in close:
                obj.close()
    ok = sum(1 for s in status.values() if s == "ok")
    return {"cameras": len(m.cameras), "ok": ok, "failed": len(status) - ok, "skipped": skipped}

