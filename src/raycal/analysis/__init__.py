"""Held-out evaluation, cross-validation, model comparison, residual statistics, uncertainty maps."""
from .evaluate import cross_validate, evaluate
from .select import select_model
from .uncertainty import projection_covariance, residual_stats, uncertainty_map

__all__ = ["evaluate", "cross_validate", "select_model", "projection_covariance", "uncertainty_map",
           "residual_stats"]
