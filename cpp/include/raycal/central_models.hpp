// raycal C++ core: the OpenCV-equivalent central camera models — the Brown–Conrady family
// (pinhole 5 / rational 8 / rational-thinprism 12 / rational-tilted 14 coefficients, exactly
// cv2.projectPoints), Kannala–Brandt (cv2.fisheye, extended beyond 90°) and Mei's unified model
// (cv2.omnidir) — forward projection and exact, safeguarded back projection. Header-only, C++17,
// no dependencies. The Python classes in src/raycal/models/{brown,kannala_brandt,mei}.py are the
// reference implementation; this header follows them operation by operation (same valid domain,
// same NaN pattern, results equal to round-off).
//
// Brown family (coefficients in OpenCV's order k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tau_x tau_y):
//   x = X/Z, y = Y/Z, s = x² + y²,  R = (1 + k1 s + k2 s² + k3 s³) / (1 + k4 s + k5 s² + k6 s³)
//   x'' = x R + 2 p1 x y + p2 (s + 2x²) + s1 s + s2 s²
//   y'' = y R + p1 (s + 2y²) + 2 p2 x y + s3 s + s4 s²
//   [x''', y''', 1] ∝ T(tau) [x'', y'', 1],  u = fx x''' + cx,  v = fy y''' + cy
// Valid domain: Z > 0, s < s_max (the first s where r ↦ r R(r²) stops increasing or the
// denominator vanishes, see radial_limit_s), det ∂(x'', y'')/∂(x, y) > 0 (no fold), T·w > 0.
// Back projection: invert K and T in closed form; solve distort(p) = target by Newton started at
// the exact (bracketed 1-D) inverse of the radial part, with step cap, backtracking that keeps
// the iterate inside s_max and on the orientation-preserving sheet; accepted only if the residual
// is <= 1e-13 (1 + |target|) and det J > 0 there. Otherwise NaN.
//
// Kannala–Brandt: θ = atan2(√(X²+Y²), Z), θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸),
//   u = fx θ_d X/r + cx, v = fy θ_d Y/r + cy; valid for θ < θ_max (first stationary point of
//   θ_d, or π), not on the negative axis. Back projection: bracketed Newton for θ.
//
// Mei: m = (X, Y)/(Z + xi |P|), radial-tangential distortion (k1 k2 p1 p2) of m, then
//   u = fx x_d + s y_d + cx, v = fy y_d + cy; valid for Z + xi|P| > 0, Z > −w|P|
//   (w = min(xi, 1/xi)), |m|² < s_max, det J > 0. Back projection: Newton as above, then the
//   closed-form lift to the sphere.
//
// Every model's domain also ends at its field (src/raycal/models/base.py, CameraModel.field):
// pixels farther than one image diagonal from the image centre are NaN, and so are points that
// project there. Each camera holds it as `field` (default: unbounded).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <limits>

namespace raycal {
namespace central {

#if defined(__GNUC__)
#define RAYCAL_CENTRAL_INLINE __attribute__((always_inline)) inline
#else
#define RAYCAL_CENTRAL_INLINE inline
#endif

inline constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
inline constexpr double kInf = std::numeric_limits<double>::infinity();

// |(a, b)|: the plain formula where it cannot over/underflow, std::hypot otherwise (same value
// to an ulp, several times faster).
inline double hyp(double a, double b) {
  const double s = a * a + b * b;
  if (s > 1e-290 && s < 1e290) return std::sqrt(s);
  return std::hypot(a, b);
}

// ------------------------------------------------------------------------------------------
// Brown–Conrady distortion
// ------------------------------------------------------------------------------------------
struct BrownDistortion {
  double k1 = 0, k2 = 0, p1 = 0, p2 = 0, k3 = 0, k4 = 0, k5 = 0, k6 = 0;
  double s1 = 0, s2 = 0, s3 = 0, s4 = 0;
  bool rational = false, prism = false;

  // c: the first 12 OpenCV coefficients (k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4)
  static BrownDistortion from12(const double* c) {
    BrownDistortion d;
    d.k1 = c[0]; d.k2 = c[1]; d.p1 = c[2]; d.p2 = c[3]; d.k3 = c[4];
    d.k4 = c[5]; d.k5 = c[6]; d.k6 = c[7];
    d.s1 = c[8]; d.s2 = c[9]; d.s3 = c[10]; d.s4 = c[11];
    d.rational = !(d.k4 == 0.0 && d.k5 == 0.0 && d.k6 == 0.0);
    d.prism = (d.s1 != 0.0 || d.s2 != 0.0 || d.s3 != 0.0 || d.s4 != 0.0);
    return d;
  }

  // (x, y) -> (xd, yd) and J = ∂(xd, yd)/∂(x, y), row-major [J00 J01 J10 J11]
  inline void apply(double x, double y, double& xd, double& yd, double* J) const {
    if (rational) {
      if (prism) apply_t<true, true>(x, y, xd, yd, J); else apply_t<true, false>(x, y, xd, yd, J);
    } else {
      if (prism) apply_t<false, true>(x, y, xd, yd, J); else apply_t<false, false>(x, y, xd, yd, J);
    }
  }

