// Point-symmetry refinement of chessboard corners (X-junctions) with the first-order propagation
// of pixel noise: the compiled form of raycal.detect.refine.refine_symmetric for the cubic
// B-spline sampling (interp="bspline"), with or without the quadratic warp of the symmetry.
// Dependency-free; the Python reference and the model's derivation are in
// src/raycal/detect/refine.py (tests/test_detect_native.py checks both agree).
//
// Per corner c with window radius R, for the integer pixels p_k of the disc |k| <= ceil(R) + 0.7072
// around base = round(c):  r_k = S(p_k) - I(2c - p_k + q(delta_k)),  w_k = (1 - |delta_k|^2/R^2)^2,
// S the spline at the pixel (stencil 1/6, 2/3, 1/6), I the spline with coefficients img; damped
// Gauss-Newton on (c, q); then the map B_i of every raw pixel on the parameters (scatter, and the
// pre-smoothing as its adjoint), Cov = M^-1 (sum B B^T) M^-1 and the a-posteriori residual level.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "raycal/corner_noise.hpp"
#include "raycal/tap_rows.hpp"
#include "raycal/cond_bound.hpp"

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#include <immintrin.h>
#define RAYCAL_SYMCORNER_AVX2 1
#endif

namespace raycal {
namespace symcorner {

// four doubles as one GCC vector (AVX2 register in the avx2 clones, two SSE registers otherwise),
// unaligned; the 8 parameters' coefficients of a pixel are two of them
typedef double v4d __attribute__((vector_size(32), aligned(8)));

struct Image {
  const double* img;   // smoothed image: the spline's coefficients (h*w, row-major)
  const double* at;    // the spline at the integer pixels (h*w)
  int64_t h, w;
};

struct Options {
  double sigma_n = 1.0;
  int max_iter = 30;
  double tol = 1e-3;
  double settle = 0.02;
  bool quadratic = true;
  bool inflate = false;
  bool want_cov = true;
  bool want_influence = false;
  int64_t rmax = 2;              // ceil(max radius) over the batch: sets the common patch size
  std::vector<double> kern;      // pre-smoothing kernel (odd length, normalised)
  double dof_div = 1.0;          // 2 (sum rho^2)^2 of the residual kernel's correlation
  const double* acov = nullptr;  // noise autocovariance (2 acov_lag + 1)^2: the noise terms
  int64_t acov_lag = 0;          //   of corner_noise.hpp in the Result (no influence maps needed)
};

struct Result {
  double c[2];
  bool ok;
  double sres, dof;
  double cov[4];
  int iters;
  int64_t origin[2];
  double noise[4], q[4];         // with Options::acov: sum u u^T C and sum u u^T
};

inline void bspline_w(double f, double* w, double* d) {
  const double g = 1.0 - f, f2 = f * f, f3 = f2 * f;
  const double s6 = 1.0 / 6.0;       // products, not divisions (1-ulp different from refine.py)
  w[0] = g * g * g * s6;
  w[1] = 0.5 * f3 - f2 + 2.0 / 3.0;
  w[2] = -0.5 * f3 + 0.5 * f2 + 0.5 * f + 1.0 / 6.0;
  w[3] = f3 * s6;
  d[0] = -0.5 * g * g;
  d[1] = 1.5 * f2 - 2.0 * f;
  d[2] = -1.5 * f2 + f + 0.5;
  d[3] = 0.5 * f2;
}

// cond2(a) < limit for a symmetric matrix (cyclic Jacobi eigenvalues); false when not finite
inline bool sym_cond_ok(const double* a, int n, double limit = 1e10) {
  double m[64];
  for (int i = 0; i < n * n; ++i) {
    if (!std::isfinite(a[i])) return false;
    m[i] = a[i];
  }
  for (int sweep = 0; sweep < 60; ++sweep) {
    double off = 0, dia = 0;
    for (int i = 0; i < n; ++i) {
      dia += m[i * n + i] * m[i * n + i];
      for (int j = i + 1; j < n; ++j) off += m[i * n + j] * m[i * n + j];
    }
    if (off <= 1e-30 * dia || off == 0.0) break;
    for (int p = 0; p < n; ++p)
      for (int q = p + 1; q < n; ++q) {
        const double apq = m[p * n + q];
        if (apq == 0.0) continue;
        const double app = m[p * n + p], aqq = m[q * n + q];
        const double theta = (aqq - app) / (2.0 * apq);
        const double t = (theta >= 0 ? 1.0 : -1.0) / (std::fabs(theta) + std::sqrt(theta * theta + 1.0));
        const double cs = 1.0 / std::sqrt(t * t + 1.0), sn = t * cs;
        for (int k = 0; k < n; ++k) {
          const double akp = m[k * n + p], akq = m[k * n + q];
          m[k * n + p] = cs * akp - sn * akq;
          m[k * n + q] = sn * akp + cs * akq;
        }
        for (int k = 0; k < n; ++k) {
          const double apk = m[p * n + k], aqk = m[q * n + k];
          m[p * n + k] = cs * apk - sn * aqk;
          m[q * n + k] = sn * apk + cs * aqk;
        }
      }
  }
  double lo = m[0], hi = m[0];
  for (int i = 1; i < n; ++i) {
    lo = std::min(lo, m[i * n + i]);
    hi = std::max(hi, m[i * n + i]);
  }
  return hi < limit * lo;
}

// inverse by Gauss-Jordan with partial pivoting; false when singular
inline bool invert(const double* a, double* out, int n) {
  double m[64], r[64];
  for (int i = 0; i < n * n; ++i) { m[i] = a[i]; r[i] = 0.0; }
  for (int i = 0; i < n; ++i) r[i * n + i] = 1.0;
  for (int col = 0; col < n; ++col) {
    int piv = col;
    for (int i = col + 1; i < n; ++i)
      if (std::fabs(m[i * n + col]) > std::fabs(m[piv * n + col])) piv = i;
    if (m[piv * n + col] == 0.0) return false;
    if (piv != col)
      for (int k = 0; k < n; ++k) { std::swap(m[col * n + k], m[piv * n + k]); std::swap(r[col * n + k], r[piv * n + k]); }
    const double d = 1.0 / m[col * n + col];
    for (int k = 0; k < n; ++k) { m[col * n + k] *= d; r[col * n + k] *= d; }
    for (int i = 0; i < n; ++i) {
      if (i == col) continue;
      const double f = m[i * n + col];
      if (f == 0.0) continue;
      for (int k = 0; k < n; ++k) { m[i * n + k] -= f * m[col * n + k]; r[i * n + k] -= f * r[col * n + k]; }
    }
  }
  for (int i = 0; i < n * n; ++i) out[i] = r[i];
  return true;
}

// per-window-pixel quantities of one evaluation
struct Eval {
  std::vector<double> wt, r, jac;            // jac: npar * K (parameter-major)
  std::vector<int64_t> pxi, pyi, qx0, qy0;
  std::vector<double> wx, wy;                // 4 * K
  int K = 0;
};

class Refiner {
 public:
  Refiner(const Image& im, const Options& o, bool simd = true) : im_(im), o_(o) {
#ifdef RAYCAL_SYMCORNER_AVX2
    // four pixels at a time where the CPU has AVX2 and FMA and 32-bit pixel indices suffice
    avx2_ = simd && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
            im.h * im.w < ((int64_t)1 << 31) - 4 * im.w;
#else
    (void)simd;
#endif
  }

  void window(double rad) {
    const int64_t R = (int64_t)std::ceil(rad);
    kx_.clear();
    ky_.clear();
    const double lim = (R + 0.7072) * (R + 0.7072);
    for (int64_t y = -R; y <= R; ++y)
      for (int64_t x = -R; x <= R; ++x)
        if ((double)(x * x + y * y) <= lim) { kx_.push_back((double)x); ky_.push_back((double)y); }
    // the same offsets padded to a multiple of 4 with pixels far outside the window (weight 0)
    kxp_ = kx_;
    kyp_ = ky_;
    while (kxp_.size() % 4) { kxp_.push_back((double)(4 * R + 16)); kyp_.push_back(0.0); }
  }

  struct Pix {
    double wt, r, jac[8], wx[4], wy[4];
    int64_t pxi, pyi, qx0, qy0;
  };

  static inline int64_t ifloor(double x) {
    const int64_t i = (int64_t)x;
    return i - (int64_t)((double)i > x);
  }

