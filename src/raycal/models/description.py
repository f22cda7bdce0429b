"""A model's description as the model file's JSON object (:mod:`raycal.io.modelfile` writes and
reads it): a layer of :mod:`raycal.models`, because a model that wraps another (the free-function
model, the simulated blob camera) keeps its base model's description in its config."""
from __future__ import annotations

import numpy as np

FORMAT = "raycal-model/1"


def to_dict(model) -> dict:
    """The model file's JSON object of ``model`` (without the sidecar's ``arrays`` entry)."""
    return {
        "format": FORMAT,
        "model": model.kind,
        "image_size": list(model.image_size),
        "parameters": model.param_dict(),
        "units": {"pixels": "px (CONVENTIONS §1: (0, 0) is the centre of the top-left pixel)",
                  "lengths": "m", "parameters": model.param_units()},
        "config": model.config,
        # rows of parameters the data cannot determine (σ = inf, correlations NaN) as null
        # a model may keep a large covariance in its binary sidecar (json_covariance() → None)
        "covariance": (lambda c: None if c is None else
                       [[float(x) if np.isfinite(x) else None for x in row] for row in c])(
            model.json_covariance() if hasattr(model, "json_covariance") else model.covariance),
        "metadata": model.metadata,
    }