  // the same with the rational denominator / thin-prism terms switched at compile time (a
  // zero coefficient set gives bit-identical results either way)
  template <bool RAT, bool PRISM, class T = double>
  RAYCAL_CENTRAL_INLINE void apply_t(T x, T y, T& xd, T& yd, T* J) const {
    const T s = x * x + y * y;
    const T xy = x * y;
    const T N = 1.0 + s * (k1 + s * (k2 + s * k3));
    const T Ns = k1 + s * (2.0 * k2 + 3.0 * k3 * s);
    T R, Rs;
    if (!RAT) {
      R = N;
      Rs = Ns;
    } else {
      const T M = 1.0 + s * (k4 + s * (k5 + s * k6));
      R = N / M;
      const T Ms = k4 + s * (2.0 * k5 + 3.0 * k6 * s);
      Rs = (Ns * M - N * Ms) / (M * M);
    }
    xd = x * R + 2.0 * p1 * xy + p2 * (s + 2.0 * x * x);
    yd = y * R + p1 * (s + 2.0 * y * y) + 2.0 * p2 * xy;
    const T Rs2xy = 2.0 * xy * Rs;
    const T tang = 2.0 * p1 * x + 2.0 * p2 * y;
    J[0] = R + 2.0 * x * x * Rs + 2.0 * p1 * y + 6.0 * p2 * x;
    J[1] = Rs2xy + tang;
    J[2] = Rs2xy + tang;
    J[3] = R + 2.0 * y * y * Rs + 6.0 * p1 * y + 2.0 * p2 * x;
    if (PRISM) {
      xd = xd + s * (s1 + s2 * s);
      yd = yd + s * (s3 + s4 * s);
      const T px = 2.0 * (s1 + 2.0 * s2 * s);
      const T py = 2.0 * (s3 + 2.0 * s4 * s);
      J[0] += x * px;
      J[1] += y * px;
      J[2] += x * py;
      J[3] += y * py;
    }
  }
};

// Smallest positive root of the polynomial c[0] + c[1] s + ... + c[n-1] s^(n-1), found as the
// first sign change on a geometric scan of (1e-12, 1e6] refined by bisection; +inf if none.
// (The Python reference uses the companion-matrix eigenvalues; the two differ only for a root of
// even multiplicity, where the map touches but does not cross the monotonic limit.)
inline double smallest_positive_root(const double* c, int n) {
  auto f = [&](double s) {
    double v = 0.0;
    for (int i = n - 1; i >= 0; --i) v = v * s + c[i];
    return v;
  };
  double a = 0.0, fa = f(0.0);
  for (double b = 1e-12; b <= 1e6 * 1.0000001; b *= 1.02) {
    const double fb = f(b);
    if (fb == 0.0) return b;
    if ((fa < 0) != (fb < 0)) {
      double lo = a, hi = b;
      for (int it = 0; it < 200 && hi - lo > 1e-17 * hi; ++it) {
        const double mid = 0.5 * (lo + hi);
        if ((f(mid) < 0) == (fa < 0)) lo = mid; else hi = mid;
      }
      return 0.5 * (lo + hi);
    }
    a = b;
    fa = fb;
  }
  return kInf;
}

// s_max = r_max² of the rational radial map r ↦ r N(s)/M(s), k = k1 k2 k3 k4 k5 k6: the smallest
// positive root of N M + 2s (N' M − N M') (the derivative's numerator) or of M.
inline double radial_limit_s(const double* k) {
  const double N[4] = {1.0, k[0], k[1], k[2]}, M[4] = {1.0, k[3], k[4], k[5]};
  const double dN[3] = {k[0], 2 * k[1], 3 * k[2]}, dM[3] = {k[3], 2 * k[4], 3 * k[5]};
  double num[7] = {0, 0, 0, 0, 0, 0, 0};
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) num[i + j] += N[i] * M[j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 4; ++j) num[i + j + 1] += 2.0 * (dN[i] * M[j] - N[j] * dM[i]);
  return std::min(smallest_positive_root(num, 7), smallest_positive_root(M, 4));
}

// OpenCV's computeTiltProjectionMatrix: T = P_z(R_xy) R_xy, R_xy = R_y(tau_y) R_x(tau_x).
inline void tilt_matrix(double tau_x, double tau_y, double* T) {
  const double cx = std::cos(tau_x), sx = std::sin(tau_x), cy = std::cos(tau_y), sy = std::sin(tau_y);
  const double Rx[9] = {1, 0, 0, 0, cx, sx, 0, -sx, cx};
  const double Ry[9] = {cy, 0, -sy, 0, 1, 0, sy, 0, cy};
  double R[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      double v = 0;
      for (int l = 0; l < 3; ++l) v += Ry[3 * i + l] * Rx[3 * l + j];
      R[3 * i + j] = v;
    }
  const double P[9] = {R[8], 0, -R[2], 0, R[8], -R[5], 0, 0, 1};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      double v = 0;
      for (int l = 0; l < 3; ++l) v += P[3 * i + l] * R[3 * l + j];
      T[3 * i + j] = v;
    }
}

inline bool invert3(const double* A, double* B) {
  const double c00 = A[4] * A[8] - A[5] * A[7], c01 = A[5] * A[6] - A[3] * A[8],
               c02 = A[3] * A[7] - A[4] * A[6];
  const double det = A[0] * c00 + A[1] * c01 + A[2] * c02;
  if (!(det != 0.0) || !std::isfinite(det)) return false;
  const double id = 1.0 / det;
  B[0] = c00 * id; B[1] = (A[2] * A[7] - A[1] * A[8]) * id; B[2] = (A[1] * A[5] - A[2] * A[4]) * id;
  B[3] = c01 * id; B[4] = (A[0] * A[8] - A[2] * A[6]) * id; B[5] = (A[2] * A[3] - A[0] * A[5]) * id;
  B[6] = c02 * id; B[7] = (A[1] * A[6] - A[0] * A[7]) * id; B[8] = (A[0] * A[4] - A[1] * A[3]) * id;
  return true;
}

// ------------------------------------------------------------------------------------------
// exact inverse of the rational radial map (start of the 2-D Newton iteration)
// ------------------------------------------------------------------------------------------
struct RadialInverse {
  double k1, k2, k3, k4, k5, k6;
  double r_hi = 1.0, f_hi = kInf;  // bracket [0, r_hi] and its image bound
  bool rational = true;
  // stop when the Newton step is below tol (1 + r): the iterate is then within ~step² of the
  // root, and it only starts the 2-D iteration, which converges to round-off by itself
  double tol = 1e-15;

  inline void fd(double r, double& f, double& df) const {
    if (rational) fd_t<true>(r, f, df); else fd_t<false>(r, f, df);
  }

  template <bool RAT, class T = double>
  RAYCAL_CENTRAL_INLINE void fd_t(T r, T& f, T& df) const {
    const T s = r * r;
    if (!RAT) {
      const T N = 1.0 + s * (k1 + s * (k2 + s * k3));
      const T Ns = k1 + s * (2.0 * k2 + 3.0 * k3 * s);
      f = r * N;
      df = N + 2.0 * s * Ns;
      return;
    }
    const T N = 1.0 + s * (k1 + s * (k2 + s * k3));
    const T M = 1.0 + s * (k4 + s * (k5 + s * k6));
    const T Ns = k1 + s * (2.0 * k2 + 3.0 * k3 * s);
    const T Ms = k4 + s * (2.0 * k5 + 3.0 * k6 * s);
    f = r * N / M;
    df = N / M + 2.0 * s * (Ns * M - N * Ms) / (M * M);
  }

  // k = k1 k2 k3 k4 k5 k6; top = the largest distorted radius of the batch (used only when the
  // map is monotonic everywhere, to grow the bracket as the reference does)
  RadialInverse(const double* k, double s_max, double top) : k1(k[0]), k2(k[1]), k3(k[2]),
      k4(k[3]), k5(k[4]), k6(k[5]) {
    rational = !(k4 == 0.0 && k5 == 0.0 && k6 == 0.0);
    double f, df;
    if (std::isfinite(s_max)) {
      r_hi = std::sqrt(s_max);
    } else {
      r_hi = 1.0;
      for (int i = 0; i < 60; ++i) {
        fd(r_hi, f, df);
        if (f >= top) break;
        r_hi *= 2.0;
      }
    }
    fd(r_hi, f, df);
    f_hi = f;
  }

