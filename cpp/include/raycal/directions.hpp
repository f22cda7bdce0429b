// raycal direction vectors (camera-to-world, C2W) from pixels. Header-only, dependency-free C++17.
//
// * pinhole:   d = K^-1 [x, y, 1]
// * unified (Mei / extended omnidirectional, 001 Eq 3.39-3.43): with normalised image coordinates
//   (xn, yn) = ((x - x0)/a1x, (y - y0)/a1y) and a2 = xi the sphere-to-virtual-pinhole offset,
//     r2 = xn^2 + yn^2,  Zs = (C1 r2 + sqrt(C2 r2 + 1)) / (C3 r2 + 1),
//     C1 = -a2, C2 = 1 - a2^2, C3 = 1   (Eq 3.42 with a1 = 1),
//     Xs = xn (a2 + Zs),  Ys = yn (a2 + Zs)        (inverse of x_p = a1 Xs / (a2 + Zs), Eq 3.39)
//   (Xs, Ys, Zs) is the unit-sphere point, i.e. the unit direction.
// * square-root-free (001 Eq 3.46-3.47): the special case C2 = 0, i.e. a2 = 1, valid inside a
//   180 deg field of view: Zs = (1 - r2)/(1 + r2), Xs = 2 xn/(1 + r2), Ys = 2 yn/(1 + r2); one
//   division, no square root. (Eq 3.47 prints the same point scaled by R_s; the direction is the
//   same.)
// * tables: a pixel is first undistorted with D2U free-function tables (ff_tables.hpp), then
//   normalised and mapped by one of the above.
#pragma once
#include <cmath>
#include <cstddef>

#include "raycal/ff_tables.hpp"

namespace raycal {
namespace c2w {

struct Intrinsics {  // pixel -> normalised coordinates
  double fx = 1, fy = 1, cx = 0, cy = 0, skew = 0;
  inline void normalise(double x, double y, double& xn, double& yn) const {
    yn = (y - cy) / fy;
    xn = (x - cx - skew * yn) / fx;
  }
};

inline void pinhole(double xn, double yn, double* d) {
  const double s = 1.0 / std::sqrt(xn * xn + yn * yn + 1.0);
  d[0] = xn * s; d[1] = yn * s; d[2] = s;
}

// Eq 3.43: unit direction of the unified (Mei / extended omni) model; NaN outside its domain.
inline void unified(double xn, double yn, double xi, double* d) {
  const double r2 = xn * xn + yn * yn;
  const double disc = 1.0 + (1.0 - xi * xi) * r2;
  if (disc < 0.0) { d[0] = d[1] = d[2] = NAN; return; }
  const double zs = (-xi * r2 + std::sqrt(disc)) / (r2 + 1.0);
  const double k = xi + zs;
  d[0] = xn * k; d[1] = yn * k; d[2] = zs;
}

// Eq 3.47: square-root-free C2W (a2 = 1); returns the unit direction without any sqrt.
inline void sqrt_free(double xn, double yn, double* d) {
  const double r2 = xn * xn + yn * yn;
  const double inv = 1.0 / (1.0 + r2);
  d[0] = 2.0 * xn * inv; d[1] = 2.0 * yn * inv; d[2] = (1.0 - r2) * inv;
}

enum class Kind { Pinhole = 0, Unified = 1, SqrtFree = 2 };

// Directions for count pixels xy[2j], xy[2j+1] -> d[3j..3j+2]; optional D2U tables first.
inline void directions(const double* xy, double* d, size_t count, const Intrinsics& K, Kind kind,
                       double xi = 0.0, const ff::Tables* d2u = nullptr) {
  for (size_t j = 0; j < count; ++j) {
    double x = xy[2 * j], y = xy[2 * j + 1];
    if (d2u) { double ox, oy; ff::eval_point(*d2u, x, y, ox, oy); x += ox; y += oy; }
    double xn, yn;
    K.normalise(x, y, xn, yn);
    double* o = d + 3 * j;
    switch (kind) {
      case Kind::Pinhole: pinhole(xn, yn, o); break;
      case Kind::Unified: unified(xn, yn, xi, o); break;
      case Kind::SqrtFree: sqrt_free(xn, yn, o); break;
    }
  }
}

}  // namespace c2w
}  // namespace raycal
