// Reprojection residuals of object points in per-view poses, with their Jacobians, in one pass:
// the calibration problem's evaluation (src/raycal/calibrate/problem.py ReprojectionProblem and
// warp.py WarpProblem) fused with the projection kernels of central_jacobians.hpp.
//
// Per point k of view b (pose L_b = [r | t], X_cam = R(r) X' + t, X' = X + B_k w the warped
// object point when a board warp is estimated):
//   e = q − π(X_cam; θ),  ∂e/∂θ = −J_θ,  ∂e/∂r = J_P [R X']× J_l(r),  ∂e/∂t = −J_P,
//   ∂e/∂w = −J_P R B_k
// with R = I + a K + b K², J_l = I + b K + c K² (K = [r]×, a = sin θ/θ, b = (1 − cos θ)/θ²,
// c = (θ − sin θ)/θ³, the series of src/raycal/geometry/so3.py below θ = 1e-4). Invalid points
// (outside the model's domain, or where the formula is undefined) give NaN in the residual and
// in every Jacobian entry the NumPy reference gives NaN.
#pragma once

#include <cmath>

#include "raycal/central_jacobians.hpp"

namespace raycal {
namespace central {

struct PoseRotation {
  double R[9];
  double Jl[9];
};

inline PoseRotation pose_rotation(const double* r) {
  const double th = std::sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
  double a, b, c;
  if (th < 1e-4) {
    const double t2 = th * th;
    a = 1 - t2 / 6 + t2 * t2 / 120;
    b = 0.5 - t2 / 24 + t2 * t2 / 720;
    c = 1.0 / 6 - t2 / 120 + t2 * t2 / 5040;
  } else {
    a = std::sin(th) / th;
    b = (1 - std::cos(th)) / (th * th);
    c = (th - std::sin(th)) / (th * th * th);
  }
  const double K[9] = {0, -r[2], r[1], r[2], 0, -r[0], -r[1], r[0], 0};
  double K2[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      double s = 0;
      for (int l = 0; l < 3; ++l) s += K[3 * i + l] * K[3 * l + j];
      K2[3 * i + j] = s;
    }
  PoseRotation out;
  for (int i = 0; i < 9; ++i) {
    const double I = (i % 4 == 0) ? 1.0 : 0.0;
    out.R[i] = I + a * K[i] + b * K2[i];
    out.Jl[i] = I + b * K[i] + c * K2[i];
  }
  return out;
}

// One point: Xo the (warped) object point, rot/t its view's pose, q the observation.
// proj(P, uv, JP, Jt) projects with Jacobians (JP 2x3, Jt 2xnp row-major). Writes r (2),
// and if Jg != nullptr: Jg (2 x ng, model columns 0..np-1; the caller fills the warp columns
// from JPR), Jl (2 x 6), JPR (2 x 3: J_P R).
template <class Proj>
inline void reproject_point(const Proj& proj, int np, int ng, const PoseRotation& rot,
                            const double* t, const double* Xo, const double* q, double* r,
                            double* Jg, double* Jl, double* JPR) {
  const double* R = rot.R;
  const double Y[3] = {R[0] * Xo[0] + R[1] * Xo[1] + R[2] * Xo[2],
                       R[3] * Xo[0] + R[4] * Xo[1] + R[5] * Xo[2],
                       R[6] * Xo[0] + R[7] * Xo[1] + R[8] * Xo[2]};
  const double P[3] = {Y[0] + t[0], Y[1] + t[1], Y[2] + t[2]};
  double uv[2], JP[6], Jt[2 * 24];
  proj(P, uv, JP, Jt);
  r[0] = q[0] - uv[0];
  r[1] = q[1] - uv[1];
  if (!Jg) return;
  for (int i = 0; i < 2; ++i) {
    for (int j = 0; j < np; ++j) Jg[i * ng + j] = -Jt[i * np + j];
    for (int j = np; j < ng; ++j) Jg[i * ng + j] = 0.0;
  }
  // JR = -[Y]x Jl(r);  ∂e/∂r = -JP JR
  const double S[9] = {0, -Y[2], Y[1], Y[2], 0, -Y[0], -Y[1], Y[0], 0};
  double JR[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      double s = 0;
      for (int l = 0; l < 3; ++l) s += S[3 * i + l] * rot.Jl[3 * l + j];
      JR[3 * i + j] = -s;
    }
  for (int i = 0; i < 2; ++i) {
    for (int j = 0; j < 3; ++j) {
      double s = 0, u = 0;
      for (int l = 0; l < 3; ++l) {
        s += JP[3 * i + l] * JR[3 * l + j];
        u += JP[3 * i + l] * R[3 * l + j];
      }
      Jl[6 * i + j] = -s;
      Jl[6 * i + 3 + j] = -JP[3 * i + j];
      JPR[3 * i + j] = u;
    }
  }
}

}  // namespace central
}  // namespace raycal
