"""Camera models: the interface (:mod:`.base`), the name registry (:mod:`.registry`) and one
small file per model."""
from .base import CameraModel, CentralModel
from .registry import get, names, register

__all__ = ["CameraModel", "CentralModel", "get", "names", "register"]
