// Small dense symmetric eigen-problems and polar factors, many at a time, for the generic
// initialisation's centre grid (src/raycal/calibrate/init.py): per view the null vector of a
// 6 × 6 Gram matrix and the nearest orthonormal pair of two 3-vectors. LAPACK called once per
// tiny matrix costs more in call overhead than in arithmetic; these are the textbook algorithms
// (cyclic Jacobi, Golub & Van Loan §8.5; the 2 × 2 closed-form inverse square root). Not the
// same bits as LAPACK: equal to round-off. Header-only, no dependencies.
#pragma once

#include <cmath>
#include <cstddef>

namespace raycal {
namespace small_eig {

// Eigenvector of the smallest eigenvalue of the symmetric n × n matrix `a` (row-major, only
// read), by cyclic Jacobi rotations to full precision. `vec` gets n entries of unit norm, the
// largest-magnitude entry positive (LAPACK's sign is arbitrary too). Returns false where the
// matrix is not finite or the sweeps did not converge (the caller falls back to LAPACK).
template <int n>
inline bool min_eigvec(const double* a, double* vec) {
  double A[n][n], V[n][n];
  double fro = 0.0;
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < n; ++j) {
      A[i][j] = a[i * n + j];
      V[i][j] = (i == j) ? 1.0 : 0.0;
      fro += A[i][j] * A[i][j];
    }
  if (!std::isfinite(fro)) return false;
  bool done = false;
  for (int sweep = 0; sweep < 60 && !done; ++sweep) {
    double off = 0.0;
    for (int p = 0; p < n; ++p)
      for (int q = p + 1; q < n; ++q) off += A[p][q] * A[p][q];
    if (off <= 1e-34 * fro) { done = true; break; }
    for (int p = 0; p < n; ++p)
      for (int q = p + 1; q < n; ++q) {
        const double apq = A[p][q];
        if (apq == 0.0) continue;
        // the symmetric Schur rotation that zeroes A[p][q] (Golub & Van Loan Alg. 8.5.1)
        const double tau = (A[q][q] - A[p][p]) / (2.0 * apq);
        const double t = (tau >= 0.0 ? 1.0 : -1.0) / (std::fabs(tau) + std::sqrt(1.0 + tau * tau));
        const double c = 1.0 / std::sqrt(1.0 + t * t), s = t * c;
        for (int k = 0; k < n; ++k) {            // A ← A J (columns p, q)
          const double akp = A[k][p], akq = A[k][q];
          A[k][p] = c * akp - s * akq;
          A[k][q] = s * akp + c * akq;
        }
        for (int k = 0; k < n; ++k) {            // A ← Jᵀ A (rows p, q)
          const double apk = A[p][k], aqk = A[q][k];
          A[p][k] = c * apk - s * aqk;
          A[q][k] = s * apk + c * aqk;
        }
        A[p][q] = A[q][p] = 0.0;
        for (int k = 0; k < n; ++k) {            // V ← V J
          const double vkp = V[k][p], vkq = V[k][q];
          V[k][p] = c * vkp - s * vkq;
          V[k][q] = s * vkp + c * vkq;
        }
      }
  }
  if (!done) return false;
  int m = 0;
  for (int i = 1; i < n; ++i)
    if (A[i][i] < A[m][m]) m = i;
  double nrm = 0.0, big = 0.0;
  int ib = 0;
  for (int k = 0; k < n; ++k) {
    nrm += V[k][m] * V[k][m];
    if (std::fabs(V[k][m]) > big) { big = std::fabs(V[k][m]); ib = k; }
  }
  const double sc = (V[ib][m] < 0.0 ? -1.0 : 1.0) / std::sqrt(nrm);
  for (int k = 0; k < n; ++k) vec[k] = V[k][m] * sc;
  return true;
}

// The orthonormal 3 × 2 matrix nearest to `a` (row-major 3 × 2) in the Frobenius norm, the
// polar factor a (aᵀa)^(-1/2) = U Vᵀ of its thin SVD, by the closed-form inverse square root
// of the 2 × 2 Gram matrix: S^(-1/2) = [[d + s, −b], [−b, a + s]] / (s·t), s = √det S,
// t = √(tr S + 2s). Returns false where the columns are (nearly) dependent or not finite.
inline bool polar32(const double* a, double* out) {
  const double g11 = a[0] * a[0] + a[2] * a[2] + a[4] * a[4];
  const double g12 = a[0] * a[1] + a[2] * a[3] + a[4] * a[5];
  const double g22 = a[1] * a[1] + a[3] * a[3] + a[5] * a[5];
  const double det = g11 * g22 - g12 * g12, tr = g11 + g22;
  if (!(std::isfinite(det) && std::isfinite(tr)) || !(det > 1e-8 * tr * tr)) return false;
  const double s = std::sqrt(det), t = std::sqrt(tr + 2.0 * s), f = 1.0 / (s * t);
  const double m11 = (g22 + s) * f, m12 = -g12 * f, m22 = (g11 + s) * f;
  for (int r = 0; r < 3; ++r) {
    const double x = a[2 * r], y = a[2 * r + 1];
    out[2 * r] = x * m11 + y * m12;
    out[2 * r + 1] = x * m12 + y * m22;
  }
  return true;
}

}  // namespace small_eig
}  // namespace raycal
