// Projection with Jacobians of the Brown family (not tilted) and Kannala–Brandt: pixel, its
// derivatives with respect to the camera-frame point (2 x 3) and to the model parameters
// (2 x n, the Python models' parameter order). The values and the valid domain are those of
// project() in central_models.hpp; the derivatives are those of the NumPy reference
// (src/raycal/models/brown.py, kannala_brandt.py), checked against finite differences in
// tests/test_native_jacobians.py. Invalid points give NaN in all three outputs.
#pragma once

#include <cmath>

#include "raycal/central_models.hpp"

namespace raycal {
namespace central {

inline void nan_fill(double* a, int n) {
  for (int i = 0; i < n; ++i) a[i] = kNaN;
}

// n_params = 4 + number of distortion coefficients (5, 8 or 12; tilted models are not covered).
// unrestricted: OpenCV's formula wherever it is defined (BrownModel.unrestricted, the
// estimation objective): no monotonic limit, no fold test, no field, no Z > 0 test; NaN only at
// Z = 0 and at a zero rational denominator. JP = nullptr: the pixel only (no Jacobians).
inline void brown_project_jac(const BrownCamera& cam, int n_params, const double* P, double* uv,
                              double* JP, double* Jt, bool unrestricted = false) {
  const double X = P[0], Y = P[1], Z = P[2];
  const double iz = 1.0 / Z;
  const double x = X * iz, y = Y * iz;
  const double s = x * x + y * y;
  const BrownDistortion& dd = cam.dist;
  bool ok = unrestricted ? (Z != 0 && 1.0 + s * (dd.k4 + s * (dd.k5 + s * dd.k6)) != 0)
                         : (Z > 0 && s < cam.s_max);
  double xd = kNaN, yd = kNaN, J[4];
  if (ok) {
    cam.dist.apply(x, y, xd, yd, J);
    if (!unrestricted) ok = J[0] * J[3] - J[1] * J[2] > 0;
  }
  const double u = cam.fx * xd + cam.cx, v = cam.fy * yd + cam.cy;
  if (!ok || (!unrestricted && !cam.field.inside(u, v))) {
    uv[0] = uv[1] = kNaN;
    if (JP) {
      nan_fill(JP, 6);
      nan_fill(Jt, 2 * n_params);
    }
    return;
  }
  uv[0] = u;
  uv[1] = v;
  if (!JP) return;
  const double fx = cam.fx, fy = cam.fy;
  // d(x, y)/dP = [[iz, 0, -x iz], [0, iz, -y iz]]
  JP[0] = fx * J[0] * iz;
  JP[1] = fx * J[1] * iz;
  JP[2] = -fx * (J[0] * x + J[1] * y) * iz;
  JP[3] = fy * J[2] * iz;
  JP[4] = fy * J[3] * iz;
  JP[5] = -fy * (J[2] * x + J[3] * y) * iz;
  double* J0 = Jt;
  double* J1 = Jt + n_params;
  for (int j = 0; j < n_params; ++j) J0[j] = J1[j] = 0.0;
  J0[0] = xd;
  J1[1] = yd;
  J0[2] = 1.0;
  J1[3] = 1.0;
  const BrownDistortion& d = cam.dist;
  const double N = 1.0 + s * (d.k1 + s * (d.k2 + s * d.k3));
  const double M = 1.0 + s * (d.k4 + s * (d.k5 + s * d.k6));
  const double s2 = s * s, s3 = s2 * s, xy = x * y;
  const int nd = n_params - 4;
  // coefficient order k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4; ∂R/∂k: s^j / M (numerator),
  // -N s^j / M² (denominator)
  double dR[12] = {s / M, s2 / M, 0.0, 0.0, s3 / M, -N * s / (M * M), -N * s2 / (M * M),
                   -N * s3 / (M * M), 0.0, 0.0, 0.0, 0.0};
  for (int j = 0; j < nd; ++j) {
    double a = x * dR[j], b = y * dR[j];
    switch (j) {
      case 2: a = 2.0 * xy; b = s + 2.0 * y * y; break;
      case 3: a = s + 2.0 * x * x; b = 2.0 * xy; break;
      case 8: a = s; b = 0.0; break;
      case 9: a = s2; b = 0.0; break;
      case 10: a = 0.0; b = s; break;
      case 11: a = 0.0; b = s2; break;
      default: break;
    }
    J0[4 + j] = fx * a;
    J1[4 + j] = fy * b;
  }
}

inline void kb_project_jac(const KannalaBrandtCamera& cam, const double* P, double* uv,
                           double* JP, double* Jt) {
  const double X = P[0], Y = P[1], Z = P[2];
  const double r2 = X * X + Y * Y;
  const double r = std::sqrt(r2);
  const double rho2 = r2 + Z * Z;
  const double theta = std::atan2(r, Z);
  double u = kNaN, v = kNaN, td = kNaN, dtd = kNaN, g = kNaN;
  const bool valid = theta < cam.theta_max && rho2 > 0 && (r > 0 || Z > 0);
  const bool small = (r <= 1e-9 * std::sqrt(rho2)) && (Z > 0);
  if (valid) {
    cam.poly(theta, td, dtd);
    g = small ? 1.0 / Z : td / r;
    u = cam.fx * g * X + cam.cx;
    v = cam.fy * g * Y + cam.cy;
  }
  if (!valid || !cam.field.inside(u, v)) {
    uv[0] = uv[1] = kNaN;
    nan_fill(JP, 6);
    nan_fill(Jt, 16);
    return;
  }
  uv[0] = u;
  uv[1] = v;
  const double fx = cam.fx, fy = cam.fy;
  // dg/dX = X c, dg/dY = Y c, c = (θ_d' Z/ρ² − θ_d/r) / r²  (limit (2k1 − 2/3)/Z³ on the axis)
  const double c = small ? (2 * cam.k[0] - 2.0 / 3.0) / (Z * Z * Z)
                         : (dtd * Z / rho2 - td / r) / r2;
  const double gz = -dtd / rho2;
  JP[0] = fx * (g + X * X * c);
  JP[1] = fx * (X * Y * c);
  JP[2] = fx * X * gz;
  JP[3] = fy * (Y * X * c);
  JP[4] = fy * (g + Y * Y * c);
  JP[5] = fy * Y * gz;
  double* J0 = Jt;
  double* J1 = Jt + 8;
  J0[0] = g * X; J0[1] = 0.0; J0[2] = 1.0; J0[3] = 0.0;
  J1[0] = 0.0; J1[1] = g * Y; J1[2] = 0.0; J1[3] = 1.0;
  // dg/dk_j = θ^(2j+1) / r  (→ θ^(2j)/Z on the axis)
  const double base = small ? 1.0 / Z : theta / r;
  const double t2 = theta * theta;
  double pw = t2;
  for (int j = 0; j < 4; ++j) {
    J0[4 + j] = fx * X * base * pw;
    J1[4 + j] = fy * Y * base * pw;
    pw *= t2;
  }
}

}  // namespace central
}  // namespace raycal