  inline double solve(double rd, int iters = 100) const {
    if (!(std::isfinite(rd) && rd >= 0 && rd < f_hi)) return kNaN;
    double lo = 0.0, hi = r_hi, r = std::min(rd, 0.5 * r_hi);
    for (int i = 0; i < iters; ++i) {
      double f, df;
      fd(r, f, df);
      f -= rd;
      if (f < 0) lo = r;
      if (f > 0) hi = r;
      double rn = r - f / df;
      if (!(rn > lo && rn < hi) || !std::isfinite(rn)) rn = 0.5 * (lo + hi);
      const bool done = std::abs(rn - r) <= tol * (1 + r);
      r = rn;
      if (done) break;
    }
    return r;
  }
};

// Solve dist(p) = (tx, ty) with |p|² < s_max; see the file comment. Returns false (p = NaN) when
// no acceptable solution exists. ri: the radial part's inverse (nullptr: start at the target).
inline bool newton_undistort(const BrownDistortion& dist, double s_max, const RadialInverse* ri,
                             double tx, double ty, double& px, double& py, int max_iter = 50) {
  px = py = kNaN;
  if (!(std::isfinite(tx) && std::isfinite(ty))) return false;
  double x = tx, y = ty;
  if (ri) {
    const double rd = hyp(tx, ty);
    const double r0 = ri->solve(rd);
    const double sc = (std::isfinite(r0) && rd > 0) ? r0 / rd : 1.0;
    x *= sc;
    y *= sc;
  }
  if (std::isfinite(s_max)) {
    const double r2 = x * x + y * y, lim = 0.9 * s_max;
    if (r2 > lim) {
      const double f = std::sqrt(lim / r2);
      x *= f;
      y *= f;
    }
  }
  // squared norms throughout (sqrt is monotonic: the same decisions without its latency)
  double Fx, Fy, J[4];
  dist.apply(x, y, Fx, Fy, J);
  double Rx = tx - Fx, Ry = ty - Fy;
  double NR2 = Rx * Rx + Ry * Ry;
  const double S = 1.0 + std::hypot(tx, ty);
  const double stop2 = (4e-16 * S) * (4e-16 * S), accept2 = (1e-13 * S) * (1e-13 * S);

  auto finish = [&]() {
    const double det = J[0] * J[3] - J[1] * J[2];
    if (NR2 <= accept2 && det > 0 && x * x + y * y < s_max) {
      px = x;
      py = y;
      return true;
    }
    return false;
  };

  for (int it = 0; it <= max_iter; ++it) {
    if (!(NR2 > stop2) || it == max_iter) return finish();
    const double det = J[0] * J[3] - J[1] * J[2];
    double sx = (J[3] * Rx - J[1] * Ry) / det;
    double sy = (-J[2] * Rx + J[0] * Ry) / det;
    // step cap 0.5 (1 + |p|); sn² <= 0.25 (1 + |p|²) already implies sn <= cap
    const double sn2 = sx * sx + sy * sy, p2 = x * x + y * y;
    if (!(sn2 <= 0.25 * (1.0 + p2))) {
      const double sn = hyp(sx, sy);
      const double cap = 0.5 * (1.0 + std::sqrt(p2));
      const double sc = std::min(1.0, cap / (sn > 0 ? sn : 1.0));
      sx *= sc;
      sy *= sc;
    }
    if (!std::isfinite(sx)) sx = 0.0;
    if (!std::isfinite(sy)) sy = 0.0;
    double ax = x + sx, ay = y + sy, Gx, Gy, Jn[4];
    dist.apply(ax, ay, Gx, Gy, Jn);
    double Ux = tx - Gx, Uy = ty - Gy, Nn2 = Ux * Ux + Uy * Uy;
    auto good_at = [&](double qx, double qy, double nn2, const double* jq) {
      const double dq = jq[0] * jq[3] - jq[1] * jq[2];
      return (qx * qx + qy * qy < s_max) && (nn2 < NR2) && ((dq > 0) || (det <= 0));
    };
    bool good = good_at(ax, ay, Nn2, Jn);
    if (!good) {
      // already acceptable on the monotonic sheet: backtracking could only polish round-off
      if (NR2 <= accept2 && det > 0) return finish();
      double tf = 1.0;
      for (int h = 0; h < 12; ++h) {
        tf *= 0.5;
        ax = x + tf * sx;
        ay = y + tf * sy;
        dist.apply(ax, ay, Gx, Gy, Jn);
        Ux = tx - Gx;
        Uy = ty - Gy;
        Nn2 = Ux * Ux + Uy * Uy;
        if (good_at(ax, ay, Nn2, Jn)) {
          good = true;
          break;
        }
      }
    }
    if (!good) return finish();
    x = ax;
    y = ay;
    Rx = Ux;
    Ry = Uy;
    NR2 = Nn2;
    J[0] = Jn[0]; J[1] = Jn[1]; J[2] = Jn[2]; J[3] = Jn[3];
  }
  return finish();
}

