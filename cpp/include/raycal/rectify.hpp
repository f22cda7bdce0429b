// raycal rectification: undistort / rectify whole images with a map computed on the fly from
// separable free-function tables (ff_tables.hpp). Header-only, dependency-free C++17.
//
// For output pixel (x, y) the source position is (x + dx(x, y), y + dy(x, y)) with (dx, dy) the
// table field; the output is the bilinear interpolation of the source there (float weights, so no
// 1/32-pixel quantisation as in fixed-point remaps), rounded to the nearest integer. Source
// positions outside [0, W-1] x [0, H-1], or output pixels outside the optional per-row valid span
// [span[2y], span[2y+1]), get the fill value. Types: uint8_t and uint16_t, any channel count
// (1 and 3 are specialised). Rows are split over std::thread workers (threads > 1); each worker
// keeps a few row buffers, so the whole map is never materialised (memory = the tables).
#pragma once
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <thread>
#include <utility>
#include <cstring>
#include <vector>

#include "raycal/ff_tables.hpp"

#if defined(__SSE2__) || defined(_M_X64)
#include <emmintrin.h>
#define RAYCAL_SSE2 1
#endif
#if (defined(__GNUC__) || defined(__clang__)) && (defined(__x86_64__) || defined(__i386__)) && !defined(RAYCAL_NO_AVX2)
#include <immintrin.h>
#define RAYCAL_AVX2_DISPATCH 1   // AVX2 kernels compiled with a target attribute, chosen at run time
#endif

#if defined(__GNUC__) || defined(__clang__) || defined(_MSC_VER)
#define RAYCAL_RESTRICT __restrict
#else
#define RAYCAL_RESTRICT
#endif

namespace raycal {

template <class T>
struct ImageView {
  T* data = nullptr;
  int width = 0, height = 0, channels = 1;
  std::ptrdiff_t stride = 0;  // elements per row
};

namespace detail {

template <class T>
inline T round_sat(float v) {
  const float hi = static_cast<float>(sizeof(T) == 1 ? 255 : 65535);
  v = v < 0.f ? 0.f : (v > hi ? hi : v);
  return static_cast<T>(static_cast<int>(v + 0.5f));
}

// Scalar bilinear kernel (tails, image corners, no-SIMD builds): exact fractional weights
// fx = sx - floor(sx) (no coordinate quantisation), blended in float for 8-bit images and in
// double for 16-bit ones, so the only error is the final rounding (+ ~1e-5 grey levels).
template <class T> struct Blend { using type = float; };
template <> struct Blend<uint16_t> { using type = double; };

template <class T, int C>
inline void remap_row_fixed(const ImageView<const T>& src, T* RAYCAL_RESTRICT out,
                            const float* RAYCAL_RESTRICT mx, const float* RAYCAL_RESTRICT my,
                            int x0, int x1, T fill) {
  // locals: stores through T* (a char type for 8-bit) would otherwise force reloads of src.*
  using F = typename Blend<T>::type;
  const T* RAYCAL_RESTRICT base = src.data;
  const int sw = src.width, sh = src.height;
  const float wmax = static_cast<float>(sw - 1), hmax = static_cast<float>(sh - 1);
  const std::ptrdiff_t st = src.stride;
  const F hi = static_cast<F>(sizeof(T) == 1 ? 255 : 65535);
  for (int x = x0; x < x1; ++x) {
    const float sx = mx[x], sy = my[x];
    T* o = out + static_cast<std::ptrdiff_t>(x) * C;
    if (!(sx >= 0.f && sy >= 0.f && sx <= wmax && sy <= hmax)) {
      for (int c = 0; c < C; ++c) o[c] = fill;
      continue;
    }
    const int ix = std::min(static_cast<int>(sx), sw - 2), iy = std::min(static_cast<int>(sy), sh - 2);
    const F fx = static_cast<F>(sx) - static_cast<F>(ix), fy = static_cast<F>(sy) - static_cast<F>(iy);
    const T* p = base + iy * st + static_cast<std::ptrdiff_t>(ix) * C;
    for (int c = 0; c < C; ++c) {
      const F a = p[c], b = p[c + C], d = p[st + c], e = p[st + c + C];
      const F top = a + fx * (b - a), bot = d + fx * (e - d);
      F v = top + fy * (bot - top);
      v = v < F(0) ? F(0) : (v > hi ? hi : v);
      o[c] = static_cast<T>(static_cast<int>(v + F(0.5)));
    }
  }
}

template <class T>
inline void remap_row_generic(const ImageView<const T>& src, T* out, const float* mx, const float* my,
                              int x0, int x1, T fill) {
  const int C = src.channels;
  const float wmax = static_cast<float>(src.width - 1), hmax = static_cast<float>(src.height - 1);
  const std::ptrdiff_t st = src.stride;
  for (int x = x0; x < x1; ++x) {
    const float sx = mx[x], sy = my[x];
    T* o = out + static_cast<std::ptrdiff_t>(x) * C;
    if (!(sx >= 0.f && sy >= 0.f && sx <= wmax && sy <= hmax)) {
      for (int c = 0; c < C; ++c) o[c] = fill;
      continue;
    }
    int ix = std::min(static_cast<int>(sx), src.width - 2), iy = std::min(static_cast<int>(sy), src.height - 2);
    const float fx = sx - ix, fy = sy - iy;
    const T* p = src.data + iy * st + static_cast<std::ptrdiff_t>(ix) * C;
    for (int c = 0; c < C; ++c) {
      const float a = p[c], b = p[c + C], d = p[st + c], e = p[st + c + C];
      const float top = a + fx * (b - a), bot = d + fx * (e - d);
      o[c] = round_sat<T>(top + fy * (bot - top));
    }
  }
}

#if RAYCAL_SSE2
// SSE2 kernels (builds / CPUs without AVX2), four output pixels per step: coordinates, validity
// and exact float weights fx = sx - floor(sx) in vector registers, 2x2 neighbourhoods fetched
// with scalar loads, blend and rounding in float (no coordinate quantisation).
inline void remap_row_u8c1_sse2(const ImageView<const uint8_t>& src, uint8_t* RAYCAL_RESTRICT out,
                                const float* RAYCAL_RESTRICT mx, const float* RAYCAL_RESTRICT my,
                                int x0, int x1, uint8_t fill) {
  const uint8_t* RAYCAL_RESTRICT base = src.data;
  const std::ptrdiff_t st = src.stride;
  const float wmax = static_cast<float>(src.width - 1), hmax = static_cast<float>(src.height - 1);
  const __m128 vw = _mm_set1_ps(wmax), vh = _mm_set1_ps(hmax), zero = _mm_setzero_ps();
  const __m128 w2 = _mm_set1_ps(wmax - 1.f), h2 = _mm_set1_ps(hmax - 1.f);
  const __m128i zi = _mm_setzero_si128();
  const __m128i vfill = _mm_set1_epi32(fill);
  alignas(16) int32_t IX[4], IY[4];
  int x = x0;
  for (; x + 4 <= x1; x += 4) {
    __m128 sx = _mm_loadu_ps(mx + x), sy = _mm_loadu_ps(my + x);
    __m128 ok = _mm_and_ps(_mm_and_ps(_mm_cmpge_ps(sx, zero), _mm_cmpge_ps(sy, zero)),
                           _mm_and_ps(_mm_cmple_ps(sx, vw), _mm_cmple_ps(sy, vh)));
    sx = _mm_min_ps(_mm_max_ps(sx, zero), vw);
    sy = _mm_min_ps(_mm_max_ps(sy, zero), vh);
    const __m128 ixf = _mm_min_ps(_mm_cvtepi32_ps(_mm_cvttps_epi32(sx)), w2);
    const __m128 iyf = _mm_min_ps(_mm_cvtepi32_ps(_mm_cvttps_epi32(sy)), h2);
    const __m128 fx = _mm_sub_ps(sx, ixf), wy = _mm_sub_ps(sy, iyf);
    _mm_store_si128(reinterpret_cast<__m128i*>(IX), _mm_cvttps_epi32(ixf));
    _mm_store_si128(reinterpret_cast<__m128i*>(IY), _mm_cvttps_epi32(iyf));
    uint64_t top = 0, bot = 0;
    for (int j = 0; j < 4; ++j) {
      const uint8_t* p = base + IY[j] * st + IX[j];
      uint16_t t, b;
      std::memcpy(&t, p, 2); std::memcpy(&b, p + st, 2);
      top |= static_cast<uint64_t>(t) << (16 * j);
      bot |= static_cast<uint64_t>(b) << (16 * j);
    }
    __m128i T = _mm_unpacklo_epi8(_mm_cvtsi64_si128(static_cast<long long>(top)), zi);
    __m128i B = _mm_unpacklo_epi8(_mm_cvtsi64_si128(static_cast<long long>(bot)), zi);
    const __m128i m16 = _mm_set1_epi32(0xffff);
    const __m128 ta = _mm_cvtepi32_ps(_mm_and_si128(T, m16)), tb = _mm_cvtepi32_ps(_mm_srli_epi32(T, 16));
    const __m128 ba = _mm_cvtepi32_ps(_mm_and_si128(B, m16)), bb = _mm_cvtepi32_ps(_mm_srli_epi32(B, 16));
    __m128 tf = _mm_add_ps(ta, _mm_mul_ps(fx, _mm_sub_ps(tb, ta)));
    __m128 bf = _mm_add_ps(ba, _mm_mul_ps(fx, _mm_sub_ps(bb, ba)));
    __m128 v = _mm_add_ps(tf, _mm_mul_ps(wy, _mm_sub_ps(bf, tf)));
    __m128i r = _mm_cvtps_epi32(v);
    __m128i oki = _mm_castps_si128(ok);
    r = _mm_or_si128(_mm_and_si128(oki, r), _mm_andnot_si128(oki, vfill));
    r = _mm_packs_epi32(r, r);
    r = _mm_packus_epi16(r, r);
    int32_t w4 = _mm_cvtsi128_si32(r);
    std::memcpy(out + x, &w4, 4);
  }
  if (x < x1) remap_row_fixed<uint8_t, 1>(src, out, mx, my, x, x1, fill);
}

inline void remap_row_u8c3_sse2(const ImageView<const uint8_t>& src, uint8_t* RAYCAL_RESTRICT out,
                                const float* RAYCAL_RESTRICT mx, const float* RAYCAL_RESTRICT my,
                                int x0, int x1, uint8_t fill) {
  const uint8_t* RAYCAL_RESTRICT base = src.data;
  const std::ptrdiff_t st = src.stride;
  const std::ptrdiff_t limit = st * src.height - 8;   // an 8-byte load must stay inside the image
  const float wmax = static_cast<float>(src.width - 1), hmax = static_cast<float>(src.height - 1);
  const __m128 vw = _mm_set1_ps(wmax), vh = _mm_set1_ps(hmax), zero = _mm_setzero_ps();
  const __m128 w2 = _mm_set1_ps(wmax - 1.f), h2 = _mm_set1_ps(hmax - 1.f);
  const __m128i zi = _mm_setzero_si128();
  alignas(16) int32_t IX[4], IY[4], OK[4];
  alignas(16) float FX[4], FY[4];
  int x = x0;
  for (; x + 4 <= x1; x += 4) {
    __m128 sx = _mm_loadu_ps(mx + x), sy = _mm_loadu_ps(my + x);
    __m128 ok = _mm_and_ps(_mm_and_ps(_mm_cmpge_ps(sx, zero), _mm_cmpge_ps(sy, zero)),
                           _mm_and_ps(_mm_cmple_ps(sx, vw), _mm_cmple_ps(sy, vh)));
    sx = _mm_min_ps(_mm_max_ps(sx, zero), vw);
    sy = _mm_min_ps(_mm_max_ps(sy, zero), vh);
    const __m128 ixf = _mm_min_ps(_mm_cvtepi32_ps(_mm_cvttps_epi32(sx)), w2);
    const __m128 iyf = _mm_min_ps(_mm_cvtepi32_ps(_mm_cvttps_epi32(sy)), h2);
    _mm_store_ps(FX, _mm_sub_ps(sx, ixf));
    _mm_store_ps(FY, _mm_sub_ps(sy, iyf));
    _mm_store_si128(reinterpret_cast<__m128i*>(IX), _mm_cvttps_epi32(ixf));
    _mm_store_si128(reinterpret_cast<__m128i*>(IY), _mm_cvttps_epi32(iyf));
    _mm_store_si128(reinterpret_cast<__m128i*>(OK), _mm_castps_si128(ok));
    for (int j = 0; j < 4; ++j) {
      uint8_t* o = out + static_cast<std::ptrdiff_t>(x + j) * 3;
      if (!OK[j]) { o[0] = o[1] = o[2] = fill; continue; }
      const std::ptrdiff_t off = IY[j] * st + static_cast<std::ptrdiff_t>(IX[j]) * 3;
      if (off + st > limit) {  // bottom-right corner: scalar
        remap_row_fixed<uint8_t, 3>(src, out, mx, my, x + j, x + j + 1, fill);
        continue;
      }
      const uint8_t* p = base + off;
      __m128i t = _mm_unpacklo_epi8(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(p)), zi);
      __m128i b = _mm_unpacklo_epi8(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(p + st)), zi);
      __m128 ta = _mm_cvtepi32_ps(_mm_unpacklo_epi16(t, zi));
      __m128 tb = _mm_cvtepi32_ps(_mm_unpacklo_epi16(_mm_srli_si128(t, 6), zi));
      __m128 ba = _mm_cvtepi32_ps(_mm_unpacklo_epi16(b, zi));
      __m128 bb = _mm_cvtepi32_ps(_mm_unpacklo_epi16(_mm_srli_si128(b, 6), zi));
      const __m128 wx = _mm_set1_ps(FX[j]), wy = _mm_set1_ps(FY[j]);
      __m128 top = _mm_add_ps(ta, _mm_mul_ps(wx, _mm_sub_ps(tb, ta)));
      __m128 bo = _mm_add_ps(ba, _mm_mul_ps(wx, _mm_sub_ps(bb, ba)));
      __m128i r = _mm_cvtps_epi32(_mm_add_ps(top, _mm_mul_ps(wy, _mm_sub_ps(bo, top))));
      r = _mm_packs_epi32(r, r);
      r = _mm_packus_epi16(r, r);
      const int32_t w4 = _mm_cvtsi128_si32(r);
      std::memcpy(o, &w4, 3);
    }
  }
  if (x < x1) remap_row_fixed<uint8_t, 3>(src, out, mx, my, x, x1, fill);
}
#endif

