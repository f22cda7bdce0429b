"""Fleet statistics of a results database: parameter mean/σ over the ``ok`` cameras, outliers.

An outlier is an ``ok`` camera whose RMS, held-out RMS or any parameter lies more than
:data:`OUTLIER_Z` robust standard deviations from the fleet median — the modified z-score
``0.6745 (x − median) / MAD`` of Iglewicz & Hoaglin (1993), who recommend 3.5. Robust statistics,
because a few bad cameras must not hide themselves by inflating the mean and σ. Parameters are
pooled by name over cameras of the fleet's most common model; a statistic needs ≥ 3 cameras.
"""
from __future__ import annotations

from collections import Counter

import numpy as np

from .db import Database

#: Iglewicz & Hoaglin (1993): |modified z| > 3.5 flags an outlier
OUTLIER_Z = 3.5


def _robust_z(x: np.ndarray) -> np.ndarray:
    med = np.median(x)
    mad = np.median(np.abs(x - med))
    if not mad > 0:
        scale = np.mean(np.abs(x - med)) * 1.253314     # MAD = 0: mean absolute deviation
        if not scale > 0:
            return np.zeros_like(x)
        return (x - med) / scale
    return 0.6745 * (x - med) / mad


def summary(db, *, outlier_z: float = OUTLIER_Z) -> dict:
    """The ``raycal fleet --json`` object (CONVENTIONS §3)."""
    database = db if isinstance(db, Database) else Database(db, create=False)
    rows = database.results()
    ok = [r for r in rows if r.status == "ok"]
    kinds = Counter(r.model for r in ok)
    main = kinds.most_common(1)[0][0] if kinds else None
    pool = [r for r in ok if r.model == main]
    params = {}
    flagged = set()
    names = list(pool[0].parameters) if pool else []
    series = {n: [(r.camera_id, r.parameters.get(n)) for r in pool] for n in names}
    series["rms_px"] = [(r.camera_id, r.rms_px) for r in pool]
    series["heldout_rms_px"] = [(r.camera_id, r.heldout_rms_px) for r in pool]
    for name, pairs in series.items():
        pairs = [(c, float(v)) for c, v in pairs if v is not None and np.isfinite(v)]
        if not pairs:
            continue
        x = np.array([v for _, v in pairs])
        if name in names:
            params[name] = {"mean": float(x.mean()),
                            "std": float(x.std(ddof=1)) if len(x) > 1 else None}
        if len(x) >= 3:
            z = _robust_z(x)
            # an RMS is an outlier only when too large; a parameter in either direction
            bad = z > outlier_z if name.endswith("rms_px") else np.abs(z) > outlier_z
            flagged.update(c for (c, _), b in zip(pairs, bad) if b)
    return {"cameras": len(rows), "ok": len(ok), "failed": len(rows) - len(ok),
            "parameters": params, "outliers": sorted(flagged),
            "results": [r.to_json() for r in rows]}