// The same iteration on a block of B independent targets advanced in lockstep, written without
// data-dependent branches so that the compiler vectorises across the lanes and the CPU overlaps
// their long dependency chains. It takes full Newton steps only; a lane that would need a step
// cap, backtracking or a non-finite step is re-solved by the scalar newton_undistort from the
// start, which takes exactly the same full steps up to that point. (Only the radial start is
// looser: the 1-D iteration stops at a step of 1e-6 (1e-3 in the vector kernels), leaving an error
// of about its square, which the 2-D Newton iteration removes with the tangential terms; both
// converge to the same point to round-off.)
template <int B, bool RAT, bool PRISM>
inline void newton_undistort_block_t(const BrownDistortion& dist, double s_max,
                                     const RadialInverse& ri, const double* tx, const double* ty,
                                     double* px, double* py, bool* okv, int max_iter) {
  alignas(64) double r[B], rd[B], lo[B], hi[B], act[B], fin[B], rok[B];
  const bool smax_finite = std::isfinite(s_max);
  const double lim = 0.9 * s_max;
  for (int l = 0; l < B; ++l) {
    fin[l] = (std::isfinite(tx[l]) && std::isfinite(ty[l])) ? 1.0 : 0.0;
    rd[l] = hyp(tx[l], ty[l]);
    act[l] = (fin[l] != 0.0 && rd[l] >= 0 && rd[l] < ri.f_hi) ? 1.0 : 0.0;
    rok[l] = act[l];
    lo[l] = 0.0;
    hi[l] = ri.r_hi;
    r[l] = act[l] != 0.0 ? std::min(rd[l], 0.5 * ri.r_hi) : 0.0;
  }
  // 1. radial inverse, lockstep (lanes that are done keep their value)
  for (int i = 0; i < 100; ++i) {
    double nact = 0.0;
    for (int l = 0; l < B; ++l) {
      const double rl = r[l];
      double f, df;
      ri.fd_t<RAT>(rl, f, df);
      f -= rd[l];
      const bool a = act[l] != 0.0;
      lo[l] = (a && f < 0) ? rl : lo[l];
      hi[l] = (a && f > 0) ? rl : hi[l];
      double rn = rl - f / df;
      rn = (rn > lo[l] && rn < hi[l]) ? rn : 0.5 * (lo[l] + hi[l]);
      const bool done = std::abs(rn - rl) <= 1e-6 * (1 + rl);
      r[l] = a ? rn : rl;
      act[l] = (a && !done) ? 1.0 : 0.0;
      nact += act[l];
    }
    if (nact == 0.0) break;
  }
  // 2. 2-D Newton with full steps; live: still iterating; fb: scalar fallback
  alignas(64) double x[B], y[B], Rx[B], Ry[B], NR2[B], J0[B], J1[B], J2[B], J3[B], stop2[B],
      acc2[B], live[B], fb[B];
  for (int l = 0; l < B; ++l) {
    const double sc = (rok[l] != 0.0 && rd[l] > 0) ? r[l] / rd[l] : 1.0;
    double xl = tx[l] * sc, yl = ty[l] * sc;
    if (smax_finite) {
      const double r2 = xl * xl + yl * yl;
      const double f = r2 > lim ? std::sqrt(lim / r2) : 1.0;
      xl *= f;
      yl *= f;
    }
    x[l] = xl;
    y[l] = yl;
    double Fx, Fy, Jl[4];
    dist.apply_t<RAT, PRISM>(xl, yl, Fx, Fy, Jl);
    J0[l] = Jl[0]; J1[l] = Jl[1]; J2[l] = Jl[2]; J3[l] = Jl[3];
    Rx[l] = tx[l] - Fx;
    Ry[l] = ty[l] - Fy;
    NR2[l] = Rx[l] * Rx[l] + Ry[l] * Ry[l];
    const double S = 1.0 + hyp(tx[l], ty[l]);
    stop2[l] = (4e-16 * S) * (4e-16 * S);
    acc2[l] = (1e-13 * S) * (1e-13 * S);
    live[l] = fin[l];
    fb[l] = 0.0;
  }
  for (int l = 0; l < B; ++l)        // a lane whose radial start failed: scalar path
    if (fin[l] != 0.0 && rok[l] == 0.0) { fb[l] = 1.0; live[l] = 0.0; }
  for (int it = 0; it < max_iter; ++it) {
    double nlive = 0.0;
    for (int l = 0; l < B; ++l) {
      const bool lv = live[l] != 0.0 && NR2[l] > stop2[l];
      const double det = J0[l] * J3[l] - J1[l] * J2[l];
      const double sx = (J3[l] * Rx[l] - J1[l] * Ry[l]) / det;
      const double sy = (-J2[l] * Rx[l] + J0[l] * Ry[l]) / det;
      const double sn2 = sx * sx + sy * sy, p2 = x[l] * x[l] + y[l] * y[l];
      const bool plain = sn2 <= 0.25 * (1.0 + p2);     // no cap needed, finite step
      const double ax = x[l] + sx, ay = y[l] + sy;
      double Gx, Gy, Jn[4];
      dist.apply_t<RAT, PRISM>(ax, ay, Gx, Gy, Jn);
      const double Ux = tx[l] - Gx, Uy = ty[l] - Gy, Nn2 = Ux * Ux + Uy * Uy;
      const double dq = Jn[0] * Jn[3] - Jn[1] * Jn[2];
      const bool good = plain && (ax * ax + ay * ay < s_max) && (Nn2 < NR2[l]) &&
                        ((dq > 0) || (det <= 0));
      const bool upd = lv && good;
      const bool stopok = lv && !good && !plain ? false : (NR2[l] <= acc2[l] && det > 0);
      // refused step: finished if already acceptable (as the scalar shortcut), else fallback
      fb[l] = (lv && !good && !stopok) ? 1.0 : fb[l];
      x[l] = upd ? ax : x[l];
      y[l] = upd ? ay : y[l];
      Rx[l] = upd ? Ux : Rx[l];
      Ry[l] = upd ? Uy : Ry[l];
      NR2[l] = upd ? Nn2 : NR2[l];
      J0[l] = upd ? Jn[0] : J0[l];
      J1[l] = upd ? Jn[1] : J1[l];
      J2[l] = upd ? Jn[2] : J2[l];
      J3[l] = upd ? Jn[3] : J3[l];
      live[l] = upd ? 1.0 : 0.0;
      nlive += live[l];
    }
    if (nlive == 0.0) break;
  }
  for (int l = 0; l < B; ++l) {
    px[l] = py[l] = kNaN;
    okv[l] = false;
    if (fin[l] == 0.0) continue;
    if (fb[l] != 0.0 || (live[l] != 0.0 && NR2[l] > stop2[l])) {   // refused step or max_iter
      okv[l] = newton_undistort(dist, s_max, &ri, tx[l], ty[l], px[l], py[l], max_iter);
      continue;
    }
    const double det = J0[l] * J3[l] - J1[l] * J2[l];
    if (NR2[l] <= acc2[l] && det > 0 && x[l] * x[l] + y[l] * y[l] < s_max) {
      px[l] = x[l];
      py[l] = y[l];
      okv[l] = true;
    }
  }
}

#if defined(__GNUC__) && !defined(__clang__) && (defined(__x86_64__) || defined(__i386__)) && \
    !defined(RAYCAL_CENTRAL_NO_VECTOR)
#define RAYCAL_CENTRAL_VECTOR 1
// The lockstep iteration on W lanes in GCC vector types: the same arithmetic, element by element
// (no FMA contraction), as newton_undistort_block_t. Compiled twice — SSE2 (W = 2) and AVX2
// (W = 4) — and chosen at run time from the CPU's features.
template <int W>
struct Lanes {
  typedef double D __attribute__((vector_size(8 * W)));
  typedef long long M __attribute__((vector_size(8 * W)));
};

