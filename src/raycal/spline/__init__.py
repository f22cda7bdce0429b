"""Cubic B-spline curves and tensor-product surfaces of any control-point dimension (000 §2.3):
basis and derivatives (:mod:`.basis`), evaluation (:mod:`.tensor`), least-squares approximation
with control-point and spline-point covariance (:mod:`.fit`), Newton point inversion with its
covariance (:mod:`.invert`). The hot loops (batch surface evaluation, the surface camera's back
and forward projection) are in the C++ core, ``raycal.core._spline``."""
from .basis import (design_matrix, ders_basis, find_span, uniform_clamped_knots,
                    uniform_parameters)
from .fit import UncertainCurve, UncertainSurface, fit_curve, fit_surface, smoother
from .invert import (curve_inversion_cov, invert_curve, invert_surface, surface_inversion_cov,
                     surface_inversion_jacobians)
from .tensor import BSplineCurve, BSplineSurface

__all__ = [
    "design_matrix", "ders_basis", "find_span", "uniform_clamped_knots", "uniform_parameters",
    "UncertainCurve", "UncertainSurface", "fit_curve", "fit_surface", "smoother",
    "curve_inversion_cov", "invert_curve", "invert_surface", "surface_inversion_cov",
    "surface_inversion_jacobians", "BSplineCurve", "BSplineSurface",
]