  // residual, weight and Jacobian of window pixel k; false (and only wt = 0 set) where the weight
  // is zero, when ``skip``
  inline bool pixel(int k, const double* c, const double* base, const double* quad, double rad,
                    const double* a, double irad, Pix& o, bool skip) const {
    const int64_t w = im_.w, h = im_.h;
    const double lo = 2.0, sm = 1.0;
    const double* img = im_.img;
    const double px = base[0] + kx_[k], py = base[1] + ky_[k];
    const double dx = px - c[0], dy = py - c[1];
    const double u = dx * irad, v = dy * irad;
    const double d2 = u * u + v * v;
    if (skip && d2 >= 1.0) { o.wt = 0.0; return false; }
    double qx = c[0] - dx, qy = c[1] - dy;
    const double m0 = u * u, m1 = u * v, m2 = v * v;
    if (o_.quadratic) {
      qx = qx + (quad[0] * m0 + quad[1] * m1 + quad[2] * m2);
      qy = qy + (quad[3] * m0 + quad[4] * m1 + quad[5] * m2);
    }
    const double t1 = std::max(1.0 - d2, 0.0);
    double wt = t1 * t1;
    const bool inside = px >= sm && px <= w - 1 - sm && py >= sm && py <= h - 1 - sm &&
                        qx >= lo && qx < w - 1 - lo && qy >= lo && qy < h - 1 - lo;
    if (!inside) wt = 0.0;
    if (skip && wt == 0.0) { o.wt = 0.0; return false; }
    const int64_t pxi = (int64_t)std::min(std::max(px, 0.0), (double)(w - 1));
    const int64_t pyi = (int64_t)std::min(std::max(py, 0.0), (double)(h - 1));
    const double qxc = std::min(std::max(qx, lo), w - 1.000001 - lo);
    const double qyc = std::min(std::max(qy, lo), h - 1.000001 - lo);
    const int64_t x0 = std::min<int64_t>(std::max<int64_t>(ifloor(qxc), 1), w - 3);
    const int64_t y0 = std::min<int64_t>(std::max<int64_t>(ifloor(qyc), 1), h - 3);
    double dxw[4], dyw[4];
    double* wx = o.wx;
    double* wy = o.wy;
    bspline_w(qxc - x0, wx, dxw);
    bspline_w(qyc - y0, wy, dyw);
    double val = 0, gx = 0, gy = 0;
    for (int j = 0; j < 4; ++j) {
      const double* row = img + (y0 + j - 1) * w + (x0 - 1);
      const double rw = wx[0] * row[0] + wx[1] * row[1] + wx[2] * row[2] + wx[3] * row[3];
      const double dr = dxw[0] * row[0] + dxw[1] * row[1] + dxw[2] * row[2] + dxw[3] * row[3];
      val += wy[j] * rw;
      gx += wy[j] * dr;
      gy += dyw[j] * rw;
    }
    o.wt = wt;
    o.r = im_.at[pyi * w + pxi] - val;
    if (o_.quadratic) {
      const double a0 = a[0], a1 = a[1], a2 = a[2], a3 = a[3], a4 = a[4], a5 = a[5];
      const double dqx_dx = 2 * a0 * u + a1 * v, dqx_dy = a1 * u + 2 * a2 * v;
      const double dqy_dx = 2 * a3 * u + a4 * v, dqy_dy = a4 * u + 2 * a5 * v;
      o.jac[0] = -(gx * (2 - dqx_dx) - gy * dqy_dx);
      o.jac[1] = -(-gx * dqx_dy + gy * (2 - dqy_dy));
      o.jac[2] = -gx * m0;
      o.jac[3] = -gx * m1;
      o.jac[4] = -gx * m2;
      o.jac[5] = -gy * m0;
      o.jac[6] = -gy * m1;
      o.jac[7] = -gy * m2;
    } else {
      o.jac[0] = -2.0 * gx;
      o.jac[1] = -2.0 * gy;
    }
    o.pxi = pxi; o.pyi = pyi; o.qx0 = x0; o.qy0 = y0;
    return true;
  }