#if RAYCAL_AVX2_DISPATCH
// AVX2 kernel, eight output pixels per step, all channels of a pixel with one set of weights.
// Weights are the exact float fractions fx = sx - floor(sx), fy = sy - floor(sy) (no coordinate
// quantisation); the blend is three FMAs per channel, so the only error left is the final
// rounding (<= 0.5 grey levels + float round-off ~ 1e-5). Each pixel's 2x2 neighbourhood is
// described per source row by the dwords [a0 a1 a2 b0] and [a2 b0 b1 b2] (RGB; mono: a, b),
// taken with byte shuffles from 16-byte windows (fast path) or 8-byte loads (general path);
// channels are split into SoA lanes and re-interleaved for one 24-byte store.
// helpers of the AVX2 kernel: bilinear blend of eight pixels from int32 corner values a, b (top
// row), d, e (bottom row) with float weights, rounded to nearest (convex: stays in 0..255)
__attribute__((target("avx2,fma"))) inline __m256i bilinear8(__m256 fx, __m256 fy, __m256i ta, __m256i tb,
                                                             __m256i ba, __m256i bb) {
  // the horizontal differences in integers (exact, the same floats as b - a in float; the
  // integer units are less loaded than the float adders)
  const __m256 a = _mm256_cvtepi32_ps(ta), ab = _mm256_cvtepi32_ps(_mm256_sub_epi32(tb, ta));
  const __m256 d = _mm256_cvtepi32_ps(ba), de = _mm256_cvtepi32_ps(_mm256_sub_epi32(bb, ba));
  const __m256 top = _mm256_fmadd_ps(fx, ab, a), bot = _mm256_fmadd_ps(fx, de, d);
  return _mm256_cvtps_epi32(_mm256_fmadd_ps(fy, _mm256_sub_ps(bot, top), top));
}
__attribute__((target("avx2,fma"))) inline __m256i shuf_pair(__m128i lo, __m128i hi, __m256i sh) {
  return _mm256_shuffle_epi8(_mm256_set_m128i(hi, lo), sh);
}

