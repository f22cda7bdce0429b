"""A simulated fleet for tests and benchmarks: ``n`` cameras of one design with per-camera
manufacturing jitter of the true model, written as observation files plus a manifest."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def simulate_fleet(folder, n: int, *, preset: str = "thesis-fisheye190", views: int = 8,
                   jitter: float = 0.01, centre_jitter_px: float = 3.0, noise: float = 0.3,
                   model: str = "kannala-brandt", seed: int = 0, manifest: str = "fleet.json"):
    """Write ``cam-NNN.json`` observation files and a JSON manifest in ``folder``; returns
    ``(manifest_path, truths)`` with each camera's true model. Focal lengths scale by
    ``1 + N(0, jitter)``, the principal point moves by ``N(0, centre_jitter_px)``."""
    from ..observations import save
    from ..sim.presets import camera, simulate
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    base = camera(preset)
    truths, cams = {}, []
    for k in range(n):
        cid = f"cam-{k:03d}"
        p = np.array(base.params, float)
        names = list(base.names())
        for i, nm in enumerate(names):
            if nm in ("fx", "fy", "f"):
                p[i] *= 1.0 + rng.normal(0.0, jitter)
            elif nm in ("cx", "cy"):
                p[i] += rng.normal(0.0, centre_jitter_px)
        truth = type(base)(p, base.image_size, config=base.config)
        sim = simulate(truth, views=views, noise=noise, seed=seed * 100003 + k, scene=preset)
        save(sim.observations, folder / f"{cid}.json")
        truths[cid] = truth
        cams.append({"id": cid, "serial": f"SN{seed:02d}{k:05d}", "observations": f"{cid}.json",
                     "model": model})
    path = folder / manifest
    path.write_text(json.dumps({"output": "models", "cameras": cams}, indent=1))
    return path, truths
