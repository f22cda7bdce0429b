// A cheap sufficient test for cond2(a) < limit of a symmetric positive definite matrix, ahead of
// the Jacobi eigenvalues of symmetric_corner.hpp's sym_cond_ok: for a > 0,
// lambda_max <= tr(a) and lambda_min >= 1 / tr(a^-1), so cond2(a) <= tr(a) tr(a^-1); tr(a^-1) is
// the squared Frobenius norm of L^-1 (a = L L^T, Cholesky). When the bound is below
// limit the matrix passes; otherwise (or when the Cholesky factorisation fails: not positive
// definite, not finite) the exact test decides. Used with a tenfold margin, so the Jacobi
// test's own round-off cannot disagree with it.
#pragma once

#include <cmath>

namespace raycal {
namespace condbound {

inline bool surely_below(const double* a, int n, double limit) {
  double l[64], inv[64];
  double tr = 0;
  for (int i = 0; i < n; ++i) tr += a[i * n + i];
  if (!(tr > 0) || !std::isfinite(tr)) return false;
  for (int j = 0; j < n; ++j) {
    double d = a[j * n + j];
    for (int k = 0; k < j; ++k) d -= l[j * n + k] * l[j * n + k];
    if (!(d > 0) || !std::isfinite(d)) return false;
    const double ljj = std::sqrt(d);
    l[j * n + j] = ljj;
    for (int i = j + 1; i < n; ++i) {
      double s = a[i * n + j];
      for (int k = 0; k < j; ++k) s -= l[i * n + k] * l[j * n + k];
      l[i * n + j] = s / ljj;
    }
  }
  // L^-1 (lower triangular) column by column, and its squared Frobenius norm
  double fro = 0;
  for (int c = 0; c < n; ++c) {
    for (int i = 0; i < c; ++i) inv[i * n + c] = 0.0;
    inv[c * n + c] = 1.0 / l[c * n + c];
    fro += inv[c * n + c] * inv[c * n + c];
    for (int i = c + 1; i < n; ++i) {
      double s = 0;
      for (int k = c; k < i; ++k) s -= l[i * n + k] * inv[k * n + c];
      inv[i * n + c] = s / l[i * n + i];
      fro += inv[i * n + c] * inv[i * n + c];
    }
  }
  return std::isfinite(fro) && tr * fro < limit;
}

}  // namespace condbound
}  // namespace raycal