// RGB: from per-pixel dwords g0 = [a0 a1 a2 b0], g2 = [a2 b0 b1 b2] (top row) and h0, h2
// (bottom row), blend the three channels and pack each pixel as a [R G B 0] dword
__attribute__((target("avx2,fma"))) inline __m256i rgb_blend(__m256 fx, __m256 fy, __m256i g0, __m256i g2, __m256i h0,
                                                             __m256i h2, __m256i S0, __m256i S1, __m256i S2) {
  const __m256i v0 = bilinear8(fx, fy, _mm256_shuffle_epi8(g0, S0), _mm256_srli_epi32(g0, 24),
                               _mm256_shuffle_epi8(h0, S0), _mm256_srli_epi32(h0, 24));
  const __m256i v1 = bilinear8(fx, fy, _mm256_shuffle_epi8(g0, S1), _mm256_shuffle_epi8(g2, S2),
                               _mm256_shuffle_epi8(h0, S1), _mm256_shuffle_epi8(h2, S2));
  const __m256i v2 = bilinear8(fx, fy, _mm256_shuffle_epi8(g2, S0), _mm256_srli_epi32(g2, 24),
                               _mm256_shuffle_epi8(h2, S0), _mm256_srli_epi32(h2, 24));
  // no clamping needed: each v is a convex combination of values in 0..255 computed with
  // FMAs, so it lies in [-1e-4, 255 + 1e-4] and rounds into 0..255
  return _mm256_or_si256(_mm256_or_si256(v0, _mm256_slli_epi32(v1, 8)), _mm256_slli_epi32(v2, 16));
}

// the scalar kernel on pixels xa .. xb - 1 (at most 8) of a row given by two table rows
template <int C>
inline void remap_block_scalar(const ImageView<const uint8_t>& src, uint8_t* out, const float* u0x, const float* dux,
                               const float* u0y, const float* duy, float ft, int xa, int xb, uint8_t fill) {
  float bx[8], by[8];   // fused like the vector kernel, so the positions are bit-identical
  for (int j = xa; j < xb; ++j) { bx[j - xa] = std::fma(ft, dux[j], u0x[j]); by[j - xa] = std::fma(ft, duy[j], u0y[j]); }
  remap_row_fixed<uint8_t, C>(src, out, bx - xa, by - xa, xa, xb, fill);
}
// 8 bytes at byte offsets off[0..3] of row r as two registers l = [p0 p1], h = [p2 p3]
__attribute__((target("avx2,fma"))) inline void quad8(const uint8_t* r, const int32_t* off, __m128i& l, __m128i& h) {
  l = _mm_castpd_si128(_mm_loadh_pd(_mm_castsi128_pd(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(r + off[0]))),
                                                  reinterpret_cast<const double*>(r + off[1])));
  h = _mm_castpd_si128(_mm_loadh_pd(_mm_castsi128_pd(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(r + off[2]))),
                                                  reinterpret_cast<const double*>(r + off[3])));
}

// RGB fast path: channel c of pixel j has its corners at bytes dw_j + c (left) and dw_j + 3 + c
// (right) of the top window T and the bottom window B; idx = dw + 0x80808000 (bytes 1-3 zero the
// rest of each dword). Result: [R G B 0] per pixel, like rgb_blend.
__attribute__((target("avx2,fma"))) inline __m256i rgb_from_windows(__m256 fx, __m256 fy, __m256i T, __m256i B, __m256i idx) {
  const __m256i one = _mm256_set1_epi32(1), three = _mm256_set1_epi32(3);
  __m256i out = _mm256_setzero_si256();
  for (int c = 0; c < 3; ++c, idx = _mm256_add_epi32(idx, one)) {
    const __m256i r = _mm256_add_epi32(idx, three);
    const __m256i v = bilinear8(fx, fy, _mm256_shuffle_epi8(T, idx), _mm256_shuffle_epi8(T, r),
                                _mm256_shuffle_epi8(B, idx), _mm256_shuffle_epi8(B, r));
    out = _mm256_or_si256(out, _mm256_slli_epi32(v, 8 * c));
  }
  return out;
}