  void evaluate(const double* c, const double* base, const double* quad, double rad, Eval& e) const {
    const int K = (int)kx_.size(), np = o_.quadratic ? 8 : 2;
    e.K = K;
    e.wt.resize(K);
    e.r.resize(K);
    e.jac.resize((size_t)np * K);
    e.pxi.resize(K); e.pyi.resize(K); e.qx0.resize(K); e.qy0.resize(K);
    e.wx.resize(4 * (size_t)K); e.wy.resize(4 * (size_t)K);
    Pix o;
    double a[6];
    for (int i = 0; i < 6; ++i) a[i] = quad[i] / rad;
    for (int k = 0; k < K; ++k) {
      pixel(k, c, base, quad, rad, a, 1.0 / rad, o, false);
      e.wt[k] = o.wt;
      e.r[k] = o.r;
      for (int a = 0; a < np; ++a) e.jac[(size_t)a * K + k] = o.jac[a];
      e.pxi[k] = o.pxi; e.pyi[k] = o.pyi; e.qx0[k] = o.qx0; e.qy0[k] = o.qy0;
      for (int t = 0; t < 4; ++t) { e.wx[4 * k + t] = o.wx[t]; e.wy[4 * k + t] = o.wy[t]; }
    }
  }

#ifdef RAYCAL_SYMCORNER_AVX2
  // cubic B-spline weights and their derivatives at the fractions f, four lanes
  static inline __attribute__((target("avx2,fma"), always_inline)) void bspline4_avx2(
      __m256d f, __m256d* w, __m256d* dw) {
    const __m256d one = _mm256_set1_pd(1.0), two = _mm256_set1_pd(2.0), half = _mm256_set1_pd(0.5);
    const __m256d s6 = _mm256_set1_pd(1.0 / 6.0), c23 = _mm256_set1_pd(2.0 / 3.0);
    const __m256d c16 = _mm256_set1_pd(1.0 / 6.0), c15 = _mm256_set1_pd(1.5);
    const __m256d g = _mm256_sub_pd(one, f), f2 = _mm256_mul_pd(f, f), f3 = _mm256_mul_pd(f2, f);
    w[0] = _mm256_mul_pd(_mm256_mul_pd(_mm256_mul_pd(g, g), g), s6);
    w[1] = _mm256_add_pd(_mm256_sub_pd(_mm256_mul_pd(half, f3), f2), c23);
    w[2] = _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(_mm256_set1_pd(-0.5), f3), _mm256_mul_pd(half, f2)), _mm256_mul_pd(half, f)), c16);
    w[3] = _mm256_mul_pd(f3, s6);
    dw[0] = _mm256_mul_pd(_mm256_set1_pd(-0.5), _mm256_mul_pd(g, g));
    dw[1] = _mm256_sub_pd(_mm256_mul_pd(c15, f2), _mm256_mul_pd(two, f));
    dw[2] = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(_mm256_set1_pd(-1.5), f2), f), half);
    dw[3] = _mm256_mul_pd(half, f2);
  }

  // window pixels k .. k+3 (those below K) of the four-pixel evaluation into ev, in evaluate()'s
  // layout (pixel indices from the clipped coordinates, tap origins from the clipped floors)
  template <int NP>
  static inline __attribute__((target("avx2,fma"), always_inline)) void store_lanes(
      int k, int K, __m256d wt, __m256d r, const __m256d* jac, __m256d pxc, __m256d pyc,
      __m256d x0, __m256d y0, const __m256d* wx, const __m256d* wy, Eval& e) {
    if (k + 4 <= K) {   // a whole block: vector stores (the same values; pixel indices and tap
                        // origins are exact non-negative integers: converted through 2^52)
      const __m256d magic = _mm256_set1_pd(4503599627370496.0);
      const __m256i mbits = _mm256_castpd_si256(magic);
#define RAYCAL_TO_I64(v, dst) \
  _mm256_storeu_si256((__m256i*)(dst), _mm256_sub_epi64(_mm256_castpd_si256(_mm256_add_pd((v), magic)), mbits))
      _mm256_storeu_pd(e.wt.data() + k, wt);
      _mm256_storeu_pd(e.r.data() + k, r);
      RAYCAL_TO_I64(pxc, e.pxi.data() + k); RAYCAL_TO_I64(pyc, e.pyi.data() + k);
      RAYCAL_TO_I64(x0, e.qx0.data() + k); RAYCAL_TO_I64(y0, e.qy0.data() + k);
#undef RAYCAL_TO_I64
      for (int a = 0; a < NP; ++a) _mm256_storeu_pd(e.jac.data() + (size_t)a * K + k, jac[a]);
      for (int q = 0; q < 2; ++q) {      // the taps of each pixel together: a 4x4 transpose
        const __m256d* v = q == 0 ? wx : wy;
        double* dst = (q == 0 ? e.wx.data() : e.wy.data()) + 4 * (size_t)k;
        const __m256d t0 = _mm256_unpacklo_pd(v[0], v[1]), t1 = _mm256_unpackhi_pd(v[0], v[1]);
        const __m256d t2 = _mm256_unpacklo_pd(v[2], v[3]), t3 = _mm256_unpackhi_pd(v[2], v[3]);
        _mm256_storeu_pd(dst, _mm256_permute2f128_pd(t0, t2, 0x20));
        _mm256_storeu_pd(dst + 4, _mm256_permute2f128_pd(t1, t3, 0x20));
        _mm256_storeu_pd(dst + 8, _mm256_permute2f128_pd(t0, t2, 0x31));
        _mm256_storeu_pd(dst + 12, _mm256_permute2f128_pd(t1, t3, 0x31));
      }
      return;
    }
    alignas(32) double l[20 + 2 * NP];
    _mm256_store_pd(l, wt); _mm256_store_pd(l + 4, r);
    _mm256_store_pd(l + 8, pxc); _mm256_store_pd(l + 12, pyc);
    _mm256_store_pd(l + 16, x0); _mm256_store_pd(l + 20, y0);
    alignas(32) double jl[4 * NP], wl[32];
    for (int a = 0; a < NP; ++a) _mm256_store_pd(jl + 4 * a, jac[a]);
    for (int t = 0; t < 4; ++t) { _mm256_store_pd(wl + 4 * t, wx[t]); _mm256_store_pd(wl + 16 + 4 * t, wy[t]); }
    for (int p = 0; p < 4 && k + p < K; ++p) {
      const int kk = k + p;
      e.wt[kk] = l[p];
      e.r[kk] = l[4 + p];
      e.pxi[kk] = (int64_t)l[8 + p]; e.pyi[kk] = (int64_t)l[12 + p];
      e.qx0[kk] = (int64_t)l[16 + p]; e.qy0[kk] = (int64_t)l[20 + p];
      for (int a = 0; a < NP; ++a) e.jac[(size_t)a * K + kk] = jl[4 * a + p];
      for (int t = 0; t < 4; ++t) { e.wx[4 * kk + t] = wl[4 * t + p]; e.wy[4 * kk + t] = wl[16 + 4 * t + p]; }
    }
  }

  // accumulate<NP> four window pixels at a time (AVX2 + FMA; chosen at run time when the CPU has
  // them): the same sums, in another order (round-off); padding pixels lie outside (weight 0)
  // STORE: instead of the sums, the per-pixel quantities of every window pixel into ``ev`` (what
  // evaluate() writes; the final evaluation before the covariance)
  template <int NP, bool STORE = false>
  __attribute__((target("avx2,fma"))) void accumulate_avx2(const double* c, const double* base,
                                                            const double* quad, double rad, double* mm,
                                                            double* g, Eval* ev = nullptr) const {
    const int K = (int)kx_.size();
    const int KP = (int)kxp_.size();
    (void)K;
    const int64_t w = im_.w, h = im_.h;
    const __m256d bx = _mm256_set1_pd(base[0]), by = _mm256_set1_pd(base[1]);
    const __m256d cx = _mm256_set1_pd(c[0]), cy = _mm256_set1_pd(c[1]);
    const __m256d ir = _mm256_set1_pd(1.0 / rad), one = _mm256_set1_pd(1.0), zero = _mm256_setzero_pd();
    const __m256d q0 = _mm256_set1_pd(quad[0]), q1 = _mm256_set1_pd(quad[1]), q2 = _mm256_set1_pd(quad[2]);
    const __m256d q3 = _mm256_set1_pd(quad[3]), q4 = _mm256_set1_pd(quad[4]), q5 = _mm256_set1_pd(quad[5]);
    const __m256d a0 = _mm256_set1_pd(quad[0] / rad), a1 = _mm256_set1_pd(quad[1] / rad), a2 = _mm256_set1_pd(quad[2] / rad);
    const __m256d a3 = _mm256_set1_pd(quad[3] / rad), a4 = _mm256_set1_pd(quad[4] / rad), a5 = _mm256_set1_pd(quad[5] / rad);
    const __m256d two = _mm256_set1_pd(2.0);
    const __m256d smlo = one, pxhi = _mm256_set1_pd((double)(w - 1 - 1)), pyhi = _mm256_set1_pd((double)(h - 1 - 1));
    const __m256d lo = _mm256_set1_pd(2.0), qxhi = _mm256_set1_pd((double)(w - 1) - 2.0), qyhi = _mm256_set1_pd((double)(h - 1) - 2.0);
    const __m256d qxcl = _mm256_set1_pd(w - 1.000001 - 2.0), qycl = _mm256_set1_pd(h - 1.000001 - 2.0);
    const __m256d wm1 = _mm256_set1_pd((double)(w - 1)), hm1 = _mm256_set1_pd((double)(h - 1));
    const __m256d x0lo = one, x0hi = _mm256_set1_pd((double)(w - 3)), y0hi = _mm256_set1_pd((double)(h - 3));
    const __m128i wv = _mm_set1_epi32((int)w);
    const __m256d ones = _mm256_castsi256_pd(_mm256_set1_epi64x(-1));
    constexpr int NA = NP * (NP + 1) / 2;
    __m256d acc[NA], gg[NP];
    for (int t = 0; t < NA; ++t) acc[t] = zero;
    for (int a = 0; a < NP; ++a) gg[a] = zero;
    for (int k = 0; k < KP; k += 4) {
      const __m256d px = _mm256_add_pd(bx, _mm256_loadu_pd(kxp_.data() + k));
      const __m256d py = _mm256_add_pd(by, _mm256_loadu_pd(kyp_.data() + k));
      const __m256d dx = _mm256_sub_pd(px, cx), dy = _mm256_sub_pd(py, cy);
      const __m256d u = _mm256_mul_pd(dx, ir), v = _mm256_mul_pd(dy, ir);
      const __m256d m0 = _mm256_mul_pd(u, u), m1 = _mm256_mul_pd(u, v), m2 = _mm256_mul_pd(v, v);
      const __m256d d2 = _mm256_add_pd(m0, m2);
      __m256d qx = _mm256_sub_pd(cx, dx), qy = _mm256_sub_pd(cy, dy);
      if (NP == 8) {
        qx = _mm256_add_pd(qx, _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(q0, m0), _mm256_mul_pd(q1, m1)), _mm256_mul_pd(q2, m2)));
        qy = _mm256_add_pd(qy, _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(q3, m0), _mm256_mul_pd(q4, m1)), _mm256_mul_pd(q5, m2)));
      }
      const __m256d t1 = _mm256_max_pd(_mm256_sub_pd(one, d2), zero);
      __m256d inside = _mm256_and_pd(_mm256_cmp_pd(px, smlo, _CMP_GE_OQ), _mm256_cmp_pd(px, pxhi, _CMP_LE_OQ));
      inside = _mm256_and_pd(inside, _mm256_and_pd(_mm256_cmp_pd(py, smlo, _CMP_GE_OQ), _mm256_cmp_pd(py, pyhi, _CMP_LE_OQ)));
      inside = _mm256_and_pd(inside, _mm256_and_pd(_mm256_cmp_pd(qx, lo, _CMP_GE_OQ), _mm256_cmp_pd(qx, qxhi, _CMP_LT_OQ)));
      inside = _mm256_and_pd(inside, _mm256_and_pd(_mm256_cmp_pd(qy, lo, _CMP_GE_OQ), _mm256_cmp_pd(qy, qyhi, _CMP_LT_OQ)));
      const __m256d wt = _mm256_and_pd(_mm256_mul_pd(t1, t1), inside);
      if (!STORE && _mm256_movemask_pd(_mm256_cmp_pd(wt, zero, _CMP_NEQ_OQ)) == 0) continue;
      const __m256d pxc = _mm256_min_pd(_mm256_max_pd(px, zero), wm1);
      const __m256d pyc = _mm256_min_pd(_mm256_max_pd(py, zero), hm1);
      const __m256d qxc = _mm256_min_pd(_mm256_max_pd(qx, lo), qxcl);
      const __m256d qyc = _mm256_min_pd(_mm256_max_pd(qy, lo), qycl);
      const __m256d x0 = _mm256_min_pd(_mm256_max_pd(_mm256_floor_pd(qxc), x0lo), x0hi);
      const __m256d y0 = _mm256_min_pd(_mm256_max_pd(_mm256_floor_pd(qyc), x0lo), y0hi);
      const __m256d fx = _mm256_sub_pd(qxc, x0), fy = _mm256_sub_pd(qyc, y0);
      __m256d wx[4], dwx[4], wy[4], dwy[4];
      bspline4_avx2(fx, wx, dwx);
      bspline4_avx2(fy, wy, dwy);
      const __m128i xi = _mm256_cvttpd_epi32(x0), yi = _mm256_cvttpd_epi32(y0);
      const __m128i idx0 = _mm_add_epi32(_mm_mullo_epi32(_mm_sub_epi32(yi, _mm_set1_epi32(1)), wv),
                                         _mm_sub_epi32(xi, _mm_set1_epi32(1)));
      __m256d val = zero, gxv = zero, gyv = zero;
      alignas(16) int32_t ix[4];
      _mm_store_si128((__m128i*)ix, idx0);
      for (int j = 0; j < 4; ++j) {
        // the tap row j of the four points: row loads and a transpose (the gathers' values)
        __m256d tr[4];
        taprows::load4x4(im_.img + j * w, ix, tr);
        const __m256d t0 = tr[0], t1_ = tr[1], t2 = tr[2], t3 = tr[3];
        const __m256d rw = _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(wx[0], t0), _mm256_mul_pd(wx[1], t1_)), _mm256_mul_pd(wx[2], t2)), _mm256_mul_pd(wx[3], t3));
        const __m256d dr = _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(dwx[0], t0), _mm256_mul_pd(dwx[1], t1_)), _mm256_mul_pd(dwx[2], t2)), _mm256_mul_pd(dwx[3], t3));
        val = _mm256_add_pd(val, _mm256_mul_pd(wy[j], rw));
        gxv = _mm256_add_pd(gxv, _mm256_mul_pd(wy[j], dr));
        gyv = _mm256_add_pd(gyv, _mm256_mul_pd(dwy[j], rw));
      }
      const __m128i pi = _mm_add_epi32(_mm_mullo_epi32(_mm256_cvttpd_epi32(pyc), wv), _mm256_cvttpd_epi32(pxc));
      const __m256d r = _mm256_sub_pd(_mm256_mask_i32gather_pd(zero, im_.at, pi, ones, 8), val);
      __m256d jac[NP];
      if (NP == 8) {
        const __m256d dqx_dx = _mm256_add_pd(_mm256_mul_pd(_mm256_mul_pd(two, a0), u), _mm256_mul_pd(a1, v));
        const __m256d dqx_dy = _mm256_add_pd(_mm256_mul_pd(a1, u), _mm256_mul_pd(_mm256_mul_pd(two, a2), v));
        const __m256d dqy_dx = _mm256_add_pd(_mm256_mul_pd(_mm256_mul_pd(two, a3), u), _mm256_mul_pd(a4, v));
        const __m256d dqy_dy = _mm256_add_pd(_mm256_mul_pd(a4, u), _mm256_mul_pd(_mm256_mul_pd(two, a5), v));
        const __m256d ngx = _mm256_sub_pd(zero, gxv), ngy = _mm256_sub_pd(zero, gyv);
        jac[0] = _mm256_sub_pd(_mm256_mul_pd(gyv, dqy_dx), _mm256_mul_pd(gxv, _mm256_sub_pd(two, dqx_dx)));
        jac[1] = _mm256_sub_pd(_mm256_mul_pd(gxv, dqx_dy), _mm256_mul_pd(gyv, _mm256_sub_pd(two, dqy_dy)));
        jac[2] = _mm256_mul_pd(ngx, m0);
        jac[3] = _mm256_mul_pd(ngx, m1);
        jac[4] = _mm256_mul_pd(ngx, m2);
        jac[5] = _mm256_mul_pd(ngy, m0);
        jac[6] = _mm256_mul_pd(ngy, m1);
        jac[7] = _mm256_mul_pd(ngy, m2);
      } else {
        jac[0] = _mm256_mul_pd(_mm256_set1_pd(-2.0), gxv);
        jac[1] = _mm256_mul_pd(_mm256_set1_pd(-2.0), gyv);
      }
      if (STORE) {
        store_lanes<NP>(k, K, wt, r, jac, pxc, pyc, x0, y0, wx, wy, *ev);
        if (!mm) continue;          // with mm: the sums too (zero-weight lanes add exact zeros)
      }
      int t = 0;
      for (int a = 0; a < NP; ++a) {
        const __m256d wj = _mm256_mul_pd(jac[a], wt);
        gg[a] = _mm256_fmadd_pd(wj, r, gg[a]);
        for (int b = a; b < NP; ++b) { acc[t] = _mm256_fmadd_pd(wj, jac[b], acc[t]); ++t; }
      }
    }
    if (STORE && !mm) return;
    alignas(32) double l[4];
    int t = 0;
    for (int a = 0; a < NP; ++a) {
      _mm256_store_pd(l, gg[a]);
      g[a] = (l[0] + l[1]) + (l[2] + l[3]);
      for (int b = a; b < NP; ++b) {
        _mm256_store_pd(l, acc[t++]);
        mm[a * NP + b] = mm[b * NP + a] = (l[0] + l[1]) + (l[2] + l[3]);
      }
    }
  }
