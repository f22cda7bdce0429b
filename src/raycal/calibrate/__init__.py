"""Pipelines that turn observations into models (parametric, generic surface, free-function, test stand)."""