template <class Mv, int W>
__attribute__((always_inline)) inline bool any_lane(Mv m) {
  long long a = 0;
  for (int l = 0; l < W; ++l) a |= m[l];
  return a != 0;
}

template <bool RAT, bool PRISM, int W>
__attribute__((always_inline)) inline void newton_undistort_vec(const BrownDistortion& dist, double s_max, const RadialInverse& ri,
                                const double* tx_, const double* ty_, double* px, double* py,
                                bool* okv, int max_iter) {
  using V = typename Lanes<W>::D;
  using M = typename Lanes<W>::M;
  V tx, ty, rd, S;
  M fin, rok;
  for (int l = 0; l < W; ++l) {
    tx[l] = tx_[l];
    ty[l] = ty_[l];
    const bool f = std::isfinite(tx[l]) && std::isfinite(ty[l]);
    fin[l] = f ? -1 : 0;
    rd[l] = hyp(tx[l], ty[l]);
    rok[l] = (f && rd[l] >= 0 && rd[l] < ri.f_hi) ? -1 : 0;
    S[l] = 1.0 + rd[l];
  }
  const V zero = {}, one = zero + 1.0;
  V lo = zero, hi = zero + ri.r_hi, half = zero + 0.5 * ri.r_hi;
  V r = rok ? ((rd < half) ? rd : half) : zero;
  M act = rok;
  for (int i = 0; i < 100 && any_lane<M, W>(act); ++i) {      // 1. radial inverse
    V f, df;
    ri.fd_t<RAT, V>(r, f, df);
    f -= rd;
    lo = (act & (f < 0)) ? r : lo;
    hi = (act & (f > 0)) ? r : hi;
    V rn = r - f / df;
    rn = ((rn > lo) & (rn < hi)) ? rn : 0.5 * (lo + hi);
    V d = rn - r;
    d = (d < 0) ? -d : d;
    const M done = d <= 1e-3 * (1 + r);
    r = act ? rn : r;
    act = act & ~done;
  }
  const V sc = (rok & (rd > 0)) ? r / rd : one;
  V x = tx * sc, y = ty * sc;
  if (std::isfinite(s_max)) {
    const double lim = 0.9 * s_max;
    for (int l = 0; l < W; ++l) {
      const double r2 = x[l] * x[l] + y[l] * y[l];
      if (r2 > lim) {
        const double f = std::sqrt(lim / r2);
        x[l] *= f;
        y[l] *= f;
      }
    }
  }
  V Fx, Fy, J[4];
  dist.apply_t<RAT, PRISM, V>(x, y, Fx, Fy, J);
  V Rx = tx - Fx, Ry = ty - Fy;
  V NR2 = Rx * Rx + Ry * Ry;
  const V stop2 = (4e-16 * S) * (4e-16 * S), acc2 = (1e-13 * S) * (1e-13 * S);
  M live = rok & (NR2 > stop2), fb = fin & ~rok;   // live: not yet converged
  for (int it = 0; it < max_iter && any_lane<M, W>(live); ++it) {     // 2. full Newton steps
    const M lv = live;
    const V det = J[0] * J[3] - J[1] * J[2];
    const V sx = (J[3] * Rx - J[1] * Ry) / det;
    const V sy = (-J[2] * Rx + J[0] * Ry) / det;
    const M plain = (sx * sx + sy * sy) <= 0.25 * (1.0 + (x * x + y * y));
    const V ax = x + sx, ay = y + sy;
    V Gx, Gy, Jn[4];
    dist.apply_t<RAT, PRISM, V>(ax, ay, Gx, Gy, Jn);
    const V Ux = tx - Gx, Uy = ty - Gy, Nn2 = Ux * Ux + Uy * Uy;
    const V dq = Jn[0] * Jn[3] - Jn[1] * Jn[2];
    const M good = plain & ((ax * ax + ay * ay) < s_max) & (Nn2 < NR2) & ((dq > 0) | (det <= 0));
    const M upd = lv & good;
    const M acceptable = (NR2 <= acc2) & (det > 0);
    fb = fb | (lv & ~good & ~(plain & acceptable));
    x = upd ? ax : x;
    y = upd ? ay : y;
    Rx = upd ? Ux : Rx;
    Ry = upd ? Uy : Ry;
    NR2 = upd ? Nn2 : NR2;
    for (int k = 0; k < 4; ++k) J[k] = upd ? Jn[k] : J[k];
    live = upd & (NR2 > stop2);
  }
  for (int l = 0; l < W; ++l) {
    px[l] = py[l] = kNaN;
    okv[l] = false;
    if (!fin[l]) continue;
    if (fb[l] || (live[l] && NR2[l] > stop2[l])) {      // refused step or max_iter: scalar
      okv[l] = newton_undistort(dist, s_max, &ri, tx[l], ty[l], px[l], py[l], max_iter);
      continue;
    }
    const double det = J[0][l] * J[3][l] - J[1][l] * J[2][l];
    if (NR2[l] <= acc2[l] && det > 0 && x[l] * x[l] + y[l] * y[l] < s_max) {
      px[l] = x[l];
      py[l] = y[l];
      okv[l] = true;
    }
  }
}

#define RAYCAL_CENTRAL_KERNEL(NAME, TARGET, W)                                                   \
  template <bool RAT, bool PRISM>                                                                \
  __attribute__((target(TARGET))) void NAME(const BrownDistortion& dist, double s_max,           \
                                            const RadialInverse& ri, const double* tx,           \
                                            const double* ty, double* px, double* py, bool* ok,  \
                                            int max_iter) {                                      \
    for (int g = 0; g < 8; g += W)                                                               \
      newton_undistort_vec<RAT, PRISM, W>(dist, s_max, ri, tx + g, ty + g, px + g, py + g,       \
                                          ok + g, max_iter);                                     \
  }
RAYCAL_CENTRAL_KERNEL(newton8_sse2, "sse2,no-fma", 2)
RAYCAL_CENTRAL_KERNEL(newton8_avx2, "avx2,no-fma", 4)
#undef RAYCAL_CENTRAL_KERNEL

// 0: SSE2, 1: AVX2 (8-lane AVX-512 code measured slower than AVX2 here: not used)
inline int vector_isa() {
  static const int isa = [] {
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx2")) return 1;
    return 0;
  }();
  return isa;
}

template <bool RAT, bool PRISM>
inline void newton8(const BrownDistortion& dist, double s_max, const RadialInverse& ri,
                    const double* tx, const double* ty, double* px, double* py, bool* ok,
                    int max_iter, int isa) {
  if (isa >= 1) newton8_avx2<RAT, PRISM>(dist, s_max, ri, tx, ty, px, py, ok, max_iter);
  else newton8_sse2<RAT, PRISM>(dist, s_max, ri, tx, ty, px, py, ok, max_iter);
}
#endif

