// The 4x4 tap block of four interpolation points, one tap row at a time, as four lane-wise
// vectors: what four AVX2 gathers give (t_i[p] = img[idx[p] + i]), from four unaligned row loads
// and a 4x4 transpose instead (gathers of doubles are microcoded and slow on current x86 cores;
// the values are the same, so every sum built on them is bit-identical). Used by
// symmetric_corner.hpp's four-pixel evaluation; compile inside a target("avx2,fma") function.
#pragma once

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#include <cstdint>

namespace raycal {
namespace taprows {

// t[i] = (img[idx[0] + i], img[idx[1] + i], img[idx[2] + i], img[idx[3] + i]), i = 0..3
static inline __attribute__((target("avx2,fma"), always_inline)) void load4x4(
    const double* img, const int32_t* idx, __m256d* t) {
  const __m256d l0 = _mm256_loadu_pd(img + idx[0]), l1 = _mm256_loadu_pd(img + idx[1]);
  const __m256d l2 = _mm256_loadu_pd(img + idx[2]), l3 = _mm256_loadu_pd(img + idx[3]);
  const __m256d a = _mm256_unpacklo_pd(l0, l1), b = _mm256_unpackhi_pd(l0, l1);
  const __m256d c = _mm256_unpacklo_pd(l2, l3), d = _mm256_unpackhi_pd(l2, l3);
  t[0] = _mm256_permute2f128_pd(a, c, 0x20);
  t[1] = _mm256_permute2f128_pd(b, d, 0x20);
  t[2] = _mm256_permute2f128_pd(a, c, 0x31);
  t[3] = _mm256_permute2f128_pd(b, d, 0x31);
}

}  // namespace taprows
}  // namespace raycal
#endif
