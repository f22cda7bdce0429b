"""``--model auto``: the model with the lowest k-fold held-out error (:func:`cross_validate`)."""
from __future__ import annotations

import numpy as np

from ..errors import InputError, NotBuiltError

#: the candidate parametric models tried by ``--model auto`` (those that are built)
CANDIDATES = ("pinhole", "rational", "kannala-brandt", "mei", "double-sphere", "eucm", "scaramuzza")


def select_model(obs, candidates=None, *, k=4, seed=0, log=None) -> dict:
    """``{"model": best name, "table": [{"model", "cv_rms_px" | "error"}...]}``."""
    from .evaluate import cross_validate
    from ..models import registry
    cands = list(candidates or CANDIDATES)
    table = []
    from ..progress import track
    for name in track(cands, desc="models"):
        try:
            registry.get(name)
        except NotBuiltError:
            continue
        try:
            cv = cross_validate(obs, name, k=k, seed=seed)
            table.append({"model": name, "cv_rms_px": cv["rms_px"]})
        except InputError as e:
            table.append({"model": name, "cv_rms_px": float("inf"), "error": str(e)})
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as e:
            table.append({"model": name, "cv_rms_px": float("inf"), "error": f"{type(e).__name__}: {e}"})
        if log:
            log(f"{name}: held-out {table[-1]['cv_rms_px']:.4f} px")
    ok = [t for t in table if np.isfinite(t["cv_rms_px"])]
    if not ok:
        raise InputError("no candidate model could be calibrated on these observations")
    best = min(ok, key=lambda t: t["cv_rms_px"])
    return {"model": best["model"], "table": table}