template <int B>
inline void newton_undistort_block(const BrownDistortion& dist, double s_max,
                                   const RadialInverse& ri, const double* tx, const double* ty,
                                   double* px, double* py, bool* okv, int isa = 99,
                                   int max_iter = 50) {
  (void)isa;
#ifdef RAYCAL_CENTRAL_VECTOR
  if (B == 8 && isa >= 0) {
    if (isa > vector_isa()) isa = vector_isa();
    if (dist.rational) {
      if (dist.prism) newton8<true, true>(dist, s_max, ri, tx, ty, px, py, okv, max_iter, isa);
      else newton8<true, false>(dist, s_max, ri, tx, ty, px, py, okv, max_iter, isa);
    } else {
      if (dist.prism) newton8<false, true>(dist, s_max, ri, tx, ty, px, py, okv, max_iter, isa);
      else newton8<false, false>(dist, s_max, ri, tx, ty, px, py, okv, max_iter, isa);
    }
    return;
  }
#endif
  if (dist.rational) {
    if (dist.prism) newton_undistort_block_t<B, true, true>(dist, s_max, ri, tx, ty, px, py, okv, max_iter);
    else newton_undistort_block_t<B, true, false>(dist, s_max, ri, tx, ty, px, py, okv, max_iter);
  } else {
    if (dist.prism) newton_undistort_block_t<B, false, true>(dist, s_max, ri, tx, ty, px, py, okv, max_iter);
    else newton_undistort_block_t<B, false, false>(dist, s_max, ri, tx, ty, px, py, okv, max_iter);
  }
}

// The field disc (centre cx, cy; radius r): outside it every model is NaN. A NaN pixel is outside.
struct Field {
  double cx = 0.0, cy = 0.0, r = kInf;
  inline bool inside(double u, double v) const {
    const double a = u - cx, b = v - cy;
    return a * a + b * b <= r * r;
  }
};

// ------------------------------------------------------------------------------------------
// Brown family camera
// ------------------------------------------------------------------------------------------
struct BrownCamera {
  double fx, fy, cx, cy;
  BrownDistortion dist;
  double radial[6];            // k1 k2 k3 k4 k5 k6
  double s_max = kInf;         // radial monotonic limit (r_max²)
  Field field;
  bool tilted = false;
  double T[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1}, Tinv[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};

  // c: fx fy cx cy followed by the 14 OpenCV coefficients (zeros for absent ones)
  static BrownCamera make(const double* c, bool tilted) {
    BrownCamera m;
    m.fx = c[0]; m.fy = c[1]; m.cx = c[2]; m.cy = c[3];
    m.dist = BrownDistortion::from12(c + 4);
    const double* d = c + 4;
    const double rk[6] = {d[0], d[1], d[4], d[5], d[6], d[7]};
    std::copy(rk, rk + 6, m.radial);
    m.s_max = radial_limit_s(m.radial);
    m.tilted = tilted;
    if (tilted) {
      tilt_matrix(d[12], d[13], m.T);
      invert3(m.T, m.Tinv);
    }
    return m;
  }

  inline void project(const double* P, double* uv) const {
    const double X = P[0], Y = P[1], Z = P[2];
    uv[0] = uv[1] = kNaN;
    const double iz = 1.0 / Z;
    const double x = X * iz, y = Y * iz;
    if (!(Z > 0 && x * x + y * y < s_max)) return;
    double xd, yd, J[4];
    dist.apply(x, y, xd, yd, J);
    if (!(J[0] * J[3] - J[1] * J[2] > 0)) return;
    double xt = xd, yt = yd;
    if (tilted) {
      const double v0 = T[0] * xd + T[1] * yd + T[2];
      const double v1 = T[3] * xd + T[4] * yd + T[5];
      const double v2 = T[6] * xd + T[7] * yd + T[8];
      if (!(v2 > 0)) return;
      xt = v0 / v2;
      yt = v1 / v2;
    }
    const double u = fx * xt + cx, v = fy * yt + cy;
    if (!field.inside(u, v)) return;
    uv[0] = u;
    uv[1] = v;
  }

  // distorted-normalised target of a pixel (K and tilt inverted); NaN if behind the tilt plane
  // or outside the field
  inline void target(const double* uv, double& xt, double& yt) const {
    if (!field.inside(uv[0], uv[1])) {
      xt = yt = kNaN;
      return;
    }
    xt = (uv[0] - cx) / fx;
    yt = (uv[1] - cy) / fy;
    if (tilted) {
      const double w0 = Tinv[0] * xt + Tinv[1] * yt + Tinv[2];
      const double w1 = Tinv[3] * xt + Tinv[4] * yt + Tinv[5];
      const double w2 = Tinv[6] * xt + Tinv[7] * yt + Tinv[8];
      const double w2p = w2 > 0 ? w2 : kNaN;
      xt = w0 / w2p;
      yt = w1 / w2p;
    }
  }

  // radial inverse for a batch whose largest distorted radius is top
  RadialInverse radial_inverse(double top) const { return RadialInverse(radial, s_max, top); }

  // B pixels (uv: B x 2) -> B Plücker lines (L: B x 6), NaN outside the valid domain
  template <int B>
  inline void backproject_block(const double* uv, const RadialInverse& ri, double* L) const {
    double tx[B], ty[B], x[B], y[B];
    bool ok[B];
    for (int l = 0; l < B; ++l) target(uv + 2 * l, tx[l], ty[l]);
    newton_undistort_block<B>(dist, s_max, ri, tx, ty, x, y, ok);
    for (int l = 0; l < B; ++l) {
      double* o = L + 6 * l;
      if (!ok[l]) {
        o[0] = o[1] = o[2] = o[3] = o[4] = o[5] = kNaN;
        continue;
      }
      const double n = std::sqrt(x[l] * x[l] + y[l] * y[l] + 1.0);
      o[0] = x[l] / n;
      o[1] = y[l] / n;
      o[2] = 1.0 / n;
      o[3] = o[4] = o[5] = 0.0;
    }
  }

  // unit direction of a pixel; false (NaN) outside the valid domain
  inline bool unproject(const double* uv, const RadialInverse& ri, double* d) const {
    double xt, yt, x, y;
    target(uv, xt, yt);
    if (!newton_undistort(dist, s_max, &ri, xt, yt, x, y)) {
      d[0] = d[1] = d[2] = kNaN;
      return false;
    }
    const double n = std::sqrt(x * x + y * y + 1.0);
    d[0] = x / n;
    d[1] = y / n;
    d[2] = 1.0 / n;
    return true;
  }
};