#endif

  // normal matrix (upper triangle accumulated, then mirrored) and gradient in one pass
  template <int NP>
  void accumulate(const double* c, const double* base, const double* quad, double rad, double* mm,
                  double* g) const {
    const int K = (int)kx_.size();
    double acc[NP * (NP + 1) / 2] = {0}, gg[NP] = {0};
    Pix o;
    double a[6];
    for (int i = 0; i < 6; ++i) a[i] = quad[i] / rad;
    const double irad = 1.0 / rad;
    for (int k = 0; k < K; ++k) {
      if (!pixel(k, c, base, quad, rad, a, irad, o, true)) continue;
      double wj[NP];
      for (int a = 0; a < NP; ++a) wj[a] = o.jac[a] * o.wt;
      int t = 0;
      for (int a = 0; a < NP; ++a) {
        gg[a] += wj[a] * o.r;
        for (int b = a; b < NP; ++b) acc[t++] += wj[a] * o.jac[b];
      }
    }
    int t = 0;
    for (int a = 0; a < NP; ++a) {
      g[a] = gg[a];
      for (int b = a; b < NP; ++b) mm[a * NP + b] = mm[b * NP + a] = acc[t++];
    }
  }

  // normal matrix and gradient of one evaluation
  template <int NP>
  static void normal_t(const Eval& e, double* mm, double* g) {
    const int K = e.K;
    double acc[NP * (NP + 1) / 2] = {0}, gg[NP] = {0};
    for (int k = 0; k < K; ++k) {
      const double wt = e.wt[k];
      if (wt == 0.0) continue;
      double j[NP];
      for (int a = 0; a < NP; ++a) j[a] = e.jac[(size_t)a * K + k];
      int t = 0;
      for (int a = 0; a < NP; ++a) {
        const double wj = j[a] * wt;
        gg[a] += wj * e.r[k];
        for (int b = a; b < NP; ++b) acc[t++] += wj * j[b];
      }
    }
    int t = 0;
    for (int a = 0; a < NP; ++a) {
      g[a] = gg[a];
      for (int b = a; b < NP; ++b) mm[a * NP + b] = mm[b * NP + a] = acc[t++];
    }
  }
  static void normal(const Eval& e, int np, double* mm, double* g) {
    if (np == 8) normal_t<8>(e, mm, g);
    else normal_t<2>(e, mm, g);
  }

  // evaluate(), four pixels at a time where AVX2 is available (the same quantities; FMA
  // contraction may round them differently in the last bit); there, with mm and g, also the
  // normal matrix and gradient of the same pass (true when they were written)
  bool evaluate_any(const double* c, const double* base, const double* quad, double rad, Eval& e,
                    double* mm = nullptr, double* g = nullptr) {
#ifdef RAYCAL_SYMCORNER_AVX2
    if (avx2_) {
      const int K = (int)kx_.size(), np = o_.quadratic ? 8 : 2;
      e.K = K;
      e.wt.resize(K); e.r.resize(K); e.jac.resize((size_t)np * K);
      e.pxi.resize(K); e.pyi.resize(K); e.qx0.resize(K); e.qy0.resize(K);
      e.wx.resize(4 * (size_t)K); e.wy.resize(4 * (size_t)K);
      if (o_.quadratic) accumulate_avx2<8, true>(c, base, quad, rad, mm, g, &e);
      else accumulate_avx2<2, true>(c, base, quad, rad, mm, g, &e);
      return mm != nullptr;
    }
#endif
    evaluate(c, base, quad, rad, e);
    return false;
  }

  // the normal matrix and gradient at (c, quad) for the model in use, AVX2 where available
  void accumulate_any(const double* c, const double* base, const double* quad, double rad,
                      double* mm, double* g) {
#ifdef RAYCAL_SYMCORNER_AVX2
    if (avx2_) {
      if (o_.quadratic) accumulate_avx2<8>(c, base, quad, rad, mm, g);
      else accumulate_avx2<2>(c, base, quad, rad, mm, g);
      return;
    }
#endif
    if (o_.quadratic) accumulate<8>(c, base, quad, rad, mm, g);
    else accumulate<2>(c, base, quad, rad, mm, g);
  }

  // refine one corner; influence (2 * side * side) written when requested
  void run(const double* c0, double radius, double max_shift, Result& res, double* influence) {
    const int np = o_.quadratic ? 8 : 2;
    const double rad = std::max(radius, 1.5);
    window(rad);
    double c[2] = {c0[0], c0[1]};
    double base[2] = {std::nearbyint(c[0]), std::nearbyint(c[1])};
    double quad[6] = {0, 0, 0, 0, 0, 0};
    bool converged = false;
    double last = std::numeric_limits<double>::infinity();
    double mm[64], g[8], sc[8], mn[64], minv[64], eye[64];
    for (int i = 0; i < np * np; ++i) eye[i] = (i % (np + 1) == 0) ? 1.0 : 0.0;
    int it = 0;
    for (; it < o_.max_iter && !converged; ++it) {
      accumulate_any(c, base, quad, rad, mm, g);
      for (int i = 0; i < np; ++i) sc[i] = std::sqrt(std::max(mm[i * np + i], 1e-300));
      for (int i = 0; i < np; ++i)
        for (int j = 0; j < np; ++j) mn[i * np + j] = mm[i * np + j] / sc[i] / sc[j] + (i == j ? 1e-3 : 0.0);
      // with the damping and unit diagonal cond(mn) <= np / 1e-3: the conditioning test of the
      // Python reference reduces to finiteness here
      bool good = true;
      for (int i = 0; i < np * np; ++i) good = good && std::isfinite(mn[i]);
      if (!invert(good ? mn : eye, minv, np)) { good = false; invert(eye, minv, np); }
      double step[8];
      for (int i = 0; i < np; ++i) {
        double s = 0;
        for (int j = 0; j < np; ++j) s += minv[i * np + j] * (g[j] / sc[j]);
        step[i] = good ? -s / sc[i] : 0.0;
      }
      step[0] = std::min(std::max(step[0], -1.0), 1.0);
      step[1] = std::min(std::max(step[1], -1.0), 1.0);
      c[0] += step[0];
      c[1] += step[1];
      if (o_.quadratic)
        for (int i = 0; i < 6; ++i) quad[i] += std::min(std::max(step[2 + i], -0.5), 0.5);
      const double tr = minv[0] / sc[0] / sc[0] + minv[np + 1] / sc[1] / sc[1];
      const double sd = o_.sigma_n * std::sqrt(std::max(tr, 0.0));
      const double lim = std::max(o_.tol, 0.02 * sd);
      const double stepn = std::sqrt(step[0] * step[0] + step[1] * step[1]);
      converged = good && stepn < lim;
      last = good ? stepn : std::numeric_limits<double>::infinity();
      if (std::max(std::fabs(c[0] - base[0]), std::fabs(c[1] - base[1])) > 0.5) {
        base[0] = std::nearbyint(c[0]);
        base[1] = std::nearbyint(c[1]);
      }
    }
    // the verdict's parts that do not need the final normal matrix
    const bool settled = (converged || last < o_.settle) &&
                         std::max(std::fabs(c[0] - c0[0]), std::fabs(c[1] - c0[1])) <= max_shift &&
                         c[0] >= 0 && c[0] <= im_.w - 1 && c[1] >= 0 && c[1] <= im_.h - 1;
    bool cond = false;
    if (o_.want_cov || settled) {
      if (o_.want_cov) {          // the per-pixel quantities are kept for the covariance
        // the normal matrix from the same pass where it is vectorised (the iteration's sums, in
        // its order), else from the stored quantities
        if (!evaluate_any(c, base, quad, rad, ev_, mm, g)) normal(ev_, np, mm, g);
      } else {                    // only the normal matrix: the same sums, four pixels at a time
        accumulate_any(c, base, quad, rad, mm, g);
      }
      for (int i = 0; i < np; ++i) sc[i] = std::sqrt(std::max(mm[i * np + i], 1e-300));
      for (int i = 0; i < np; ++i)
        for (int j = 0; j < np; ++j) mn[i * np + j] = mm[i * np + j] / sc[i] / sc[j];
      // the Jacobi test only where the cheap bound (tenfold margin) does not already pass
      cond = condbound::surely_below(mn, np, 1e9) || sym_cond_ok(mn, np);
    }   // else (no covariance wanted, the corner fails anyway): no final pass
    const bool ok = settled && cond;
    res.c[0] = c[0];
    res.c[1] = c[1];
    res.ok = ok;
    res.iters = it;
    const double nan = std::numeric_limits<double>::quiet_NaN();
    res.sres = res.dof = nan;
    for (int i = 0; i < 4; ++i) res.noise[i] = res.q[i] = nan;
    for (double& v : res.cov) v = nan;
    if (!o_.want_cov) return;
    covariance(c, base, rad, np, ok, mn, sc, res, influence);
  }

 private:
