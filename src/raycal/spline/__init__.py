"""Cubic B-spline curves and tensor-product surfaces: evaluation, least-squares fitting with covariance, inversion."""