// General kernel for the block of eight pixels x .. x + 7 (any map: pixels outside the image, NaN,
// large scale changes, image borders), used by remap_row_u8_avx2 where its window fast path does
// not apply; bit-identical to it and to the scalar kernel.
template <int C>
__attribute__((target("avx2,fma"), noinline)) void remap_block_u8_avx2(
    const ImageView<const uint8_t>& src, uint8_t* RAYCAL_RESTRICT out, const float* RAYCAL_RESTRICT u0x,
    const float* RAYCAL_RESTRICT dux, const float* RAYCAL_RESTRICT u0y, const float* RAYCAL_RESTRICT duy,
    float ft, int x, uint8_t fill) {
  // source positions of this row: sx = u0x + ft dux (the bracketing table rows as absolute
  // positions and their difference), same for sy
  const __m256 vt = _mm256_set1_ps(ft);

  const uint8_t* bytes = src.data;
  const std::ptrdiff_t st = src.stride;
  const long long size = static_cast<long long>(src.stride) * src.height;
  const float wmax = static_cast<float>(src.width - 1), hmax = static_cast<float>(src.height - 1);
  const __m256 vw = _mm256_set1_ps(wmax), vh = _mm256_set1_ps(hmax), zero = _mm256_setzero_ps();
  const __m256i vW2 = _mm256_set1_epi32(src.width - 2), vH2 = _mm256_set1_epi32(src.height - 2);
  const __m256i vfill = _mm256_set1_epi32(fill), vst = _mm256_set1_epi32(static_cast<int>(st));
  // byte k of each dword -> int32 lane
  // (pshufb indices are relative to the 128-bit lane: dword k of a lane starts at byte 4k)
  const __m256i S0 = _mm256_add_epi32(_mm256_set1_epi32(static_cast<int>(0x80808000u)), _mm256_setr_epi32(0, 4, 8, 12, 0, 4, 8, 12));
  const __m256i S1 = _mm256_add_epi32(S0, _mm256_set1_epi32(1)), S2 = _mm256_add_epi32(S0, _mm256_set1_epi32(2));
  // an 8-byte load at off (bottom row) must stay inside the image; else that block is scalar
  const __m256i vlimit = _mm256_set1_epi32(static_cast<int>(std::min<long long>(size - 8 - st, 0x7fffffff)));
  const __m256i vlimit16 = _mm256_set1_epi32(static_cast<int>(std::min<long long>(size - 16 - st, 0x7fffffff)));
  {
    // fused multiply-add written out (not left to contraction): RowState::row computes the
    // same, so maps() and the output use bit-identical positions
    __m256 sx = _mm256_fmadd_ps(vt, _mm256_loadu_ps(dux + x), _mm256_loadu_ps(u0x + x));
    __m256 sy = _mm256_fmadd_ps(vt, _mm256_loadu_ps(duy + x), _mm256_loadu_ps(u0y + x));
    // clamp into the image (NaN -> 0: max returns its 2nd operand); a pixel is valid iff the
    // clamp left it unchanged (0 <= s <= max, not NaN)
    const __m256 cx = _mm256_min_ps(_mm256_max_ps(sx, zero), vw), cy = _mm256_min_ps(_mm256_max_ps(sy, zero), vh);
    const __m256 ok = _mm256_and_ps(_mm256_cmp_ps(cx, sx, _CMP_EQ_OQ), _mm256_cmp_ps(cy, sy, _CMP_EQ_OQ));
    const int okbits = _mm256_movemask_ps(ok);
    if (okbits == 0) { std::memset(out + static_cast<std::ptrdiff_t>(x) * C, fill, 8 * static_cast<size_t>(C)); return; }
    sx = cx; sy = cy;
    const __m256i ix = _mm256_min_epi32(_mm256_cvttps_epi32(sx), vW2);
    const __m256i iy = _mm256_min_epi32(_mm256_cvttps_epi32(sy), vH2);
    const __m256 fx = _mm256_sub_ps(sx, _mm256_cvtepi32_ps(ix)), fy = _mm256_sub_ps(sy, _mm256_cvtepi32_ps(iy));
    const __m256i off = _mm256_add_epi32(_mm256_mullo_epi32(iy, vst),
                                         C == 1 ? ix : _mm256_add_epi32(ix, _mm256_add_epi32(ix, ix)));
    // Fast path (most blocks when the map is locally ~1:1): the neighbourhoods of the block lie
    // in one 16-byte window of the image buffer per corner row (mono: one window for all eight
    // pixels; RGB: one per four pixels = 128-bit lane), so two 16-byte loads and byte shuffles
    // replace the sixteen 8-byte loads. dw = byte offset of the top-left corner in the window
    // (unsigned <= span: the right neighbour is inside it too); the bottom corners are at the
    // same dw in the window one stride later (no row test is needed: the byte offsets decide).
    const __m256i bidx = C == 1 ? _mm256_setzero_si256() : _mm256_setr_epi32(0, 0, 0, 0, 4, 4, 4, 4);
    const __m256i dw = _mm256_sub_epi32(off, _mm256_permutevar8x32_epi32(off, bidx));
    const __m256i span = _mm256_set1_epi32(C == 1 ? 14 : 10);
    const __m256i good = _mm256_andnot_si256(_mm256_cmpgt_epi32(off, vlimit16),
                                             _mm256_cmpeq_epi32(_mm256_max_epu32(dw, span), span));
    __m256 F = fx, G = fy;
    __m256i K = _mm256_castps_si256(ok);
    bool permuted = false;
    __m256i w;
    if (_mm256_testc_si256(good, _mm256_set1_epi32(-1))) {
      const int o0 = _mm256_cvtsi256_si32(off);
      const int o4 = C == 1 ? o0 : _mm256_extract_epi32(off, 4);
      __m256i T, B;
      if constexpr (C == 1) {
        T = _mm256_broadcastsi128_si256(_mm_loadu_si128(reinterpret_cast<const __m128i*>(bytes + o0)));
        B = _mm256_broadcastsi128_si256(_mm_loadu_si128(reinterpret_cast<const __m128i*>(bytes + st + o0)));
      } else {
        T = _mm256_set_m128i(_mm_loadu_si128(reinterpret_cast<const __m128i*>(bytes + o4)),
                             _mm_loadu_si128(reinterpret_cast<const __m128i*>(bytes + o0)));
        B = _mm256_set_m128i(_mm_loadu_si128(reinterpret_cast<const __m128i*>(bytes + st + o4)),
                             _mm_loadu_si128(reinterpret_cast<const __m128i*>(bytes + st + o0)));
      }
      if constexpr (C == 1) {
        const __m256i ca = _mm256_add_epi32(dw, _mm256_set1_epi32(static_cast<int>(0x80808000u)));
        const __m256i cb = _mm256_add_epi32(ca, _mm256_set1_epi32(1));
        w = bilinear8(F, G, _mm256_shuffle_epi8(T, ca), _mm256_shuffle_epi8(T, cb),
                      _mm256_shuffle_epi8(B, ca), _mm256_shuffle_epi8(B, cb));
      } else {
        // each channel's four corners straight from the windows (byte dw + c, dw + 3 + c)
        w = rgb_from_windows(F, G, T, B, _mm256_add_epi32(dw, _mm256_set1_epi32(static_cast<int>(0x80808000u))));
      }
    } else {
      // general path: 8-byte loads per pixel and row (gathers are slow on many x86 cores);
      // the pixel order inside the vectors is then 0 1 4 5 2 3 6 7 (what the in-lane shuffles give)
      const __m256i perm = _mm256_setr_epi32(0, 1, 4, 5, 2, 3, 6, 7);
      F = _mm256_permutevar8x32_ps(fx, perm); G = _mm256_permutevar8x32_ps(fy, perm);
      K = _mm256_permutevar8x32_epi32(K, perm);
      permuted = true;
      if (_mm256_movemask_epi8(_mm256_cmpgt_epi32(off, vlimit))) { remap_block_scalar<C>(src, out, u0x, dux, u0y, duy, ft, x, x + 8, fill); return; }
      alignas(32) int32_t OFF[8];
      _mm256_store_si256(reinterpret_cast<__m256i*>(OFF), off);
      __m128i t0l, t0h, t4l, t4h, r0l, r0h, r4l, r4h;
      quad8(bytes, OFF, t0l, t0h); quad8(bytes, OFF + 4, t4l, t4h);
      quad8(bytes + st, OFF, r0l, r0h); quad8(bytes + st, OFF + 4, r4l, r4h);
      if constexpr (C == 1) {
        // per lane (two pixels p, p'): dwords a_p b_p a_p' b_p'
        const __m256i sh = _mm256_setr_epi8(0, -1, -1, -1, 1, -1, -1, -1, 8, -1, -1, -1, 9, -1, -1, -1,
                                            0, -1, -1, -1, 1, -1, -1, -1, 8, -1, -1, -1, 9, -1, -1, -1);
        const __m256 T0 = _mm256_castsi256_ps(shuf_pair(t0l, t0h, sh)), T4 = _mm256_castsi256_ps(shuf_pair(t4l, t4h, sh));
        const __m256 B0 = _mm256_castsi256_ps(shuf_pair(r0l, r0h, sh)), B4 = _mm256_castsi256_ps(shuf_pair(r4l, r4h, sh));
        const __m256i a = _mm256_castps_si256(_mm256_shuffle_ps(T0, T4, 0x88)), bb = _mm256_castps_si256(_mm256_shuffle_ps(T0, T4, 0xdd));
        const __m256i d = _mm256_castps_si256(_mm256_shuffle_ps(B0, B4, 0x88)), e = _mm256_castps_si256(_mm256_shuffle_ps(B0, B4, 0xdd));
        w = bilinear8(F, G, a, bb, d, e);
      } else {
        // per lane (pixels p, p'): dwords [a0 a1 a2 b0]_p [.]_p' [a2 b0 b1 b2]_p [.]_p'
        const __m256i sh = _mm256_setr_epi8(0, 1, 2, 3, 8, 9, 10, 11, 2, 3, 4, 5, 10, 11, 12, 13,
                                            0, 1, 2, 3, 8, 9, 10, 11, 2, 3, 4, 5, 10, 11, 12, 13);
        const __m256i T0 = shuf_pair(t0l, t0h, sh), T4 = shuf_pair(t4l, t4h, sh);
        const __m256i B0 = shuf_pair(r0l, r0h, sh), B4 = shuf_pair(r4l, r4h, sh);
        w = rgb_blend(F, G, _mm256_unpacklo_epi64(T0, T4), _mm256_unpackhi_epi64(T0, T4),
                      _mm256_unpacklo_epi64(B0, B4), _mm256_unpackhi_epi64(B0, B4), S0, S1, S2);
      }
    }
    if constexpr (C == 1) {
      w = _mm256_blendv_epi8(vfill, w, K);   // in 0..255 (convex combination), packs saturate anyway
      if (permuted) w = _mm256_permutevar8x32_epi32(w, _mm256_setr_epi32(0, 1, 4, 5, 2, 3, 6, 7));   // back to 0..7
      const __m128i p16 = _mm_packs_epi32(_mm256_castsi256_si128(w), _mm256_extracti128_si256(w, 1));
      _mm_storel_epi64(reinterpret_cast<__m128i*>(out + x), _mm_packus_epi16(p16, p16));
    } else {
      w = _mm256_blendv_epi8(_mm256_set1_epi32(fill * 0x010101), w, K);
      if (permuted) w = _mm256_permutevar8x32_epi32(w, _mm256_setr_epi32(0, 1, 4, 5, 2, 3, 6, 7));   // back to 0..7
      const __m256i pk = _mm256_shuffle_epi8(w, _mm256_setr_epi8(0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, -1, -1, -1, -1,
                                                                0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, -1, -1, -1, -1));
      uint8_t* o = out + static_cast<std::ptrdiff_t>(x) * 3;
      const __m128i l0 = _mm256_castsi256_si128(pk), l1 = _mm256_extracti128_si256(pk, 1);
      _mm_storeu_si128(reinterpret_cast<__m128i*>(o), l0);          // bytes 12..15 rewritten next
      _mm_storel_epi64(reinterpret_cast<__m128i*>(o + 12), l1);
      _mm_storeu_si32(o + 20, _mm_srli_si128(l1, 8));
    }
  }
}