// ------------------------------------------------------------------------------------------
// Kannala–Brandt (OpenCV fisheye)
// ------------------------------------------------------------------------------------------
struct KannalaBrandtCamera {
  double fx, fy, cx, cy, k[4];
  double theta_max = M_PI, td_max = kInf;
  Field field;

  template <class T = double>
  RAYCAL_CENTRAL_INLINE void poly(T th, T& td, T& dtd) const {
    const T t2 = th * th;
    const T D = 1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])));
    dtd = 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])));
    td = th * D;
  }

  // the ray of an undistorted angle th for the normalised pixel (mx, my) at radius td
  inline bool ray(double th, double mx, double my, double td, double* d) const {
    if (!std::isfinite(th)) {
      d[0] = d[1] = d[2] = kNaN;
      return false;
    }
    const double s = td > 0 ? std::sin(th) / td : 1.0;
    const double D0 = s * mx, D1 = s * my, D2 = std::cos(th);
    const double n = std::sqrt(D0 * D0 + D1 * D1 + D2 * D2);
    d[0] = D0 / n;
    d[1] = D1 / n;
    d[2] = D2 / n;
    return true;
  }

  // 8 pixels -> 8 Plücker lines; the θ iterations of solve_theta in lockstep
  void backproject_block8(const double* uv, double* L) const;

  // c: fx fy cx cy k1 k2 k3 k4; theta_max < 0: compute it (first root of dθ_d/dθ, or π)
  static KannalaBrandtCamera make(const double* c, double theta_max = -1.0) {
    KannalaBrandtCamera m;
    m.fx = c[0]; m.fy = c[1]; m.cx = c[2]; m.cy = c[3];
    for (int i = 0; i < 4; ++i) m.k[i] = c[4 + i];
    if (theta_max < 0) {
      const double q[5] = {1.0, 3 * m.k[0], 5 * m.k[1], 7 * m.k[2], 9 * m.k[3]};
      theta_max = std::min(std::sqrt(smallest_positive_root(q, 5)), M_PI);
    }
    m.theta_max = theta_max;
    double dtd;
    m.poly(theta_max, m.td_max, dtd);
    return m;
  }

  inline void project(const double* P, double* uv) const {
    const double X = P[0], Y = P[1], Z = P[2];
    uv[0] = uv[1] = kNaN;
    const double r2 = X * X + Y * Y;
    const double r = std::sqrt(r2);
    const double rho2 = r2 + Z * Z;
    const double theta = std::atan2(r, Z);
    if (!(theta < theta_max && rho2 > 0 && (r > 0 || Z > 0))) return;
    double td, dtd;
    poly(theta, td, dtd);
    const bool small = (r <= 1e-9 * std::sqrt(rho2)) && (Z > 0);
    const double g = small ? 1.0 / Z : td / r;
    const double u = fx * g * X + cx, v = fy * g * Y + cy;
    if (!field.inside(u, v)) return;
    uv[0] = u;
    uv[1] = v;
  }

  // θ with θ_d(θ) = t in [0, θ_max); NaN where none exists
  inline double solve_theta(double t) const {
    if (!(std::isfinite(t) && t >= 0 && t < td_max * (1 - 1e-12))) return kNaN;
    double lo = 0.0, hi = theta_max, th = std::min(std::max(t, 0.0), theta_max);
    for (int i = 0; i < 100; ++i) {
      double f, df;
      poly(th, f, df);
      f -= t;
      if (f < 0) lo = th;
      if (f > 0) hi = th;
      double tn = th - f / df;
      if (!(tn > lo && tn < hi) || !std::isfinite(tn)) tn = 0.5 * (lo + hi);
      // the reference's 1e-16 (1 + θ) is below one ulp for θ > 1, where Newton then ends in a
      // last-ulp cycle that runs to the iteration limit; a few ulps stop at the same root
      const bool done = std::abs(tn - th) <= 1e-16 * (1 + th) + 8.9e-16 * th;
      th = tn;
      if (done) break;
    }
    double f, df;
    poly(th, f, df);
    return std::abs(f - t) <= 1e-13 * (1 + t) ? th : kNaN;
  }

  inline bool unproject(const double* uv, double* d) const {
    const bool in = field.inside(uv[0], uv[1]);
    const double mx = in ? (uv[0] - cx) / fx : kNaN, my = in ? (uv[1] - cy) / fy : kNaN;
    const double td = hyp(mx, my);
    return ray(solve_theta(td), mx, my, td, d);
  }
};


// KannalaBrandtCamera::backproject_block8: solve_theta on 8 lanes in lockstep (vector types where
// available, as newton_undistort_block), identical arithmetic element by element.
template <class V, class M, int W>
RAYCAL_CENTRAL_INLINE void kb_theta_vec(const KannalaBrandtCamera& c, const double* t_, double* th_) {
  V t, th, lo = {}, hi;
  M act;
  for (int l = 0; l < W; ++l) {
    t[l] = t_[l];
    const bool ok = std::isfinite(t[l]) && t[l] >= 0 && t[l] < c.td_max * (1 - 1e-12);
    act[l] = ok ? -1 : 0;
    th[l] = std::min(std::max(ok ? t[l] : 0.0, 0.0), c.theta_max);
    hi[l] = c.theta_max;
  }
  const M ok = act;
  // a few lockstep rounds; a lane still iterating after them (slow bracketing, or a last-ulp
  // oscillation that runs to the iteration limit) is re-solved alone by solve_theta
  for (int i = 0; i < 12; ++i) {
    long long any = 0;
    for (int l = 0; l < W; ++l) any |= act[l];
    if (!any) break;
    V f, df;
    c.poly<V>(th, f, df);
    f -= t;
    lo = (act & (f < 0)) ? th : lo;
    hi = (act & (f > 0)) ? th : hi;
    V tn = th - f / df;
    tn = ((tn > lo) & (tn < hi)) ? tn : 0.5 * (lo + hi);
    V d = tn - th;
    d = (d < 0) ? -d : d;
    const M done = d <= 1e-16 * (1 + th) + 8.9e-16 * th;
    th = act ? tn : th;
    act = act & ~done;
  }
  V f, df;
  c.poly<V>(th, f, df);
  V e = f - t;
  e = (e < 0) ? -e : e;
  for (int l = 0; l < W; ++l)
    th_[l] = act[l] ? c.solve_theta(t[l]) : (ok[l] && e[l] <= 1e-13 * (1 + t[l])) ? th[l] : kNaN;
}