#ifdef RAYCAL_SYMCORNER_AVX2
  __attribute__((target("avx2,fma"))) void covariance_avx2(const double* c, const double* base, double rad,
                                                            int np, bool ok, const double* mn,
                                                            const double* sc, Result& res, double* influence) {
    if (np == 8) covariance_body<8>(c, base, rad, ok, mn, sc, res, influence);
    else covariance_body<2>(c, base, rad, ok, mn, sc, res, influence);
  }
#endif
  void covariance(const double* c, const double* base, double rad, int np, bool ok, const double* mn,
                  const double* sc, Result& res, double* influence) {
#ifdef RAYCAL_SYMCORNER_AVX2
    if (avx2_) { covariance_avx2(c, base, rad, np, ok, mn, sc, res, influence); return; }
#endif
    if (np == 8) covariance_body<8>(c, base, rad, ok, mn, sc, res, influence);
    else covariance_body<2>(c, base, rad, ok, mn, sc, res, influence);
  }

#ifdef RAYCAL_SYMCORNER_AVX2
  // sum of b b^T over rows [ylo, yhi] of the box of an 8-channel patch (pixel-major), four lanes
  // at a time, added to the 12 accumulators kept in ``state`` (48 doubles, zero at the start):
  // the upper blocks [0:4, 0:8] then [4:8, 4:8]; outer8_finish mirrors them into the 8x8 sum
  static __attribute__((target("avx2,fma"))) void outer8_rows_avx2(const double* A, int64_t side, int64_t ylo,
                                                                  int64_t yhi, int64_t xlo, int64_t xhi,
                                                                  double* state) {
    __m256d lo0 = _mm256_loadu_pd(state), lo1 = _mm256_loadu_pd(state + 4);
    __m256d lo2 = _mm256_loadu_pd(state + 8), lo3 = _mm256_loadu_pd(state + 12);
    __m256d hi0 = _mm256_loadu_pd(state + 16), hi1 = _mm256_loadu_pd(state + 20);
    __m256d hi2 = _mm256_loadu_pd(state + 24), hi3 = _mm256_loadu_pd(state + 28);
    __m256d hh0 = _mm256_loadu_pd(state + 32), hh1 = _mm256_loadu_pd(state + 36);
    __m256d hh2 = _mm256_loadu_pd(state + 40), hh3 = _mm256_loadu_pd(state + 44);
    for (int64_t y = ylo; y <= yhi; ++y)
      for (int64_t x = xlo; x <= xhi; ++x) {
        const double* b = A + (y * side + x) * 8;
        const __m256d bl = _mm256_loadu_pd(b), bh = _mm256_loadu_pd(b + 4);
        __m256d t = _mm256_broadcast_sd(b + 0);
        lo0 = _mm256_fmadd_pd(t, bl, lo0); hi0 = _mm256_fmadd_pd(t, bh, hi0);
        t = _mm256_broadcast_sd(b + 1);
        lo1 = _mm256_fmadd_pd(t, bl, lo1); hi1 = _mm256_fmadd_pd(t, bh, hi1);
        t = _mm256_broadcast_sd(b + 2);
        lo2 = _mm256_fmadd_pd(t, bl, lo2); hi2 = _mm256_fmadd_pd(t, bh, hi2);
        t = _mm256_broadcast_sd(b + 3);
        lo3 = _mm256_fmadd_pd(t, bl, lo3); hi3 = _mm256_fmadd_pd(t, bh, hi3);
        hh0 = _mm256_fmadd_pd(_mm256_broadcast_sd(b + 4), bh, hh0);
        hh1 = _mm256_fmadd_pd(_mm256_broadcast_sd(b + 5), bh, hh1);
        hh2 = _mm256_fmadd_pd(_mm256_broadcast_sd(b + 6), bh, hh2);
        hh3 = _mm256_fmadd_pd(_mm256_broadcast_sd(b + 7), bh, hh3);
      }
    _mm256_storeu_pd(state, lo0); _mm256_storeu_pd(state + 4, lo1);
    _mm256_storeu_pd(state + 8, lo2); _mm256_storeu_pd(state + 12, lo3);
    _mm256_storeu_pd(state + 16, hi0); _mm256_storeu_pd(state + 20, hi1);
    _mm256_storeu_pd(state + 24, hi2); _mm256_storeu_pd(state + 28, hi3);
    _mm256_storeu_pd(state + 32, hh0); _mm256_storeu_pd(state + 36, hh1);
    _mm256_storeu_pd(state + 40, hh2); _mm256_storeu_pd(state + 44, hh3);
  }

  // the influence values u_a = sum_d minv[a, d] b_d (a = 0, 1) of row y, columns [xlo, xhi], of an
  // 8-channel patch (pixel-major) into u0, u1 (side x side): four pixels at a time, their
  // channels transposed into lanes; each pixel's sum in channel order from 0, as the scalar
  // loop forms it (the same values)
  static __attribute__((target("avx2,fma"))) void influence_row_avx2(const double* A, int64_t side, int64_t y,
                                                                    int64_t xlo, int64_t xhi,
                                                                    const double* minv, double* u0,
                                                                    double* u1) {
    int64_t x = xlo;
    for (; x + 4 <= xhi + 1; x += 4) {
      const double* b = A + (y * side + x) * 8;
      __m256d c[8];
      for (int h = 0; h < 2; ++h) {       // channels 4h .. 4h + 3 of the four pixels
        const __m256d p0 = _mm256_loadu_pd(b + 4 * h), p1 = _mm256_loadu_pd(b + 8 + 4 * h);
        const __m256d p2 = _mm256_loadu_pd(b + 16 + 4 * h), p3 = _mm256_loadu_pd(b + 24 + 4 * h);
        const __m256d t0 = _mm256_unpacklo_pd(p0, p1), t1 = _mm256_unpackhi_pd(p0, p1);
        const __m256d t2 = _mm256_unpacklo_pd(p2, p3), t3 = _mm256_unpackhi_pd(p2, p3);
        c[4 * h + 0] = _mm256_permute2f128_pd(t0, t2, 0x20);
        c[4 * h + 1] = _mm256_permute2f128_pd(t1, t3, 0x20);
        c[4 * h + 2] = _mm256_permute2f128_pd(t0, t2, 0x31);
        c[4 * h + 3] = _mm256_permute2f128_pd(t1, t3, 0x31);
      }
      __m256d s0 = _mm256_setzero_pd(), s1 = _mm256_setzero_pd();
      for (int d = 0; d < 8; ++d) {
        s0 = _mm256_fmadd_pd(_mm256_set1_pd(minv[d]), c[d], s0);
        s1 = _mm256_fmadd_pd(_mm256_set1_pd(minv[8 + d]), c[d], s1);
      }
      _mm256_storeu_pd(u0 + y * side + x, s0);
      _mm256_storeu_pd(u1 + y * side + x, s1);
    }
    for (; x <= xhi; ++x) {
      const double* b = A + (y * side + x) * 8;
      double s0 = 0, s1 = 0;
      for (int d = 0; d < 8; ++d) {
        s0 = std::fma(minv[d], b[d], s0);
        s1 = std::fma(minv[8 + d], b[d], s1);
      }
      u0[y * side + x] = s0;
      u1[y * side + x] = s1;
    }
  }

  // the 8x8 sum from outer8_rows_avx2's accumulators
  static void outer8_finish(const double* state, double* out) {
    for (int a = 0; a < 4; ++a)
      for (int d = 0; d < 4; ++d) {
        out[a * 8 + d] = state[4 * a + d];
        out[a * 8 + 4 + d] = state[16 + 4 * a + d];
        out[(4 + d) * 8 + a] = state[16 + 4 * a + d];
        out[(4 + a) * 8 + 4 + d] = state[32 + 4 * a + d];
      }
  }