// 16 bytes at p (low lane) and at q (high lane)
__attribute__((target("avx2,fma"))) inline __m256i window2(const uint8_t* p, const uint8_t* q) {
  return _mm256_set_m128i(_mm_loadu_si128(reinterpret_cast<const __m128i*>(q)), _mm_loadu_si128(reinterpret_cast<const __m128i*>(p)));
}

// Pair form of the corner fetch: one byte shuffle per source row gives each pixel's dword
// [a 0 b 0] (left and right corner as 16-bit halves, index [ia 0x80 ib 0x80]); the left value is
// the low half (and), the horizontal difference b - a one multiply-add of the halves by (-1, 1).
// The integers, and so the floats and the result, are those of bilinear8 on separate a, b, d, e,
// with half the shuffles (and half the byte blends where a pixel's rows differ).
__attribute__((target("avx2,fma"))) inline __m256i bilinear8_pairs(__m256 fx, __m256 fy, __m256i top, __m256i bot) {
  const __m256i lo = _mm256_set1_epi32(0xffff), dif = _mm256_set1_epi32(0x0001ffff);
  const __m256 a = _mm256_cvtepi32_ps(_mm256_and_si256(top, lo)), ab = _mm256_cvtepi32_ps(_mm256_madd_epi16(top, dif));
  const __m256 d = _mm256_cvtepi32_ps(_mm256_and_si256(bot, lo)), de = _mm256_cvtepi32_ps(_mm256_madd_epi16(bot, dif));
  const __m256 t = _mm256_fmadd_ps(fx, ab, a), b = _mm256_fmadd_ps(fx, de, d);
  return _mm256_cvtps_epi32(_mm256_fmadd_ps(fy, _mm256_sub_ps(b, t), t));
}
// pairs of eight pixels whose top corners lie in window row R0 (m = 0) or R1 (m = ~0) and bottom
// corners in the next row; ip = pair shuffle index
__attribute__((target("avx2,fma"))) inline __m256i pairs3(__m256i R0, __m256i R1, __m256i R2, __m256i ip, __m256i m,
                                                          __m256 fx, __m256 fy) {
  const __m256i p1 = _mm256_shuffle_epi8(R1, ip);
  return bilinear8_pairs(fx, fy, _mm256_blendv_epi8(_mm256_shuffle_epi8(R0, ip), p1, m),
                         _mm256_blendv_epi8(p1, _mm256_shuffle_epi8(R2, ip), m));
}
// the same when every top corner is in row R0 (no blend)
__attribute__((target("avx2,fma"))) inline __m256i pairs2(__m256i R0, __m256i R1, __m256i ip, __m256 fx, __m256 fy) {
  return bilinear8_pairs(fx, fy, _mm256_shuffle_epi8(R0, ip), _mm256_shuffle_epi8(R1, ip));
}

// Row kernel, blocks of eight output pixels. Fast path (nearly every block of a smooth map): the
// block's 2x2 neighbourhoods lie in one 16-byte window (mono: one for the block; RGB: one per
// four pixels = 128-bit lane) of the three source rows r0, r0 + 1, r0 + 2, r0 the smaller row of
// the block's first and last pixels. A pixel's top corners are in row r0 or r0 + 1 (a byte blend
// of two pair shuffles picks them, see bilinear8_pairs), its bottom corners in the row below, so a block that crosses a
// source row -- a quarter of all blocks under strong distortion -- stays on the fast path. The
// windows are checked to lie inside the image, so every pixel of such a block is valid (no clamp,
// no fill); NaN positions convert to INT_MIN and fail the window test. Other blocks go to
// remap_block_u8_avx2. The weights and the blend are those of the other kernels, so the output is
// bit-identical to them.
// Two passes over chunks of 32 blocks: pass A computes the weights, window offsets, shuffle
// indices and the path of every block (no image loads, no branches, all in vector lanes: the
// scalar bounds and offsets it had cost more issue slots than the lanes do); pass B fetches and blends.
// Splitting the long per-block dependency chain (position -> window address -> load -> shuffle ->
// blend -> store) lets the out-of-order core overlap more blocks (~10-15 % faster than one pass).
template <int C>
__attribute__((target("avx2,fma"))) inline void remap_row_u8_avx2(
    const ImageView<const uint8_t>& src, uint8_t* RAYCAL_RESTRICT out, const float* RAYCAL_RESTRICT u0x,
    const float* RAYCAL_RESTRICT dux, const float* RAYCAL_RESTRICT u0y, const float* RAYCAL_RESTRICT duy,
    float ft, int x0, int x1, uint8_t fill) {
  static_assert(C == 1 || C == 3, "mono or RGB");
  constexpr int NB = 32;   // blocks per chunk
  // per block (one base register for all of a block's fields): weights, row mask, pair shuffle
  // index, window offsets of the low and high lane
  struct alignas(32) Blk { float fx[8], fy[8]; int32_t m[8], ia[8], off[8]; };
  Blk blk[NB];
  int8_t kind[NB];         // 0 general, 2 two rows, 3 three rows
  const __m256 vt = _mm256_set1_ps(ft);
  const uint8_t* bytes = src.data;
  const std::ptrdiff_t st = src.stride;
  constexpr int span = C == 1 ? 14 : 3;
  const int cbmax = C == 1 ? src.width - 16 : src.width - 6;
  const int rmax = src.height - 3;
  // window offsets in int32 lanes, window bounds in int16 lanes (larger images: general path)
  const bool windows = cbmax >= 0 && rmax >= 0 && cbmax < 32767 && rmax < 32767 && st > 0 &&
                       static_cast<long long>(st) * src.height < 0x7fffffffLL;
  const __m256i lim = _mm256_setr_epi16(span, span, span, span, 1, 1, 1, 1, span, span, span, span, 1, 1, 1, 1);
  const __m256i bidx = C == 1 ? _mm256_setzero_si256() : _mm256_setr_epi32(0, 0, 0, 0, 4, 4, 4, 4);
  const __m256i last = _mm256_set1_epi32(7), zero = _mm256_setzero_si256();
  // pair shuffle index [dc 0x80 dc + 1 0x80] (mono; RGB: [3 dc 0x80 3 dc + 3 0x80])
  const __m256i k80 = _mm256_set1_epi32(static_cast<int>(C == 1 ? 0x80018000u : 0x80038000u));
  // window bounds 0 <= cb <= cbmax, 0 <= r0 <= rmax as int16 (packs: a negative or NaN value
  // saturates to 0x8000, above every bound as unsigned)
  const short bc = static_cast<short>(windows ? cbmax : 0), br = static_cast<short>(windows ? rmax : 0);
  const __m256i blim = _mm256_setr_epi16(bc, bc, bc, bc, br, br, br, br, bc, bc, bc, bc, br, br, br, br);
  const __m256i vst = _mm256_set1_epi32(static_cast<int>(windows ? st : 0));
  const int wflag = windows;
  int x = x0;
  while (x + 8 <= x1) {
    const int nb = std::min(NB, (x1 - x) / 8);
    // pass A
    for (int j = 0; j < nb; ++j) {
      const int xx = x + 8 * j;
      const __m256 sx = _mm256_fmadd_ps(vt, _mm256_loadu_ps(dux + xx), _mm256_loadu_ps(u0x + xx));
      const __m256 sy = _mm256_fmadd_ps(vt, _mm256_loadu_ps(duy + xx), _mm256_loadu_ps(u0y + xx));
      const __m256 flx = _mm256_floor_ps(sx), fly = _mm256_floor_ps(sy);
      const __m256i ix = _mm256_cvttps_epi32(flx), iy = _mm256_cvttps_epi32(fly);
      const __m256i cbv = _mm256_permutevar8x32_epi32(ix, bidx);
      const __m256i r0v = _mm256_min_epi32(_mm256_permutevar8x32_epi32(iy, zero), _mm256_permutevar8x32_epi32(iy, last));
      const __m256i dc = _mm256_sub_epi32(ix, cbv), dr = _mm256_sub_epi32(iy, r0v);
      const __m256i excess = _mm256_or_si256(_mm256_subs_epu16(_mm256_packs_epi32(dc, dr), lim),
                                             _mm256_subs_epu16(_mm256_packs_epi32(cbv, r0v), blim));
      const int ok = wflag & _mm256_testz_si256(excess, excess);
      kind[j] = static_cast<int8_t>(ok * (C == 3 && _mm256_testz_si256(dr, dr) ? 2 : 3));
      Blk& b = blk[j];
      _mm256_store_ps(b.fx, _mm256_sub_ps(sx, flx));
      _mm256_store_ps(b.fy, _mm256_sub_ps(sy, fly));
      _mm256_store_si256(reinterpret_cast<__m256i*>(b.m), _mm256_sub_epi32(zero, dr));
      const __m256i bo = C == 1 ? dc : _mm256_add_epi32(dc, _mm256_add_epi32(dc, dc));   // byte offset in the window
      _mm256_store_si256(reinterpret_cast<__m256i*>(b.ia),
                         _mm256_add_epi32(_mm256_add_epi32(bo, _mm256_slli_epi32(bo, 16)), k80));
      _mm256_store_si256(reinterpret_cast<__m256i*>(b.off),   // lanes 0 and 4: the windows' offsets
                         _mm256_add_epi32(_mm256_mullo_epi32(r0v, vst),
                                          C == 1 ? cbv : _mm256_add_epi32(cbv, _mm256_add_epi32(cbv, cbv))));
    }
    // pass B
    for (int j = 0; j < nb; ++j, x += 8) {
      if (!kind[j]) { remap_block_u8_avx2<C>(src, out, u0x, dux, u0y, duy, ft, x, fill); continue; }
      const Blk& b = blk[j];
      const __m256 fx = _mm256_load_ps(b.fx), fy = _mm256_load_ps(b.fy);
      const __m256i m = _mm256_load_si256(reinterpret_cast<const __m256i*>(b.m));
      const __m256i ia = _mm256_load_si256(reinterpret_cast<const __m256i*>(b.ia));
      const uint8_t* p0 = bytes + b.off[0];
      _mm_prefetch(reinterpret_cast<const char*>(p0 + 3 * st), _MM_HINT_T0);
      if constexpr (C == 1) {
        const __m256i R0 = _mm256_broadcastsi128_si256(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p0)));
        const __m256i R1 = _mm256_broadcastsi128_si256(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p0 + st)));
        const __m256i R2 = _mm256_broadcastsi128_si256(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p0 + 2 * st)));
        const __m256i w = pairs3(R0, R1, R2, ia, m, fx, fy);
        const __m128i p16 = _mm_packs_epi32(_mm256_castsi256_si128(w), _mm256_extracti128_si256(w, 1));
        _mm_storel_epi64(reinterpret_cast<__m128i*>(out + x), _mm_packus_epi16(p16, p16));
      } else {
        const uint8_t* p4 = bytes + b.off[4];
        const __m256i R0 = window2(p0, p4), R1 = window2(p0 + st, p4 + st);
        const __m256i i1 = _mm256_add_epi32(ia, _mm256_set1_epi32(0x00010001));   // next channel
        const __m256i i2 = _mm256_add_epi32(ia, _mm256_set1_epi32(0x00020002));
        __m256i v0, v1, v2;
        if (kind[j] == 2) {
          v0 = pairs2(R0, R1, ia, fx, fy);
          v1 = pairs2(R0, R1, i1, fx, fy);
          v2 = pairs2(R0, R1, i2, fx, fy);
        } else {
          const __m256i R2 = window2(p0 + 2 * st, p4 + 2 * st);
          v0 = pairs3(R0, R1, R2, ia, m, fx, fy);
          v1 = pairs3(R0, R1, R2, i1, m, fx, fy);
          v2 = pairs3(R0, R1, R2, i2, m, fx, fy);
        }
        const __m256i b8 = _mm256_packus_epi16(_mm256_packs_epi32(v0, v1), _mm256_packs_epi32(v2, v2));
        const __m256i pk = _mm256_shuffle_epi8(b8, _mm256_setr_epi8(0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11, -1, -1, -1, -1,
                                                                    0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11, -1, -1, -1, -1));
        uint8_t* o = out + static_cast<std::ptrdiff_t>(x) * 3;
        const __m128i l0 = _mm256_castsi256_si128(pk), l1 = _mm256_extracti128_si256(pk, 1);
        _mm_storeu_si128(reinterpret_cast<__m128i*>(o), l0);
        _mm_storel_epi64(reinterpret_cast<__m128i*>(o + 12), l1);
        _mm_storeu_si32(o + 20, _mm_srli_si128(l1, 8));
      }
    }
  }
  if (x < x1) remap_block_scalar<C>(src, out, u0x, dux, u0y, duy, ft, x, x1, fill);
}

