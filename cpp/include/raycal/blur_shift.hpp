// The blur x curvature correction of the chessboard detector, compiled: the board lines'
// directions and curvature vectors at every corner (raycal.detect.chessboard._line_geometry) and
// the shift sigma^2 kappa / 2 of the symmetric centre (raycal.detect.refine.blur_curvature_shift),
// one call for a grid. The arithmetic follows the NumPy reference operation for operation (no
// FMA: this header is compiled for the baseline instruction set); libm's sin/cos/acos/erf and the
// 2x2 solve may differ from NumPy's / SciPy's / LAPACK's in the last bit, so the shift agrees to
// round-off (tests/test_detect_fast.py).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

namespace raycal {
namespace blurshift {

// cubic B-spline weights and derivatives at fraction f (refine.py's _bspline_w: divisions by 6)
inline void bspline_w(double f, double* w, double* d) {
  const double g = 1.0 - f, f2 = f * f, f3 = f2 * f;
  w[0] = g * g * g / 6.0;
  w[1] = 0.5 * f3 - f2 + 2.0 / 3.0;
  w[2] = -0.5 * f3 + 0.5 * f2 + 0.5 * f + 1.0 / 6.0;
  w[3] = f3 / 6.0;
  d[0] = -0.5 * g * g;
  d[1] = 1.5 * f2 - 2.0 * f;
  d[2] = -1.5 * f2 + f + 0.5;
  d[3] = 0.5 * f2;
}

inline int64_t tap_origin(double x, int64_t n) {
  int64_t i = (int64_t)std::floor(x);
  return std::min<int64_t>(std::max<int64_t>(i, 1), n - 3);
}

// sum_j b[j] * sum_i a[i] * p[j][i] over the 4x4 taps at (x0 - 1, y0 - 1)
inline double taps(const double* img, int64_t w, int64_t x0, int64_t y0, const double* a, const double* b) {
  double s = 0;
  for (int j = 0; j < 4; ++j) {
    const double* p = img + (y0 + j - 1) * w + (x0 - 1);
    const double r = a[0] * p[0] + a[1] * p[1] + a[2] * p[2] + a[3] * p[3];
    s = s + b[j] * r;
  }
  return s;
}

// the spline's value at (x, y) (refine._sample, bspline, not interior)
inline double spline_value(const double* img, int64_t h, int64_t w, double x, double y) {
  const int64_t x0 = tap_origin(x, w), y0 = tap_origin(y, h);
  double wx[4], dx[4], wy[4], dy[4];
  bspline_w(x - (double)x0, wx, dx);
  bspline_w(y - (double)y0, wy, dy);
  double v = 0;
  for (int j = 0; j < 4; ++j) {
    const double* p = img + (y0 + j - 1) * w + (x0 - 1);
    const double r = wx[0] * p[0] + wx[1] * p[1] + wx[2] * p[2] + wx[3] * p[3];
    v = j == 0 ? wy[0] * r : v + wy[j] * r;
  }
  return v;
}

// curvature vector kappa n at b of the circle through a, b, c (chessboard._curvature_vector)
inline void curvature_vector(const double* a, const double* b, const double* c, double* kn) {
  const double ab0 = a[0] - b[0], ab1 = a[1] - b[1], cb0 = c[0] - b[0], cb1 = c[1] - b[1];
  const double den = 2.0 * (ab0 * cb1 - ab1 * cb0);
  const double aa = ab0 * ab0 + ab1 * ab1, cc = cb0 * cb0 + cb1 * cb1;
  if (!(std::fabs(den) > 0)) { kn[0] = kn[1] = 0.0; return; }     // collinear or missing: straight
  const double u0 = (cb1 * aa - ab1 * cc) / den, u1 = (ab0 * cc - cb0 * aa) / den;
  const double uu = u0 * u0 + u1 * u1;
  kn[0] = u0 / uu;
  kn[1] = u1 / uu;
}

// directions t (rows, cols, 2 lines, 2) and curvature vectors kn of the row (line 0) and column
// (line 1) lines at every corner of grid g (rows, cols, 2; NaN where a corner is missing)
inline void line_geometry(const double* g, int64_t rows, int64_t cols, double* t, double* kn) {
  const double nan = std::numeric_limits<double>::quiet_NaN();
  for (int64_t i = 0; i < rows * cols * 4; ++i) t[i] = kn[i] = nan;
  for (int line = 0; line < 2; ++line) {
    // along the line: n points per line, nl lines; P(l, k) the k-th point of line l
    const int64_t nl = line == 0 ? rows : cols, n = line == 0 ? cols : rows;
    if (n < 3) continue;
    for (int64_t l = 0; l < nl; ++l) {
      auto idx = [&](int64_t k) { return line == 0 ? l * cols + k : k * cols + l; };
      auto P = [&](int64_t k) { return g + 2 * idx(k); };
      for (int64_t k = 0; k < n; ++k) {
        const int64_t ka = k == 0 ? 0 : (k == n - 1 ? n - 2 : k - 1);
        const int64_t kb = k == 0 ? 1 : (k == n - 1 ? n - 1 : k + 1);
        double d0 = P(kb)[0] - P(ka)[0], d1 = P(kb)[1] - P(ka)[1];
        const double nr = std::sqrt(d0 * d0 + d1 * d1);
        double* tt = t + 4 * idx(k) + 2 * line;
        tt[0] = d0 / nr;
        tt[1] = d1 / nr;
        const int64_t km = k == 0 ? 1 : (k == n - 1 ? n - 2 : k);    // border: the inner neighbour's
        curvature_vector(P(km - 1), P(km), P(km + 1), kn + 4 * idx(k) + 2 * line);
      }
    }
  }
}

// shift d (2) and blur variance s2 of one corner c with line directions t (2x2: t1, t2),
// curvature vectors kn (2x2) and window radius rad (refine.blur_curvature_shift)
inline void corner_shift(const double* img, int64_t h, int64_t w, const double* c, const double* t,
                         const double* kn, double rad, double* d, double* s2) {
  const double nan = std::numeric_limits<double>::quiet_NaN();
  d[0] = d[1] = 0.0;
  *s2 = nan;
  const double rho = 0.6 * rad;
  for (int i = 0; i < 4; ++i)
    if (!std::isfinite(t[i]) || !std::isfinite(kn[i])) return;
  if (!std::isfinite(c[0]) || !std::isfinite(c[1])) return;
  if (!(c[0] - rho >= 3 && c[1] - rho >= 3 && c[0] + rho <= (double)w - 4 && c[1] + rho <= (double)h - 4))
    return;
  const double* t1 = t;
  const double* t2 = t + 2;
  const double sn = std::fabs(t1[0] * t2[1] - t1[1] * t2[0]);
  const double dot = std::fabs(t1[0] * t2[0] + t1[1] * t2[1]);
  const double half = 0.5 * std::acos(std::min(std::max(dot, 0.0), 1.0));
  const double bs[4][2] = {{t1[0] + t2[0], t1[1] + t2[1]}, {t1[0] - t2[0], t1[1] - t2[1]},
                           {-t1[0] - t2[0], -t1[1] - t2[1]}, {t2[0] - t1[0], t2[1] - t1[1]}};
  double vals[4];
  for (int k = 0; k < 4; ++k) {
    const double nb = std::sqrt(bs[k][0] * bs[k][0] + bs[k][1] * bs[k][1]);
    const double qx = c[0] + rho * bs[k][0] / nb, qy = c[1] + rho * bs[k][1] / nb;
    vals[k] = spline_value(img, h, w, qx, qy);
  }
  const double amp = 0.5 * std::fabs(vals[0] + vals[2] - vals[1] - vals[3]);
  // the spline's Hessian at the corner (refine._spline_hessian)
  const int64_t x0 = tap_origin(c[0], w), y0 = tap_origin(c[1], h);
  const double fx = c[0] - (double)x0, fy = c[1] - (double)y0;
  double wx[4], dx[4], wy[4], dy[4];
  bspline_w(fx, wx, dx);
  bspline_w(fy, wy, dy);
  const double ddx[4] = {1.0 - fx, 3.0 * fx - 2.0, 1.0 - 3.0 * fx, fx};
  const double ddy[4] = {1.0 - fy, 3.0 * fy - 2.0, 1.0 - 3.0 * fy, fy};
  const double hxx = taps(img, w, x0, y0, ddx, wy), hxy = taps(img, w, x0, y0, dx, dy),
               hyy = taps(img, w, x0, y0, wx, ddy);
  const double root = std::sqrt(std::max(-(hxx * hyy - hxy * hxy), 1e-300));
  const double pr = 3.141592653589793 * root;      // numpy.pi
  double var = amp * sn / pr;
  const double sh = std::sin(half), ch = std::cos(half);
  for (int it = 0; it < 3; ++it) {
    const double sd = std::sqrt(std::max(var, 1e-6)) * std::sqrt(2.0);
    const double e1 = std::erf(rho * sh / sd), e2 = std::erf(rho * ch / sd);
    const double e = 0.5 * (e1 * e1 + e2 * e2);
    var = amp / std::max(e, 1e-3) * sn / pr;
  }
  const bool ok = std::isfinite(var) && sn > 0.2 && var < (0.5 * rho) * (0.5 * rho);
  *s2 = ok ? var : nan;
  if (!ok) return;
  // unit normals n_i = (-t_i,y, t_i,x); n_i^T d = var kappa_i / 2
  const double a00 = -t1[1], a01 = t1[0], a10 = -t2[1], a11 = t2[0];
  const double r0 = 0.5 * var * (a00 * kn[0] + a01 * kn[1]);
  const double r1 = 0.5 * var * (a10 * kn[2] + a11 * kn[3]);
  // Gaussian elimination with partial pivoting (as LAPACK's getrf/getrs for 2x2)
  if (std::fabs(a10) > std::fabs(a00)) {
    const double l = a00 / a10, u11 = a01 - l * a11;
    const double y1 = r0 - l * r1;
    d[1] = y1 / u11;
    d[0] = (r1 - a11 * d[1]) / a10;
  } else {
    const double l = a10 / a00, u11 = a11 - l * a01;
    const double y1 = r1 - l * r0;
    d[1] = y1 / u11;
    d[0] = (r0 - a01 * d[1]) / a00;
  }
}

}  // namespace blurshift
}  // namespace raycal
