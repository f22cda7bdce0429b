"""Batch calibration of camera fleets on Dask, with a results database (issue 16).

One camera of a manifest (:mod:`.manifest`) is one task (:mod:`.tasks`): observations or
detection → calibration → held-out evaluation → model file and its sha256. :func:`run` schedules
them on ``dask.distributed`` and records each result in one transaction as its task ends
(:mod:`.db`, SQLite by default, PostgreSQL by URL); :mod:`.fleet` summarises a database.
"""
from .manifest import CameraSpec, Manifest, load_manifest  # noqa: F401


def run(manifest, db, **kw):
    """Calibrate every camera of ``manifest`` into database ``db`` (see :func:`.run.run`)."""
    from .run import run as _run
    return _run(manifest, db, **kw)


def fleet_summary(db, **kw):
    """Fleet statistics of database ``db`` (see :func:`.fleet.summary`)."""
    from .fleet import summary
    return summary(db, **kw)


__all__ = ["run", "fleet_summary", "load_manifest", "Manifest", "CameraSpec"]