inline bool cpu_has_avx2() {
  static const bool has = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  return has;
}

// linear upsampling of node values X (nc, padded to nc + 9 with X[nc - 1]) to W pixels plus a
// position, ox[x] = X[k] + t (X[k+1] - X[k]) + c + (plus_x ? x : 0) with k = kx[x], t = tx[x]:
// eight pixels span at most eight nodes (kx steps by <= 1), so permutes of the eight values from
// X[kx[x]] and X[kx[x] + 1] give them.
__attribute__((target("avx2,fma"))) inline void upsample_avx2(const float* X, const int32_t* kx, const float* tx,
                                                              float* ox, int W, float c, bool plus_x) {
  const __m256 lane = plus_x ? _mm256_setr_ps(0, 1, 2, 3, 4, 5, 6, 7) : _mm256_setzero_ps();
  const __m256 eight = _mm256_set1_ps(plus_x ? 8.f : 0.f);
  __m256 base = _mm256_add_ps(_mm256_set1_ps(c), lane);   // c + x (exact integers in float)
  int x = 0;
  for (; x + 8 <= W; x += 8, base = _mm256_add_ps(base, eight)) {
    const int k0 = kx[x];
    const __m256i K = _mm256_sub_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(kx + x)), _mm256_set1_epi32(k0));
    const __m256 a = _mm256_permutevar8x32_ps(_mm256_loadu_ps(X + k0), K);
    const __m256 d = _mm256_sub_ps(_mm256_permutevar8x32_ps(_mm256_loadu_ps(X + k0 + 1), K), a);
    _mm256_storeu_ps(ox + x, _mm256_add_ps(_mm256_add_ps(a, _mm256_mul_ps(_mm256_loadu_ps(tx + x), d)), base));
  }
  for (; x < W; ++x) ox[x] = (X[kx[x]] + tx[x] * (X[kx[x] + 1] - X[kx[x]])) + (c + (plus_x ? static_cast<float>(x) : 0.f));
}

// upsample_avx2 of the x and y node values of one table row at once (positions ox = X(x) + x,
// oy = Y(x) + cy, the same floats), with the differences to the previous table row's positions
// (dx = ox - px, dy = oy - py) in the same pass: one index computation and one sweep instead of four
__attribute__((target("avx2,fma"))) inline void upsample_xy_avx2(const float* X, const float* Y, const int32_t* kx,
                                                                 const float* tx, float cy, const float* px,
                                                                 const float* py, float* ox, float* oy, float* dx,
                                                                 float* dy, int W) {
  __m256 base = _mm256_setr_ps(0, 1, 2, 3, 4, 5, 6, 7);   // x (exact integers in float)
  const __m256 eight = _mm256_set1_ps(8.f), vcy = _mm256_set1_ps(cy);
  int x = 0;
  for (; x + 8 <= W; x += 8, base = _mm256_add_ps(base, eight)) {
    const int k0 = kx[x];
    const __m256i K = _mm256_sub_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(kx + x)), _mm256_set1_epi32(k0));
    const __m256 t = _mm256_loadu_ps(tx + x);
    const __m256 ax = _mm256_permutevar8x32_ps(_mm256_loadu_ps(X + k0), K);
    const __m256 bx = _mm256_sub_ps(_mm256_permutevar8x32_ps(_mm256_loadu_ps(X + k0 + 1), K), ax);
    const __m256 ay = _mm256_permutevar8x32_ps(_mm256_loadu_ps(Y + k0), K);
    const __m256 by = _mm256_sub_ps(_mm256_permutevar8x32_ps(_mm256_loadu_ps(Y + k0 + 1), K), ay);
    const __m256 ux = _mm256_add_ps(_mm256_add_ps(ax, _mm256_mul_ps(t, bx)), base);
    const __m256 uy = _mm256_add_ps(_mm256_add_ps(ay, _mm256_mul_ps(t, by)), vcy);
    _mm256_storeu_ps(ox + x, ux);
    _mm256_storeu_ps(oy + x, uy);
    _mm256_storeu_ps(dx + x, _mm256_sub_ps(ux, _mm256_loadu_ps(px + x)));
    _mm256_storeu_ps(dy + x, _mm256_sub_ps(uy, _mm256_loadu_ps(py + x)));
  }
  for (; x < W; ++x) {
    ox[x] = (X[kx[x]] + tx[x] * (X[kx[x] + 1] - X[kx[x]])) + static_cast<float>(x);
    oy[x] = (Y[kx[x]] + tx[x] * (Y[kx[x] + 1] - Y[kx[x]])) + cy;
    dx[x] = ox[x] - px[x];
    dy[x] = oy[x] - py[x];
  }
}

