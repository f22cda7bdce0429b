"""The sparse Gauss-Newton / Levenberg-Marquardt engine (Schur complement over poses, robust loss,
iterative outlier rejection, solution covariance).

One engine for every estimation in raycal: a :class:`~raycal.solver.problem.ResidualProblem`
supplies residuals and analytic Jacobians for global parameters (intrinsics, spline control
points, a stand pose) and per-block local parameters (board poses); :func:`solve` does the rest.
"""
from .lm import levenberg_marquardt, solve
from .problem import ResidualProblem, Solution

__all__ = ["solve", "levenberg_marquardt", "ResidualProblem", "Solution"]