#endif

  // the patch work of run(): compiled once per instruction set (inlined into both callers)
  template <int np>
  inline __attribute__((always_inline)) void covariance_body(const double* c, const double* base,
                                                             double rad, bool ok,
                                                             const double* mn, const double* sc,
                                                             Result& res, double* influence) {
    const Eval& e = ev_;
    const int K = e.K;
    const std::vector<double>& kern = o_.kern;
    const int kr = ((int)kern.size() - 1) / 2;
    const int64_t off = o_.rmax + 4 + 1 + kr, side = 2 * off + 1, npatch = side * side;
    const int64_t bx = (int64_t)base[0], by = (int64_t)base[1];
    static const double selfw[3] = {1.0 / 6.0, 2.0 / 3.0, 1.0 / 6.0};
    static const int offs[4] = {-1, 0, 1, 2};
    // A_ holds zeros outside the box written by the previous corner: clear that box only (T_ is
    // written on this corner's box below; only the kr rows the column pass reads around it are
    // cleared there)
    if (A_.size() != (size_t)npatch * np) {
      A_.assign((size_t)npatch * np, 0.0);
      T_.assign((size_t)npatch * np, 0.0);
    } else if (box_[1] >= 0) {
      for (int64_t y = box_[0]; y <= box_[1]; ++y)
        std::fill(A_.begin() + (y * side + box_[2]) * np, A_.begin() + (y * side + box_[3] + 1) * np, 0.0);
    }
    int64_t bylo = side, byhi = -1, bxlo = side, bxhi = -1;
    for (int k = 0; k < K; ++k) {
      const double wt = e.wt[k];
      if (wt == 0.0) continue;
      double jk[8];
      for (int a = 0; a < np; ++a) jk[a] = e.jac[(size_t)a * K + k];
      {   // the taps' box: the stencil's 3x3 and the partner's 4x4 (clipped to the patch as idx is)
        const int64_t py = e.pyi[k] - by + off, pxx = e.pxi[k] - bx + off;
        const int64_t qy = e.qy0[k] - by + off, qx = e.qx0[k] - bx + off;
        const int64_t lo_y = std::min(py - 1, qy - 1), hi_y = std::max(py + 1, qy + 2);
        const int64_t lo_x = std::min(pxx - 1, qx - 1), hi_x = std::max(pxx + 1, qx + 2);
        bylo = std::min(bylo, lo_y); byhi = std::max(byhi, hi_y);
        bxlo = std::min(bxlo, lo_x); bxhi = std::max(bxhi, hi_x);
      }
      const int64_t p0 = (e.pyi[k] - by + off) * side + (e.pxi[k] - bx + off);
      for (int j = 0; j < 3; ++j)
        for (int i = 0; i < 3; ++i) {
          int64_t idx = std::min(std::max<int64_t>(p0 + (j - 1) * side + (i - 1), 0), npatch - 1);
          const double cf = (selfw[j] * selfw[i]) * wt;
          double* dst = A_.data() + idx * np;
          if constexpr (np == 8) {
            *(v4d*)dst += cf * *(const v4d*)jk;
            *(v4d*)(dst + 4) += cf * *(const v4d*)(jk + 4);
          } else {
            for (int a = 0; a < np; ++a) dst[a] += cf * jk[a];
          }
        }
      const int64_t t0 = (e.qy0[k] - by + off) * side + (e.qx0[k] - bx + off);
      for (int j = 0; j < 4; ++j) {
        const double aj = e.wy[4 * k + j] * (-wt);
        for (int i = 0; i < 4; ++i) {
          int64_t idx = std::min(std::max<int64_t>(t0 + offs[j] * side + offs[i], 0), npatch - 1);
          const double cf = aj * e.wx[4 * k + i];
          double* dst = A_.data() + idx * np;
          if constexpr (np == 8) {
            *(v4d*)dst += cf * *(const v4d*)jk;
            *(v4d*)(dst + 4) += cf * *(const v4d*)(jk + 4);
          } else {
            for (int a = 0; a < np; ++a) dst[a] += cf * jk[a];
          }
        }
      }
    }
    sc_box_[0] = bylo; sc_box_[1] = byhi; sc_box_[2] = bxlo; sc_box_[3] = bxhi;
    // the pre-smoothing's adjoint (symmetric kernel, zero outside the patch): rows, then columns,
    // on the box that holds the nonzero coefficients grown by the kernel's reach
    // the box of the scattered taps (sc_box_, from the scatter above); coefficients outside it are
    // zero, and zeros inside it change no sum below
    int64_t ylo = sc_box_[0], yhi = sc_box_[1], xlo = sc_box_[2], xhi = sc_box_[3];
    if (yhi >= 0 && (ylo < 0 || xlo < 0 || yhi >= side || xhi >= side)) {
      // a tap outside the patch (a far partner point): its clipped flat index may wrap to another
      // row, so the box is that of the nonzero coefficients
      ylo = side; yhi = -1; xlo = side; xhi = -1;
      for (int64_t y = 0; y < side; ++y)
        for (int64_t x = 0; x < side; ++x) {
          const double* src = A_.data() + (y * side + x) * np;
          bool nz = false;
          for (int a = 0; a < np; ++a) nz = nz || src[a] != 0.0;
          if (nz) { ylo = std::min(ylo, y); yhi = std::max(yhi, y); xlo = std::min(xlo, x); xhi = std::max(xhi, x); }
        }
    }
    if (yhi < 0) { ylo = yhi = xlo = xhi = off; }
    ylo = std::max<int64_t>(ylo - kr, 0); yhi = std::min<int64_t>(yhi + kr, side - 1);
    xlo = std::max<int64_t>(xlo - kr, 0); xhi = std::min<int64_t>(xhi + kr, side - 1);
    box_[0] = ylo; box_[1] = yhi; box_[2] = xlo; box_[3] = xhi;
    double eye[64], mi[64], minv[64];
    for (int i = 0; i < np * np; ++i) eye[i] = (i % (np + 1) == 0) ? 1.0 : 0.0;
    if (!invert(ok ? mn : eye, mi, np)) invert(eye, mi, np);
    for (int i = 0; i < np; ++i)
      for (int j = 0; j < np; ++j) minv[i * np + j] = mi[i * np + j] / sc[i] / sc[j];
    double* u = influence;
    if (!u && o_.acov) {        // the maps in a work buffer (only its box is read)
      if (U_.size() != (size_t)(2 * npatch)) U_.assign((size_t)(2 * npatch), 0.0);
      u = U_.data();
    }
    double bbt[64] = {0};
    // with AVX2 and 8 parameters the two smoothing passes, the influence rows and the outer
    // product run row by row (the row pass kr rows ahead of the column pass), so that the rows
    // they share stay in the L1 cache; every value is the same expression as in the separate passes
    bool fused = false;
#ifdef RAYCAL_SYMCORNER_AVX2
    fused = np == 8 && avx2_ && kr > 0;
#endif
    alignas(32) double ostate[48] = {0};
    if (kr > 0) {
      // the rows outside the box that the column pass reads: zeros (as everywhere outside it)
      for (int64_t y = std::max<int64_t>(ylo - kr, 0); y <= std::min<int64_t>(yhi + kr, side - 1); ++y)
        if (y < ylo || y > yhi)
          std::fill(T_.begin() + (y * side + xlo) * np, T_.begin() + (y * side + xhi + 1) * np, 0.0);
      for (int64_t yy = ylo; yy <= yhi + (fused ? kr : 0); ++yy) {
       if (yy <= yhi) {
        const int64_t y = yy;
        for (int64_t x = xlo; x <= xhi; ++x) {
          double* dst = T_.data() + (y * side + x) * np;
          const int tlo = (int)std::max<int64_t>(-kr, -x), thi = (int)std::min<int64_t>(kr, side - 1 - x);
          const double* src = A_.data() + (y * side + x) * np;
          if constexpr (np == 8) {    // in registers (T_ and A_ do not alias), same order of sums
            v4d s0 = {0, 0, 0, 0}, s1 = {0, 0, 0, 0};
            if (kr == 3 && tlo == -3 && thi == 3) {   // the default 7 taps, unrolled (same sums)
              const double* kk = kern.data();
#define RAYCAL_TAP(t)                                              \
  s0 += kk[t + 3] * *(const v4d*)(src + (t) * np);                 \
  s1 += kk[t + 3] * *(const v4d*)(src + (t) * np + 4);
              RAYCAL_TAP(-3) RAYCAL_TAP(-2) RAYCAL_TAP(-1) RAYCAL_TAP(0) RAYCAL_TAP(1) RAYCAL_TAP(2) RAYCAL_TAP(3)
#undef RAYCAL_TAP
            } else {
              for (int t = tlo; t <= thi; ++t) {
                const double kt = kern[t + kr];
                const double* st = src + t * np;
                s0 += kt * *(const v4d*)st;
                s1 += kt * *(const v4d*)(st + 4);
              }
            }
            *(v4d*)dst = s0;
            *(v4d*)(dst + 4) = s1;
          } else {
            double s[np] = {0};
            for (int t = tlo; t <= thi; ++t) {
              const double kt = kern[t + kr];
              const double* st = src + t * np;
              for (int a = 0; a < np; ++a) s[a] += kt * st[a];
            }
            for (int a = 0; a < np; ++a) dst[a] = s[a];
          }
        }
       }
       if (!fused && yy < yhi) continue;
       // the column pass: all rows (separate passes), or the row kr behind (fused)
       for (int64_t y = fused ? yy - kr : ylo; y <= (fused ? yy - kr : yhi); ++y) {
        if (y < ylo) continue;
        double* dst = A_.data() + (y * side + xlo) * np;
        const int tlo = (int)std::max<int64_t>(-kr, -y), thi = (int)std::min<int64_t>(kr, side - 1 - y);
        for (int64_t x = 0; x <= xhi - xlo; ++x) {
          if constexpr (np == 8) {
            v4d s0 = {0, 0, 0, 0}, s1 = {0, 0, 0, 0};
            if (kr == 3 && tlo == -3 && thi == 3) {   // the default 7 taps, unrolled (same sums)
              const double* kk = kern.data();
              const double* c0 = T_.data() + (y * side + xlo + x) * np;
              const int64_t rs = side * np;
#define RAYCAL_TAP(t)                                              \
  s0 += kk[t + 3] * *(const v4d*)(c0 + (t) * rs);                  \
  s1 += kk[t + 3] * *(const v4d*)(c0 + (t) * rs + 4);
              RAYCAL_TAP(-3) RAYCAL_TAP(-2) RAYCAL_TAP(-1) RAYCAL_TAP(0) RAYCAL_TAP(1) RAYCAL_TAP(2) RAYCAL_TAP(3)
#undef RAYCAL_TAP
            } else {
              for (int t = tlo; t <= thi; ++t) {
                const double kt = kern[t + kr];
                const double* src = T_.data() + ((y + t) * side + xlo + x) * np;
                s0 += kt * *(const v4d*)src;
                s1 += kt * *(const v4d*)(src + 4);
              }
            }
            *(v4d*)(dst + x * np) = s0;
            *(v4d*)(dst + x * np + 4) = s1;
          } else {
            double s[np] = {0};
            for (int t = tlo; t <= thi; ++t) {
              const double kt = kern[t + kr];
              const double* src = T_.data() + ((y + t) * side + xlo + x) * np;
              for (int a = 0; a < np; ++a) s[a] += kt * src[a];
            }
            for (int a = 0; a < np; ++a) dst[x * np + a] = s[a];
          }
        }
        if (fused) {              // the row's influence values and outer-product terms
#ifdef RAYCAL_SYMCORNER_AVX2
          if (u) influence_row_avx2(A_.data(), side, y, xlo, xhi, minv, u, u + npatch);
#else
          if (u)
            for (int a = 0; a < 2; ++a)
              for (int64_t x = xlo; x <= xhi; ++x) {
                const double* b = A_.data() + (y * side + x) * np;
                double s = 0;
                for (int d = 0; d < np; ++d) s += minv[a * np + d] * b[d];
                u[a * npatch + y * side + x] = s;
              }
#endif
#ifdef RAYCAL_SYMCORNER_AVX2
          outer8_rows_avx2(A_.data(), side, y, y, xlo, xhi, ostate);
#endif
        }
       }
      }
    }
#ifdef RAYCAL_SYMCORNER_AVX2
    if (fused) {
      outer8_finish(ostate, bbt);
    } else if (np == 8 && avx2_) {
      double st[48] = {0};
      outer8_rows_avx2(A_.data(), side, ylo, yhi, xlo, xhi, st);
      outer8_finish(st, bbt);
    } else
#endif
    {
      double acc[np * np] = {0};      // in registers: the full outer product vectorises
      for (int64_t y = ylo; y <= yhi; ++y)
        for (int64_t x = xlo; x <= xhi; ++x) {
          const double* b = A_.data() + (y * side + x) * np;
          for (int a = 0; a < np; ++a)
            for (int d = 0; d < np; ++d) acc[a * np + d] += b[a] * b[d];
        }
      for (int i = 0; i < np * np; ++i) bbt[i] = acc[i];
    }
    // cov = (M^-1 BBt M^-1)[:2, :2]; tr(M^-1 BBt)
    double mb[64];
    for (int i = 0; i < np; ++i)
      for (int j = 0; j < np; ++j) {
        double s = 0;
        for (int k = 0; k < np; ++k) s += minv[i * np + k] * bbt[k * np + j];
        mb[i * np + j] = s;
      }
    double cov[4];
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 2; ++j) {
        double s = 0;
        for (int k = 0; k < np; ++k) s += mb[i * np + k] * minv[k * np + j];
        cov[i * 2 + j] = s;
      }
    double trmb = 0;
    for (int i = 0; i < np; ++i) trmb += mb[i * np + i];
    // expected weighted residual energy for unit white pixel noise (see refine.py)
    const int nk = (int)kern.size();
    std::vector<double> k2(2 * nk - 1, 0.0);
    for (int i = 0; i < nk; ++i)
      for (int j = 0; j < nk; ++j) k2[i + j] += kern[i] * kern[j];
    const int k2r = nk - 1;
    // K(d) as a table over [-(k2r + 1), k2r + 1], zero at both ends: a clamped d beyond the
    // kernel's reach reads zero (a lambda here would not inline into the AVX2 clone)
    const int64_t km = k2r + 1;
    std::vector<double> ktab((size_t)(2 * km + 1));
    for (int64_t d = -km; d <= km; ++d) ktab[d + km] = (d < 0 ? -d : d) <= k2r ? k2[k2r + (d < 0 ? -d : d)] : 0.0;
