"""The sparse Gauss-Newton / Levenberg-Marquardt engine (Schur complement over poses, robust loss, solution covariance)."""
