"""Held-out evaluation, cross-validation, model comparison, residual statistics, uncertainty maps."""