// diff[x] = a[x] - b[x] (the row difference the remap kernels interpolate with)
__attribute__((target("avx2,fma"))) inline void sub_rows_avx2(const float* a, const float* b, float* diff, int W) {
  int x = 0;
  for (; x + 8 <= W; x += 8) _mm256_storeu_ps(diff + x, _mm256_sub_ps(_mm256_loadu_ps(a + x), _mm256_loadu_ps(b + x)));
  for (; x < W; ++x) diff[x] = a[x] - b[x];
}

// out[x] = a[x] + t (b[x] - a[x]) fused, as in the remap kernel
__attribute__((target("avx2,fma"))) inline void lerp_rows_avx2(const float* a, const float* b, float t, float* out, int W) {
  const __m256 vt = _mm256_set1_ps(t);
  int x = 0;
  for (; x + 8 <= W; x += 8) {
    const __m256 va = _mm256_loadu_ps(a + x);
    _mm256_storeu_ps(out + x, _mm256_fmadd_ps(vt, _mm256_sub_ps(_mm256_loadu_ps(b + x), va), va));
  }
  for (; x < W; ++x) out[x] = std::fma(t, b[x] - a[x], a[x]);
}

// node values of one table row, ox[k] = sum_i v[i] tlx[i][k] (same for y), eight columns at a
// time accumulated in registers over the n terms
__attribute__((target("avx2,fma"))) inline void node_row_avx2(const float* v, int n, int nc, const float* tlx,
                                                              const float* tly, float* ox, float* oy) {
  int k = 0;
  for (; k + 8 <= nc; k += 8) {
    __m256 ax = _mm256_setzero_ps(), ay = _mm256_setzero_ps();
    for (int i = 0; i < n; ++i) {
      const __m256 w = _mm256_broadcast_ss(v + i);
      const size_t o = static_cast<size_t>(i) * nc + k;
      ax = _mm256_fmadd_ps(_mm256_loadu_ps(tlx + o), w, ax);
      ay = _mm256_fmadd_ps(_mm256_loadu_ps(tly + o), w, ay);
    }
    _mm256_storeu_ps(ox + k, ax);
    _mm256_storeu_ps(oy + k, ay);
  }
  for (; k < nc; ++k) {
    float sx = 0.f, sy = 0.f;
    for (int i = 0; i < n; ++i) { sx += tlx[static_cast<size_t>(i) * nc + k] * v[i]; sy += tly[static_cast<size_t>(i) * nc + k] * v[i]; }
    ox[k] = sx; oy[k] = sy;
  }
}
#endif

template <class T>
inline void remap_row(const ImageView<const T>& src, T* out, const float* mx, const float* my,
                      int a, int b, T fill) {
  const int C = src.channels;
#if RAYCAL_SSE2
  if constexpr (sizeof(T) == 1) {
    if (C == 1) { remap_row_u8c1_sse2(src, out, mx, my, a, b, fill); return; }
    if (C == 3) { remap_row_u8c3_sse2(src, out, mx, my, a, b, fill); return; }
  }
#endif
  if (C == 1) remap_row_fixed<T, 1>(src, out, mx, my, a, b, fill);
  else if (C == 3) remap_row_fixed<T, 3>(src, out, mx, my, a, b, fill);
  else remap_row_generic<T>(src, out, mx, my, a, b, fill);
}

