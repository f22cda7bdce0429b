// The normal-matrix sums of data snooping's hat blocks (src/raycal/solver/redundancy.py
// hat_blocks) in numpy's order, so with numpy's bits (tests/test_hat_sums_native.py): with the
// masked whitened design G (N, d, nf) and H (N, d, nl) of the points (blocks of consecutive
// points, `sizes`),
//   A    = np.einsum("kdi,kdj->ij", G, G)      — one running sum over (k, d) in order from 0,
//   B_b  = _block_sums(np.einsum("kdi,kdj->kij", G, H))  — per point the d-term sum in order,
//          per block its first point's term, the others added in order, then 0 + that,
//   D_b  the same with H, H.
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

namespace raycal {
namespace hat {

inline void sums(const double* G, const double* H, size_t N, size_t d, size_t nf, size_t nl,
                 const int64_t* sizes, size_t nb, double* A, double* Bb, double* Db) {
  for (size_t i = 0; i < nf * nf; ++i) A[i] = 0.0;
  for (size_t k = 0; k < N; ++k)
    for (size_t e = 0; e < d; ++e) {
      const double* g = G + (k * d + e) * nf;
      for (size_t i = 0; i < nf; ++i)
        for (size_t j = 0; j < nf; ++j) A[i * nf + j] += g[i] * g[j];
    }
  std::vector<double> tb(nf * nl), td(nl * nl), ab(nf * nl), ad(nl * nl);
  auto term = [&](size_t k, const double* P, size_t np, const double* Q, size_t nq,
                  double* out) {
    for (size_t i = 0; i < np; ++i)
      for (size_t j = 0; j < nq; ++j) {
        double s = 0.0;
        for (size_t e = 0; e < d; ++e) {
          const double v = P[(k * d + e) * np + i] * Q[(k * d + e) * nq + j];
          s = e == 0 ? v : s + v;
        }
        out[i * nq + j] = s;
      }
  };
  size_t s0 = 0;
  for (size_t b = 0; b < nb; ++b) {
    const size_t n = static_cast<size_t>(sizes[b]);
    double* B = Bb + b * nf * nl;
    double* D = Db + b * nl * nl;
    if (n == 0) {
      for (size_t i = 0; i < nf * nl; ++i) B[i] = 0.0;
      for (size_t i = 0; i < nl * nl; ++i) D[i] = 0.0;
      continue;
    }
    term(s0, G, nf, H, nl, ab.data());
    term(s0, H, nl, H, nl, ad.data());
    for (size_t k = s0 + 1; k < s0 + n; ++k) {
      term(k, G, nf, H, nl, tb.data());
      term(k, H, nl, H, nl, td.data());
      for (size_t i = 0; i < nf * nl; ++i) ab[i] = ab[i] + tb[i];
      for (size_t i = 0; i < nl * nl; ++i) ad[i] = ad[i] + td[i];
    }
    for (size_t i = 0; i < nf * nl; ++i) B[i] = 0.0 + ab[i];
    for (size_t i = 0; i < nl * nl; ++i) D[i] = 0.0 + ad[i];
    s0 += n;
  }
}

}  // namespace hat
}  // namespace raycal
