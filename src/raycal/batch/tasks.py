"""One camera = one task: inputs → calibration → held-out evaluation → model file + sha256.

:func:`calibrate_camera` runs on a Dask worker and takes and returns plain data. Bad input of
one camera (unreadable or corrupt files, images without a target, degenerate views, a model not
built) is *returned* as a ``failed`` row with its one-line reason — deterministic, so never
retried; an unexpected exception propagates so that Dask's ``retries`` can rerun the task
(e.g. on a lost worker) and the run records it as an internal failure when retries are spent.

Held-out protocols (``options.holdout``): ``even-odd`` (default; calibrate on views 0, 2, 4, …
and evaluate on 1, 3, 5, … with the intrinsics fixed, :func:`raycal.analysis.evaluate.evaluate`),
``kfold:K`` (:func:`raycal.analysis.evaluate.cross_validate`) or ``none``. The model file itself
is calibrated on all views and written atomically (:func:`raycal.save`) before its hash is taken.
"""
from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np

from ..errors import DegenerateError, InputError, NotBuiltError
from .manifest import CALIBRATE_OPTIONS

#: fewest views for an even/odd split (≥ 3 views to calibrate on and ≥ 3 to evaluate)
MIN_HOLDOUT_VIEWS = 6


def _one_line(e) -> str:
    return " ".join(str(e).split())


def target_from_spec(spec: str):
    """``chessboard:COLSxROWS:SPACING`` | ``charuco:SXxSY:SQUARE`` | ``circles:COLSxROWS:SPACING``
    (the ``raycal detect --target`` syntax, with that command's default marker size / radius)."""
    from .. import targets
    from ..observations import parse_target_spec
    kind, cols, rows, spacing = parse_target_spec(str(spec))
    if kind == "chessboard":
        return targets.chessboard(cols, rows, spacing)
    if kind == "charuco":
        return targets.charuco(cols, rows, spacing, 0.75 * spacing, "DICT_4X4_50")
    if kind == "circles":
        return targets.circle_grid(cols, rows, spacing, 0.25 * spacing)
    raise InputError(f"target {spec!r}: unsupported kind {kind!r}")


def _observations(task: dict):
    from ..detect import detect_images
    from ..observations import load
    if task["source"] == "observations":
        return load(task["observations"])
    obs = detect_images(task["images"], target_from_spec(task["target"]))
    if not obs.views:
        raise InputError(f"the target {task['target']} was found in none of the "
                         f"{len(task['images'])} images")
    return obs


def _stand(task: dict):
    """A test-stand camera: single-shot calibration from its shot(s)
    (:func:`raycal.calibrate.stand.calibrate_stand`); the camera's alignment in the fixture is in
    the model's metadata. One shot leaves no views to hold out."""
    from ..calibrate.stand import calibrate_stand
    from ..observations import load
    from ..targets import standfile
    stand = standfile.load(task["stand"])
    inputs = [load(task["observations"])] if task["observations"] else list(task["images"])
    return calibrate_stand(inputs, stand, task["model"]).calibration


def _holdout(obs, model, protocol: str, kw: dict):
    from ..analysis.evaluate import cross_validate, evaluate
    from ..calibrate import calibrate
    V = len(obs.views)
    if protocol == "none":
        return None, "none"
    if protocol == "even-odd":
        if V < MIN_HOLDOUT_VIEWS:
            return None, f"none ({V} views < {MIN_HOLDOUT_VIEWS} for even-odd)"
        try:
            res = calibrate(obs.subset(range(0, V, 2)), model, **kw)
        except DegenerateError as e:    # the half-data fit is refused: no held-out figure, say why
            return None, f"even-odd: the fit to the even views failed ({_one_line(e)})"
        return evaluate(res.model, obs.subset(range(1, V, 2)))["rms_px"], "even-odd"
    if protocol.startswith("kfold:"):
        try:
            k = int(protocol.split(":", 1)[1])
        except ValueError:
            raise InputError(f"options.holdout {protocol!r}: give kfold:K with an integer K") from None
        return cross_validate(obs, model, k=k, **kw)["rms_px"], f"kfold:{k}"
    raise InputError(f"options.holdout {protocol!r}: choose even-odd, kfold:K or none")


def _worker_name() -> str | None:
    try:
        from distributed import get_worker
        return str(get_worker().name)
    except (ImportError, ValueError):
        return None


def file_sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def calibrate_camera(task: dict) -> dict:
    """Run one camera (a :meth:`CameraSpec.to_task` dict plus ``input_sha256``); returns the
    database row as a dict."""
    import raycal
    from ..calibrate import calibrate
    row = {"camera_id": task["id"], "serial": task.get("serial"), "model": task["model"],
           "input_sha256": task["input_sha256"], "raycal_version": raycal.__version__,
           "worker": _worker_name()}
    timings = {}
    t0 = time.perf_counter()
    try:
        if task.get("problem"):
            raise InputError(task["problem"])
        opts = dict(task.get("options") or {})
        protocol = str(opts.pop("holdout", "even-odd"))
        kw = {k: v for k, v in opts.items() if k in CALIBRATE_OPTIONS}
        t = time.perf_counter()
        if task["source"] == "stand":
            res = _stand(task)
            timings["calibrate_s"] = time.perf_counter() - t
            heldout, protocol = None, "none (single shot)"
        else:
            obs = _observations(task)
            timings["inputs_s"] = time.perf_counter() - t
            t = time.perf_counter()
            res = calibrate(obs, task["model"], **kw)
            timings["calibrate_s"] = time.perf_counter() - t
        if not res.converged:
            raise DegenerateError(f"the calibration did not converge (RMS {res.rms_px:.3g} px)")
        if task["source"] != "stand":
            t = time.perf_counter()
            heldout, protocol = _holdout(obs, task["model"], protocol, kw)
            timings["heldout_s"] = time.perf_counter() - t
    except (InputError, DegenerateError, NotBuiltError, np.linalg.LinAlgError) as e:
        kind = ("not-built" if isinstance(e, NotBuiltError) else
                "degenerate" if isinstance(e, (DegenerateError, np.linalg.LinAlgError)) else "input")
        timings["total_s"] = time.perf_counter() - t0
        row.update(status="failed", error_kind=kind, error=_one_line(e), timings=timings)
        return row
    m = res.model
    cov = m.covariance
    sd = (np.sqrt(np.clip(np.diag(cov), 0, None)) if cov is not None
          else np.full(m.n_params, np.nan))
    names = list(m.names())
    m.metadata = dict(m.metadata or {}, camera_id=task["id"], serial=task.get("serial"),
                      rms_px=float(res.rms_px), heldout_rms_px=heldout, heldout=protocol,
                      views=int(res.views_used), raycal_version=raycal.__version__)
    t = time.perf_counter()
    out = Path(task["output"])
    out.parent.mkdir(parents=True, exist_ok=True)
    raycal.save(m, out)                       # atomic + fsync: durable before the row exists
    sha = file_sha256(out)
    timings["save_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    row.update(status="ok", error_kind=None, error=None, model=m.kind, model_path=str(out),
               model_sha256=sha, rms_px=float(res.rms_px), heldout_rms_px=heldout,
               heldout=protocol, views=int(res.views_used), points=int(res.n_points),
               parameters={n: float(v) for n, v in zip(names, m.params)},
               sigmas={n: (float(s) if np.isfinite(s) else None) for n, s in zip(names, sd)},
               timings=timings)
    return row