// Per-thread row state: the column interpolation index/weight of every output pixel (computed
// once), and the node values of the two table rows bracketing the current output row (computed
// once per table row: the node field of row y is the linear interpolation of those two, because
// LV is linearly interpolated and the field is linear in LV).
struct RowState {
  std::vector<int32_t> kx, lo;
  std::vector<float> tx, n0x, n0y, n1x, n1y, mx, my, tlx, tly, u0x, u0y, u1x, u1y, dux, duy;
  int cached = -1;
  explicit RowState(const ff::Tables& map, int W)
      : kx(W), tx(W), n0x(map.ncol + 9), n0y(map.ncol + 9), n1x(map.ncol + 9), n1y(map.ncol + 9),
        mx(W), my(W),
        tlx(static_cast<size_t>(map.n) * map.ncol), tly(static_cast<size_t>(map.n) * map.ncol),
        u0x(W), u0y(W), u1x(W), u1y(W), dux(W), duy(W) {
    // transposed copies (term-major) so a table row's node values are n vectorisable axpys
    for (int k = 0; k < map.ncol; ++k)
      for (int i = 0; i < map.n; ++i) {
        tlx[static_cast<size_t>(i) * map.ncol + k] = map.lhx[static_cast<size_t>(k) * map.n + i];
        tly[static_cast<size_t>(i) * map.ncol + k] = map.lhy[static_cast<size_t>(k) * map.n + i];
      }
    for (int x = 0; x < W; ++x) {
      int k; double t;
      ff::axis_weight(x, map.width, map.step, map.ncol, k, t);
      kx[x] = k; tx[x] = static_cast<float>(t);
    }
    // lo[k] .. lo[k + 1]: the output pixels interpolated in node interval k
    lo.assign(static_cast<size_t>(std::max(map.ncol, 2)), W);
    lo[0] = 0;
    for (int x = W - 1; x >= 0; --x) lo[static_cast<size_t>(kx[x])] = std::min(lo[static_cast<size_t>(kx[x])], x);
    for (int k = static_cast<int>(lo.size()) - 2; k >= 0; --k) lo[k] = std::min(lo[k], lo[k + 1]);
    lo.back() = W;
  }
  // node values of table row l into ox, oy (ncol values, then 9 copies of the last: padding
  // for the AVX2 upsampling)
  void node_row_t(const ff::Tables& map, int l, float* RAYCAL_RESTRICT ox, float* RAYCAL_RESTRICT oy) const {
    node_row_core(map, l, ox, oy);
    const int nc = map.ncol;
    for (int k = nc; k < nc + 9; ++k) { ox[k] = ox[nc - 1]; oy[k] = oy[nc - 1]; }
  }
  void node_row_core(const ff::Tables& map, int l, float* RAYCAL_RESTRICT ox, float* RAYCAL_RESTRICT oy) const {
    const int nc = map.ncol;
    const float* v = map.lv + static_cast<size_t>(l) * map.n;
#if RAYCAL_AVX2_DISPATCH
    if (cpu_has_avx2()) { node_row_avx2(v, map.n, nc, tlx.data(), tly.data(), ox, oy); return; }
#endif
    std::fill(ox, ox + nc, 0.f); std::fill(oy, oy + nc, 0.f);
    for (int i = 0; i < map.n; ++i) {
      const float w = v[i];
      const float* RAYCAL_RESTRICT a = tlx.data() + static_cast<size_t>(i) * nc;
      const float* RAYCAL_RESTRICT b = tly.data() + static_cast<size_t>(i) * nc;
      for (int k = 0; k < nc; ++k) { ox[k] += a[k] * w; oy[k] += b[k] * w; }
    }
  }
  // upsample node values (ncol) to every output pixel (W) by linear interpolation in x, plus
  // the position c (+ x): ox[x] = node field + c + x
  void upsample(const ff::Tables& map, const float* X, float* RAYCAL_RESTRICT ox, int W, float c, bool plus_x) const {
#if RAYCAL_AVX2_DISPATCH
    if (map.ncol >= 2 && cpu_has_avx2()) { upsample_avx2(X, kx.data(), tx.data(), ox, W, c, plus_x); return; }
#endif
    const float* t_ = tx.data();
    if (map.ncol < 2) {
      std::fill(ox, ox + W, X[0]);
    } else {
      for (int k = 0; k + 1 < map.ncol; ++k) {
        const float ax = X[k], bx = X[k + 1] - X[k];
        const int e = lo[static_cast<size_t>(k) + 1];
        for (int x = lo[k]; x < e; ++x) ox[x] = ax + t_[x] * bx;
      }
    }
    for (int x = 0; x < W; ++x) ox[x] += c + (plus_x ? static_cast<float>(x) : 0.f);
  }
  // Source positions (x + dx, y + dy) of output row y: linear interpolation, weight ft, between
  // the upsampled rows u0, u1 of the two table rows l, l + 1 bracketing y, stored as absolute
  // positions (x + dx_l(x), y_l + dy_l(x) with y_l = (l + 1/2) s - 1/2 and y_l + s for row l + 1),
  // so that y = y_l + ft s makes the interpolation the position itself. Recomputed only when y
  // enters a new table interval (row l + 1 of one interval is row l of the next).
  float ft = 0.f;
  void prepare(const ff::Tables& map, int y, int W) {
    int l; double t;
    ff::axis_weight(y, map.height, map.step, map.nrow, l, t);
    const double yl = (l + 0.5) * map.step - 0.5;
    ft = static_cast<float>((y - yl) / map.step);   // = t (also for a single table row)
    if (l == cached) return;
    const int l1 = map.nrow > 1 ? l + 1 : l;
    if (cached >= 0 && l == cached + 1) {
      u0x.swap(u1x); u0y.swap(u1y);
    } else {
      node_row_t(map, l, n0x.data(), n0y.data());
      upsample(map, n0x.data(), u0x.data(), W, 0.f, true);
      upsample(map, n0y.data(), u0y.data(), W, static_cast<float>(yl), false);
    }
    node_row_t(map, l1, n1x.data(), n1y.data());
#if RAYCAL_AVX2_DISPATCH
    if (map.ncol >= 2 && cpu_has_avx2()) {
      upsample_xy_avx2(n1x.data(), n1y.data(), kx.data(), tx.data(), static_cast<float>(yl + map.step), u0x.data(),
                       u0y.data(), u1x.data(), u1y.data(), dux.data(), duy.data(), W);
      cached = l;
      return;
    }
#endif
    upsample(map, n1x.data(), u1x.data(), W, 0.f, true);
    upsample(map, n1y.data(), u1y.data(), W, static_cast<float>(yl + map.step), false);
#if RAYCAL_AVX2_DISPATCH
    if (cpu_has_avx2()) { sub_rows_avx2(u1x.data(), u0x.data(), dux.data(), W); sub_rows_avx2(u1y.data(), u0y.data(), duy.data(), W); }
    else
#endif
    for (int x = 0; x < W; ++x) { dux[x] = u1x[x] - u0x[x]; duy[x] = u1y[x] - u0y[x]; }
    cached = l;
  }
  void row(const ff::Tables& map, int y, int W) {
    prepare(map, y, W);
    const float* RAYCAL_RESTRICT a = u0x.data(); const float* RAYCAL_RESTRICT b = u1x.data();
    const float* RAYCAL_RESTRICT c = u0y.data(); const float* RAYCAL_RESTRICT d = u1y.data();
    float* RAYCAL_RESTRICT ox = mx.data();
    float* RAYCAL_RESTRICT oy = my.data();
#if RAYCAL_AVX2_DISPATCH
    if (cpu_has_avx2()) { lerp_rows_avx2(a, b, ft, ox, W); lerp_rows_avx2(c, d, ft, oy, W); return; }
#endif
    for (int x = 0; x < W; ++x) { ox[x] = a[x] + ft * (b[x] - a[x]); oy[x] = c[x] + ft * (d[x] - c[x]); }
  }
};

template <class T>
inline void rectify_rows(const ff::Tables& map, const ImageView<const T>& src, ImageView<T>& dst,
                         const int32_t* spans, T fill, int y0, int y1) {
  const int W = dst.width, C = dst.channels;
  RowState st(map, W);
#if RAYCAL_AVX2_DISPATCH
  const bool avx2 = cpu_has_avx2();
#endif
  for (int y = y0; y < y1; ++y) {
    T* out = dst.data + static_cast<std::ptrdiff_t>(y) * dst.stride;
    int a = 0, b = W;
    if (spans) { a = std::max(0, static_cast<int>(spans[2 * y])); b = std::min(W, static_cast<int>(spans[2 * y + 1])); }
    if (b <= a) { std::fill(out, out + static_cast<std::ptrdiff_t>(W) * C, fill); continue; }
    std::fill(out, out + static_cast<std::ptrdiff_t>(a) * C, fill);
    std::fill(out + static_cast<std::ptrdiff_t>(b) * C, out + static_cast<std::ptrdiff_t>(W) * C, fill);
#if RAYCAL_AVX2_DISPATCH
    if constexpr (sizeof(T) == 1) {
      if ((C == 1 || C == 3) && avx2) {
        st.prepare(map, y, W);
        if (C == 1)
          remap_row_u8_avx2<1>(src, out, st.u0x.data(), st.dux.data(), st.u0y.data(), st.duy.data(), st.ft, a, b, fill);
        else
          remap_row_u8_avx2<3>(src, out, st.u0x.data(), st.dux.data(), st.u0y.data(), st.duy.data(), st.ft, a, b, fill);
        continue;
      }
    }
#endif
    st.row(map, y, W);
    remap_row<T>(src, out, st.mx.data(), st.my.data(), a, b, fill);
  }
}

}  // namespace detail

// Rectify src into dst (dst.width x dst.height must equal the map's domain; same channels).
// Returns false on mismatched arguments. threads <= 0 means hardware concurrency.
template <class T>
inline bool rectify(const ff::Tables& map, const ImageView<const T>& src, ImageView<T>& dst,
                    const int32_t* spans = nullptr, T fill = 0, int threads = 1) {
  if (dst.width != map.width || dst.height != map.height || src.channels != dst.channels ||
      src.width < 2 || src.height < 2 || !src.data || !dst.data)
    return false;
  if (threads <= 0) {
    unsigned h = std::thread::hardware_concurrency();
    threads = h ? static_cast<int>(h) : 1;
  }
  threads = std::max(1, std::min(threads, dst.height));
  if (threads == 1) {
    detail::rectify_rows<T>(map, src, dst, spans, fill, 0, dst.height);
    return true;
  }
  std::vector<std::thread> pool;
  pool.reserve(static_cast<size_t>(threads - 1));
  const int H = dst.height;
  auto band = [&](int t) {
    const int y0 = static_cast<int>(static_cast<long long>(H) * t / threads);
    const int y1 = static_cast<int>(static_cast<long long>(H) * (t + 1) / threads);
    detail::rectify_rows<T>(map, src, dst, spans, fill, y0, y1);
  };
  for (int t = 1; t < threads; ++t) pool.emplace_back(band, t);
  band(0);   // the calling thread takes the first band
  for (auto& th : pool) th.join();
  return true;
}

// The equivalent dense float maps (source x, y per output pixel), for OpenCV users (cv::remap).
inline void dense_maps(const ff::Tables& map, float* mapx, float* mapy) {
  const int W = map.width;
  detail::RowState st(map, W);
  for (int y = 0; y < map.height; ++y) {
    st.row(map, y, W);
    std::copy(st.mx.begin(), st.mx.end(), mapx + static_cast<std::ptrdiff_t>(y) * W);
    std::copy(st.my.begin(), st.my.end(), mapy + static_cast<std::ptrdiff_t>(y) * W);
  }
}

}  // namespace raycal