#define RAYCAL_KF(dd) ktab[std::min<int64_t>(std::max<int64_t>((dd), -km), km) + km]
    double kmat[4][4];
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) kmat[i][j] = RAYCAL_KF(offs[i] - offs[j]);
    double sks = 0;
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) sks += selfw[a] * RAYCAL_KF(a - b) * selfw[b];
    // the K(d) values the sums below read depend on the pixel only through its offset from the
    // partner's tap origin, pxi - qx0 (pyi - qy0): tabulated per offset over the range present
    // (the same values, without the clamped index arithmetic per term)
    int64_t dxlo = 0, dxhi = -1, dylo = 0, dyhi = -1;
    for (int k = 0; k < K; ++k) {
      if (e.wt[k] == 0.0) continue;
      const int64_t dx = e.pxi[k] - e.qx0[k], dy = e.pyi[k] - e.qy0[k];
      if (dxhi < dxlo) { dxlo = dxhi = dx; dylo = dyhi = dy; continue; }
      dxlo = std::min(dxlo, dx); dxhi = std::max(dxhi, dx);
      dylo = std::min(dylo, dy); dyhi = std::max(dyhi, dy);
    }
    std::vector<double>& ktx = ktx_;
    std::vector<double>& kty = kty_;
    ktx.resize((size_t)(12 * std::max<int64_t>(dxhi - dxlo + 1, 0)));
    kty.resize((size_t)(12 * std::max<int64_t>(dyhi - dylo + 1, 0)));
    for (int64_t d = dxlo; d <= dxhi; ++d)
      for (int a = 0; a < 3; ++a)
        for (int i = 0; i < 4; ++i) ktx[(size_t)(12 * (d - dxlo) + 4 * a + i)] = RAYCAL_KF(d + (a - 1) - offs[i]);
    for (int64_t d = dylo; d <= dyhi; ++d)
      for (int a = 0; a < 3; ++a)
        for (int i = 0; i < 4; ++i) kty[(size_t)(12 * (d - dylo) + 4 * a + i)] = RAYCAL_KF(d + (a - 1) - offs[i]);
    double ewt = 0, ewr = 0, sw = 0, sw2 = 0;
    for (int k = 0; k < K; ++k) {
      const double wt = e.wt[k];
      sw += wt;
      sw2 += wt * wt;
      if (wt == 0.0) continue;
      const double* wx = e.wx.data() + 4 * k;
      const double* wy = e.wy.data() + 4 * k;
      const double* tx = ktx.data() + 12 * (e.pxi[k] - e.qx0[k] - dxlo);
      const double* ty = kty.data() + 12 * (e.pyi[k] - e.qy0[k] - dylo);
      double sx = 0, sy = 0;
      for (int i = 0; i < 4; ++i) {
        sx += kmat[i][i] * wx[i] * wx[i];
        sy += kmat[i][i] * wy[i] * wy[i];
        for (int j = i + 1; j < 4; ++j) {
          sx += 2.0 * kmat[i][j] * wx[i] * wx[j];
          sy += 2.0 * kmat[i][j] * wy[i] * wy[j];
        }
      }
      double cx = 0, cy = 0;
      for (int a = 0; a < 3; ++a) {
        double sxa = 0, sya = 0;
        for (int i = 0; i < 4; ++i) {
          sxa += wx[i] * tx[4 * a + i];
          sya += wy[i] * ty[4 * a + i];
        }
        cx += selfw[a] * sxa;
        cy += selfw[a] * sya;
      }
      const double norm2 = sks * sks + sx * sy - 2.0 * cx * cy;
      ewt += wt * norm2;
      ewr += wt * e.r[k] * e.r[k];
    }
    const double denom = ewt - trmb;
    const double sres = std::sqrt(ewr / std::max(denom, 1e-300));
    const double s2 = o_.sigma_n * o_.sigma_n;
    const double scale = o_.inflate ? std::max(s2, sres * sres) : s2;
    const double nan = std::numeric_limits<double>::quiet_NaN();
    for (int i = 0; i < 4; ++i) res.cov[i] = ok ? cov[i] * scale : nan;
    res.sres = sres;
#undef RAYCAL_KF
    res.dof = sw * sw / std::max(sw2, 1e-300) / o_.dof_div;
    res.origin[0] = bx - off;
    res.origin[1] = by - off;
    if (u && !fused) {          // zero outside the box (the caller's array is zeroed)
      for (int a = 0; a < 2; ++a)
        for (int64_t y = ylo; y <= yhi; ++y)
          for (int64_t x = xlo; x <= xhi; ++x) {
            const double* b = A_.data() + (y * side + x) * np;
            double s = 0;
            for (int d = 0; d < np; ++d) s += minv[a * np + d] * b[d];
            u[a * npatch + y * side + x] = s;
          }
    }
    if (o_.acov)
      cornernoise::quadform(u, u + npatch, side, ylo, yhi, xlo, xhi, o_.acov, o_.acov_lag,
                            res.noise, res.q, avx2_);
  }

  const Image& im_;
  const Options& o_;
  bool avx2_ = false;
  int64_t box_[4] = {0, -1, 0, -1};
  int64_t sc_box_[4] = {0, -1, 0, -1};
  std::vector<double> kx_, ky_, kxp_, kyp_, A_, T_, U_, ktx_, kty_;
  Eval ev_;
};

}  // namespace symcorner
}  // namespace raycal
