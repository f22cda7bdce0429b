"""The result of rendering a target (:mod:`.render` for boards, :mod:`.stands` for 3-D point
stands): the image and the exact image positions of the visible points."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RenderResult:
    image: np.ndarray          # (H, W) uint8
    ids: np.ndarray            # (K,) int64 visible point ids
    pixels: np.ndarray         # (K, 2) exact image positions
    coverage: np.ndarray       # (H, W) bool: pixel centre sees the target (incl. margin)
    mosaic: str | None = None