#ifdef RAYCAL_CENTRAL_VECTOR
#define RAYCAL_KB_KERNEL(NAME, TARGET, W)                                                          \
  __attribute__((target(TARGET))) inline void NAME(const KannalaBrandtCamera& c, const double* t, \
                                                   double* th) {                                  \
    for (int g = 0; g < 8; g += W)                                                                \
      kb_theta_vec<Lanes<W>::D, Lanes<W>::M, W>(c, t + g, th + g);                                \
  }
RAYCAL_KB_KERNEL(kb_theta8_sse2, "sse2,no-fma", 2)
RAYCAL_KB_KERNEL(kb_theta8_avx2, "avx2,no-fma", 4)
#undef RAYCAL_KB_KERNEL
#endif

inline void KannalaBrandtCamera::backproject_block8(const double* uv, double* L) const {
  double mx[8], my[8], td[8], th[8];
  for (int l = 0; l < 8; ++l) {
    const bool in = field.inside(uv[2 * l], uv[2 * l + 1]);
    mx[l] = in ? (uv[2 * l] - cx) / fx : kNaN;
    my[l] = in ? (uv[2 * l + 1] - cy) / fy : kNaN;
    td[l] = hyp(mx[l], my[l]);
  }
#ifdef RAYCAL_CENTRAL_VECTOR
  const int isa = vector_isa();
  if (isa >= 1) kb_theta8_avx2(*this, td, th);
  else kb_theta8_sse2(*this, td, th);
#else
  for (int l = 0; l < 8; ++l) th[l] = solve_theta(td[l]);
#endif
  for (int l = 0; l < 8; ++l) {
    double* o = L + 6 * l;
    const bool ok = ray(th[l], mx[l], my[l], td[l], o);
    o[3] = o[4] = o[5] = ok ? 0.0 : kNaN;
  }
}

// ------------------------------------------------------------------------------------------
// Mei unified model (OpenCV omnidir)
// ------------------------------------------------------------------------------------------
struct MeiCamera {
  double xi, fx, fy, sk, cx, cy;
  BrownDistortion dist;
  double radial[6];
  double s_max = kInf, w = 0.0;
  Field field;

  // c: xi fx fy s cx cy k1 k2 p1 p2
  static MeiCamera make(const double* c) {
    MeiCamera m;
    m.xi = c[0]; m.fx = c[1]; m.fy = c[2]; m.sk = c[3]; m.cx = c[4]; m.cy = c[5];
    const double d12[12] = {c[6], c[7], c[8], c[9], 0, 0, 0, 0, 0, 0, 0, 0};
    m.dist = BrownDistortion::from12(d12);
    const double rk[6] = {c[6], c[7], 0, 0, 0, 0};
    std::copy(rk, rk + 6, m.radial);
    const double s_dist = radial_limit_s(m.radial);
    const double s_xi = m.xi > 1 ? 1.0 / (m.xi * m.xi - 1.0) : kInf;
    m.s_max = std::min(s_dist, s_xi);
    m.w = m.xi > 0 ? std::min(m.xi, 1.0 / m.xi) : 0.0;
    return m;
  }

  inline void project(const double* P, double* uv) const {
    const double X = P[0], Y = P[1], Z = P[2];
    uv[0] = uv[1] = kNaN;
    const double rho = std::sqrt(X * X + Y * Y + Z * Z);
    const double den = Z + xi * rho;
    const double mx = X / den, my = Y / den;
    if (!(den > 0 && Z > -w * rho && mx * mx + my * my < s_max)) return;
    double xd, yd, J[4];
    dist.apply(mx, my, xd, yd, J);
    if (!(J[0] * J[3] - J[1] * J[2] > 0)) return;
    const double u = fx * xd + sk * yd + cx, v = fy * yd + cy;
    if (!field.inside(u, v)) return;
    uv[0] = u;
    uv[1] = v;
  }

  inline void target(const double* uv, double& xd, double& yd) const {
    if (!field.inside(uv[0], uv[1])) {
      xd = yd = kNaN;
      return;
    }
    yd = (uv[1] - cy) / fy;
    xd = (uv[0] - cx - sk * yd) / fx;
  }

  RadialInverse radial_inverse(double top) const { return RadialInverse(radial, s_max, top); }

  template <int B>
  inline void backproject_block(const double* uv, const RadialInverse& ri, double* L) const {
    double tx[B], ty[B], x[B], y[B];
    bool ok[B];
    for (int l = 0; l < B; ++l) target(uv + 2 * l, tx[l], ty[l]);
    newton_undistort_block<B>(dist, s_max, ri, tx, ty, x, y, ok);
    for (int l = 0; l < B; ++l) {
      double* o = L + 6 * l;
      const bool good = ok[l] && lift(x[l], y[l], o);
      if (!good) o[0] = o[1] = o[2] = kNaN;
      o[3] = o[4] = o[5] = good ? 0.0 : kNaN;
    }
  }

  // undistorted m -> unit ray on the sphere; false outside the valid domain
  inline bool lift(double x, double y, double* d) const {
    const double r2 = x * x + y * y;
    const double disc = 1.0 + (1.0 - xi * xi) * r2;
    if (!(disc >= 0)) return false;
    const double fac = (xi + std::sqrt(disc)) / (1.0 + r2);
    const double D0 = fac * x, D1 = fac * y, D2 = fac - xi;
    if (!(D2 > -w + 1e-12)) return false;
    const double n = std::sqrt(D0 * D0 + D1 * D1 + D2 * D2);
    d[0] = D0 / n;
    d[1] = D1 / n;
    d[2] = D2 / n;
    return true;
  }

  inline bool unproject(const double* uv, const RadialInverse& ri, double* d) const {
    double xd, yd, x, y;
    target(uv, xd, yd);
    d[0] = d[1] = d[2] = kNaN;
    if (!newton_undistort(dist, s_max, &ri, xd, yd, x, y)) return false;
    const double r2 = x * x + y * y;
    const double disc = 1.0 + (1.0 - xi * xi) * r2;
    if (!(disc >= 0)) return false;
    const double fac = (xi + std::sqrt(disc)) / (1.0 + r2);
    const double D0 = fac * x, D1 = fac * y, D2 = fac - xi;
    if (!(D2 > -w + 1e-12)) return false;
    const double n = std::sqrt(D0 * D0 + D1 * D1 + D2 * D2);
    d[0] = D0 / n;
    d[1] = D1 / n;
    d[2] = D2 / n;
    return true;
  }
};

}  // namespace central
}  // namespace raycal
