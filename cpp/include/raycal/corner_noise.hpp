// The correlated-noise propagation of raycal.detect.covariance.corner_covariance for one corner:
// sum_d C(d) sum_x u(x) u(x + d)^T over the influence maps u (two channels, compact support in a
// box of their patch) and the lags d of the autocovariance C (2L+1)^2 with nonzero entries, and the
// white-noise term q = sum_x u(x) u(x)^T. Used by the refinement (symmetric_corner.hpp), so that
// the influence maps need not leave it, and by raycal.core._detect.acov_quadform.
#pragma once

#include <algorithm>
#include <cstdint>

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#include <immintrin.h>
#define RAYCAL_CORNERNOISE_AVX2 1
#endif

namespace raycal {
namespace cornernoise {

// four doubles as one GCC vector: an AVX2 register (FMA contracted) in the avx2 clone below
typedef double cn_v4d __attribute__((vector_size(32), aligned(8)));

// the four lag sums of one row, four pixels at a time (kSimd) or one by one; inlined into the
// lag loop so that its sums stay in registers
template <bool kSimd>
inline __attribute__((always_inline)) void row_sums(const double* a0, const double* a1, const double* b0,
                                                    const double* b1, int64_t xa, int64_t xb, double* s) {
  int64_t x = xa;
  if (kSimd) {
    cn_v4d s00 = {0, 0, 0, 0}, s01 = s00, s10 = s00, s11 = s00;
    for (; x + 3 <= xb; x += 4) {
      const cn_v4d p0 = *(const cn_v4d*)(a0 + x), p1 = *(const cn_v4d*)(a1 + x);
      const cn_v4d q0 = *(const cn_v4d*)(b0 + x), q1 = *(const cn_v4d*)(b1 + x);
      s00 += p0 * q0; s01 += p0 * q1;
      s10 += p1 * q0; s11 += p1 * q1;
    }
    s[0] += (s00[0] + s00[1]) + (s00[2] + s00[3]);
    s[1] += (s01[0] + s01[1]) + (s01[2] + s01[3]);
    s[2] += (s10[0] + s10[1]) + (s10[2] + s10[3]);
    s[3] += (s11[0] + s11[1]) + (s11[2] + s11[3]);
  }
  for (; x <= xb; ++x) {
    s[0] += a0[x] * b0[x]; s[1] += a0[x] * b1[x]; s[2] += a1[x] * b0[x]; s[3] += a1[x] * b1[x];
  }
}

// the body of quadform (below), compiled once per instruction set
template <bool kSimd>
inline __attribute__((always_inline)) void quadform_body(const double* u0, const double* u1, int64_t s,
                                                         int64_t y0, int64_t y1, int64_t x0, int64_t x1,
                                                         const double* acov, int64_t L, double* noise,
                                                         double* q) {
  double q00 = 0, q01 = 0, q10 = 0, q11 = 0;
  // lags d and -d together: m(-d) = m(d)^T, so only the half-plane dy > 0 or (dy = 0, dx >= 0) is
  // summed, d = 0 once
  for (int64_t dy = 0; dy <= L; ++dy)
    for (int64_t dx = -L; dx <= L; ++dx) {
      if (dy == 0 && dx < 0) continue;
      const double ap = acov[(dy + L) * (2 * L + 1) + (dx + L)];
      const double am = acov[(-dy + L) * (2 * L + 1) + (-dx + L)];
      if (ap == 0.0 && am == 0.0) continue;
      const bool zero_lag = dy == 0 && dx == 0;
      double s00 = 0, s01 = 0, s10 = 0, s11 = 0;
      for (int64_t y = std::max(y0, y0 - dy); y <= std::min(y1, y1 - dy); ++y) {
        const int64_t yy = y + dy;
        if (yy < 0 || yy >= s) continue;
        const int64_t xa = std::max({x0, x0 - dx, -dx}), xb = std::min({x1, x1 - dx, s - 1 - dx});
        const double *a0 = u0 + y * s, *a1 = u1 + y * s, *b0 = u0 + yy * s + dx, *b1 = u1 + yy * s + dx;
        if (kSimd) {          // the row's sums first, then added (the order of the former kernel)
          double r[4] = {0, 0, 0, 0};
          row_sums<true>(a0, a1, b0, b1, xa, xb, r);
          s00 += r[0]; s01 += r[1]; s10 += r[2]; s11 += r[3];
        } else {
          double r[4] = {s00, s01, s10, s11};
          row_sums<false>(a0, a1, b0, b1, xa, xb, r);
          s00 = r[0]; s01 = r[1]; s10 = r[2]; s11 = r[3];
        }
      }
      if (zero_lag) {
        q00 += ap * s00; q01 += ap * s01; q10 += ap * s10; q11 += ap * s11;
      } else {      // a(d) m(d) + a(-d) m(d)^T
        q00 += (ap + am) * s00; q11 += (ap + am) * s11;
        q01 += ap * s01 + am * s10; q10 += ap * s10 + am * s01;
      }
    }
  noise[0] = q00; noise[1] = noise[2] = 0.5 * (q01 + q10); noise[3] = q11;
  double w00 = 0, w01 = 0, w11 = 0;
  for (int64_t y = y0; y <= y1; ++y)
    for (int64_t x = x0; x <= x1; ++x) {
      const double a = u0[y * s + x], b = u1[y * s + x];
      w00 += a * a; w01 += a * b; w11 += b * b;
    }
  q[0] = w00; q[1] = q[2] = w01; q[3] = w11;
}

#ifdef RAYCAL_CORNERNOISE_AVX2
__attribute__((target("avx2,fma"))) inline void quadform_avx2(const double* u0, const double* u1, int64_t s,
                                                               int64_t y0, int64_t y1, int64_t x0, int64_t x1,
                                                               const double* acov, int64_t L, double* noise,
                                                               double* q) {
  quadform_body<true>(u0, u1, s, y0, y1, x0, x1, acov, L, noise, q);
}
#endif

// u0, u1: the two channels (row stride s); [y0, y1] x [x0, x1]: a box holding their nonzeros (reads
// stay inside it); acov (2L+1)^2 row-major. noise and q: 2x2 row-major (noise symmetrised).
// simd: the AVX2 clone (the caller has checked the CPU)
inline void quadform(const double* u0, const double* u1, int64_t s, int64_t y0, int64_t y1,
                     int64_t x0, int64_t x1, const double* acov, int64_t L, double* noise, double* q,
                     bool simd = false) {
#ifdef RAYCAL_CORNERNOISE_AVX2
  if (simd) { quadform_avx2(u0, u1, s, y0, y1, x0, x1, acov, L, noise, q); return; }
#endif
  quadform_body<false>(u0, u1, s, y0, y1, x0, x1, acov, L, noise, q);
}

}  // namespace cornernoise
}  // namespace raycal
