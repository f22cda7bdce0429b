// raycal C++ core: back and forward projection of the Plücker B-spline surface camera
// (000 ch. 4). Header-only, dependency-free C++17. Python reference: src/raycal/models/surface.py.
//
// Back projection: L' = S(u, v) (a 6-vector), then the nearest valid line (metric correction,
// below) and Euclidean normalisation.
//
// Metric constraint correction (the minimum-norm change of [d, m/rho] that satisfies d.m = 0):
//   m~ = m / rho,  c = d.m~,  S = |d|^2 + |m~|^2,  q = sqrt(S^2 - 4c^2),  lambda = 2c / (S + q)
//   a = d - lambda m~,  b = m~ - lambda d,  L = [a / |a|, rho b / |a|].
// (Lagrange conditions of min |dd|^2 + |dm~|^2 s.t. (d+dd).(m~+dm~) = 0; smooth, identity on valid
// lines, and well defined for m -> 0, unlike the symmetric rotation of (2.1.6)-(2.1.7).)
//
// Forward projection of X: find (u, v) with X on the line L(u, v), i.e. the residual
//   r(u, v) = X x d - m = 0     (the first three rows of the dual matrix (2.1.8) times [X; 1],
//                                the reduced cost (4.3.8); |r| is the point-line distance)
// by damped Gauss-Newton (Levenberg-Marquardt) on (u, v) in [0, 1]^2 with the exact Jacobian
// dr/d(u,v) = [S(X), -I] dL/dL' [S_u, S_v]. Start values come from a precomputed inverse grid:
// the direction of X seen from the caustic centre C, mapped to the plane by the azimuthal
// equidistant projection about the model's mean viewing axis, indexes a G x G table of up to K
// (u, v) seeds (more than one where the camera is not injective). A solution is accepted when
// |r| / |X - F| < tol_angle (F the foot point) and the ray points towards X,
// (X - F).d > 0 (the wrong-direction guard, 000 L2148). Distinct accepted solutions are counted.
#pragma once
#include <cmath>
#include <limits>

#include "raycal/bspline.hpp"

namespace raycal {
namespace surface {

// Nearest valid, Euclidean-normalised line to L (see header). J (6x6 row-major) = dout/dL if
// non-null. Returns false where undefined (|a| = 0 or q imaginary).
inline bool correct(const double* L, double rho, double* out, double* J) {
  const double d[3] = {L[0], L[1], L[2]};
  const double mt[3] = {L[3] / rho, L[4] / rho, L[5] / rho};
  const double c = d[0] * mt[0] + d[1] * mt[1] + d[2] * mt[2];
  const double S = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + mt[0] * mt[0] + mt[1] * mt[1] + mt[2] * mt[2];
  const double q2 = S * S - 4.0 * c * c;
  if (!(q2 >= 0.0) || !(S > 0.0)) return false;
  const double q = std::sqrt(q2);
  const double lam = 2.0 * c / (S + q);
  double a[3], b[3];
  for (int k = 0; k < 3; ++k) { a[k] = d[k] - lam * mt[k]; b[k] = mt[k] - lam * d[k]; }
  const double n = std::sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
  if (!(n > 0.0)) return false;
  for (int k = 0; k < 3; ++k) { out[k] = a[k] / n; out[3 + k] = rho * b[k] / n; }
  if (!J) return true;
  if (!(q > 0.0)) return false;
  const double sq = S + q;
  const double lc = 2.0 / sq + 8.0 * c * c / (sq * sq * q);
  const double lS = -2.0 * c / (sq * sq) * (1.0 + S / q);
  double gd[3], gm[3];  // dlambda/dd, dlambda/dm~
  for (int k = 0; k < 3; ++k) { gd[k] = lc * mt[k] + 2.0 * lS * d[k]; gm[k] = lc * d[k] + 2.0 * lS * mt[k]; }
  // da/dx and db/dx for x = [d, m~] (3x6 each)
  double Da[3][6], Db[3][6];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      const double e = (i == j) ? 1.0 : 0.0;
      Da[i][j] = e - mt[i] * gd[j];
      Da[i][3 + j] = -mt[i] * gm[j] - lam * e;
      Db[i][j] = -d[i] * gd[j] - lam * e;
      Db[i][3 + j] = e - d[i] * gm[j];
    }
  const double ah[3] = {a[0] / n, a[1] / n, a[2] / n};
  for (int j = 0; j < 6; ++j) {
    const double scale = (j < 3) ? 1.0 : 1.0 / rho;  // dm~/dm
    const double adot = ah[0] * Da[0][j] + ah[1] * Da[1][j] + ah[2] * Da[2][j];
    for (int i = 0; i < 3; ++i) {
      J[i * 6 + j] = (Da[i][j] - ah[i] * adot) / n * scale;
      J[(3 + i) * 6 + j] = rho * (Db[i][j] / n - b[i] * adot / (n * n)) * scale;
    }
  }
  return true;
}

struct SeedTable {
  double R[9];        // rows: the table frame's axes in camera coordinates (z = viewing axis)
  double C[3];        // caustic centre
  double w0[2];       // lower corner of the table in w
  double dw;          // cell size (rad)
  int G;              // G x G cells
  int K;              // seeds per cell
  const double* seeds;  // (G, G, K, 8): u, v, w_x, w_y, d(u,v)/dw (2x2 row-major); NaN = unused
};

struct Options {
  int max_iter = 40;
  double tol_step = 1e-13;     // in (u, v)
  double tol_angle = 1e-9;     // |r| / |X - F|, radians
  double dedup = 1e-7;         // distinct solutions differ by more than this in (u, v)
  int fallback = 6;            // n x n coarse multi-start when no seed succeeds (0 = off)
};

// Line and its (u, v) Jacobian: L (6), JL (6x2 row-major) = dL/d(u, v).
inline bool line_and_jac(const bspline::Surface& s, double rho, double u, double v, double* L, double* JL) {
  double ev[18], Jc[36];
  bspline::eval_t<6>(s, u, v, JL ? 1 : 0, ev);
  if (!correct(ev, rho, L, JL ? Jc : nullptr)) return false;
  if (JL) {
    for (int i = 0; i < 6; ++i) {
      double su = 0.0, sv = 0.0;
      for (int k = 0; k < 6; ++k) { su += Jc[i * 6 + k] * ev[6 + k]; sv += Jc[i * 6 + k] * ev[12 + k]; }
      JL[i * 2] = su; JL[i * 2 + 1] = sv;
    }
  }
  return true;
}

inline void residual(const double* X, const double* L, double* r) {
  // X x d - m
  r[0] = X[1] * L[2] - X[2] * L[1] - L[3];
  r[1] = X[2] * L[0] - X[0] * L[2] - L[4];
  r[2] = X[0] * L[1] - X[1] * L[0] - L[5];
}

// Damped Gauss-Newton from (u, v); returns true if an accepted solution was found.
inline bool solve_from(const bspline::Surface& s, double rho, const double* X, double& u, double& v,
                       const Options& o, int max_iter, double* rel_out) {
  double L[6], JL[12], r[3];
  if (!line_and_jac(s, rho, u, v, L, JL)) return false;
  residual(X, L, r);
  double cost = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
  double mu = 1e-8;
  bool polish = false;
  for (int it = 0; it < max_iter; ++it) {
    // J = [S(X), -I] JL  (3x2); S(X) d = X x d
    double J[3][2];
    for (int c = 0; c < 2; ++c) {
      const double dd0 = JL[0 * 2 + c], dd1 = JL[1 * 2 + c], dd2 = JL[2 * 2 + c];
      J[0][c] = X[1] * dd2 - X[2] * dd1 - JL[3 * 2 + c];
      J[1][c] = X[2] * dd0 - X[0] * dd2 - JL[4 * 2 + c];
      J[2][c] = X[0] * dd1 - X[1] * dd0 - JL[5 * 2 + c];
    }
    double A00 = 0, A01 = 0, A11 = 0, g0 = 0, g1 = 0;
    for (int i = 0; i < 3; ++i) {
      A00 += J[i][0] * J[i][0]; A01 += J[i][0] * J[i][1]; A11 += J[i][1] * J[i][1];
      g0 += J[i][0] * r[i]; g1 += J[i][1] * r[i];
    }
    bool accepted = false;
    double du = 0.0, dv = 0.0;
    for (int tries = 0; tries < 12; ++tries) {
      const double B00 = A00 * (1.0 + mu), B11 = A11 * (1.0 + mu);
      const double det = B00 * B11 - A01 * A01;
      if (!(det > 0.0)) { mu = mu * 10.0 + 1e-12; continue; }
      du = -(B11 * g0 - A01 * g1) / det;
      dv = -(-A01 * g0 + B00 * g1) / det;
      double un = std::min(1.0, std::max(0.0, u + du));
      double vn = std::min(1.0, std::max(0.0, v + dv));
      double Ln[6], JLn[12], rn[3];
      if (!line_and_jac(s, rho, un, vn, Ln, JLn)) { mu *= 10.0; continue; }
      residual(X, Ln, rn);
      double cn = rn[0] * rn[0] + rn[1] * rn[1] + rn[2] * rn[2];
      if (cn <= cost) {
        du = un - u; dv = vn - v;
        u = un; v = vn; cost = cn;
        for (int k = 0; k < 6; ++k) L[k] = Ln[k];
        for (int k = 0; k < 12; ++k) JL[k] = JLn[k];
        for (int k = 0; k < 3; ++k) r[k] = rn[k];
        mu = std::max(mu * 0.1, 1e-12);
        accepted = true;
        break;
      }
      mu *= 10.0;
    }
    if (!accepted) break;
    const double sm = std::max(std::fabs(du), std::fabs(dv));
    if (sm < o.tol_step || cost == 0.0) break;
    // quadratic convergence: one more step after a small one reaches round-off
    if (sm < 1e-6) { if (polish) break; polish = true; }
  }
  // acceptance: relative distance and direction guard
  const double F[3] = {L[1] * L[5] - L[2] * L[4], L[2] * L[3] - L[0] * L[5], L[0] * L[4] - L[1] * L[3]};
  const double XF[3] = {X[0] - F[0], X[1] - F[1], X[2] - F[2]};
  const double range = std::sqrt(XF[0] * XF[0] + XF[1] * XF[1] + XF[2] * XF[2]);
  const double rel = std::sqrt(cost) / std::max(range, 1e-300);
  if (rel_out) *rel_out = rel;
  const double along = XF[0] * L[0] + XF[1] * L[1] + XF[2] * L[2];
  return rel < o.tol_angle && along > 0.0;
}

inline void table_key(const SeedTable& t, const double* X, double& wx, double& wy) {
  const double y[3] = {X[0] - t.C[0], X[1] - t.C[1], X[2] - t.C[2]};
  const double a = t.R[0] * y[0] + t.R[1] * y[1] + t.R[2] * y[2];
  const double b = t.R[3] * y[0] + t.R[4] * y[1] + t.R[5] * y[2];
  const double c = t.R[6] * y[0] + t.R[7] * y[1] + t.R[8] * y[2];
  const double rxy = std::sqrt(a * a + b * b);
  const double th = std::atan2(rxy, c);
  if (rxy > 0.0) { wx = th * a / rxy; wy = th * b / rxy; } else { wx = 0.0; wy = 0.0; }
}

// Project one point: uv (2) of the accepted solution reached from the first successful seed
// (NaN if none); returns the number of distinct accepted solutions found, and writes up to
// max_all of them to all_uv (2 * max_all, NaN-padded) if non-null.
inline int project_one(const bspline::Surface& s, double rho, const SeedTable& t, const double* X,
                       const Options& o, double* uv, double* all_uv = nullptr, int max_all = 0) {
  for (int k = 0; k < 2 * max_all; ++k) all_uv[k] = std::numeric_limits<double>::quiet_NaN();
  uv[0] = uv[1] = std::numeric_limits<double>::quiet_NaN();
  if (!(std::isfinite(X[0]) && std::isfinite(X[1]) && std::isfinite(X[2]))) return 0;
  double wx, wy;
  table_key(t, X, wx, wy);
  int ix = static_cast<int>(std::floor((wx - t.w0[0]) / t.dw));
  int iy = static_cast<int>(std::floor((wy - t.w0[1]) / t.dw));
  ix = std::min(t.G - 1, std::max(0, ix));
  iy = std::min(t.G - 1, std::max(0, iy));
  const double* cell = t.seeds + (static_cast<std::ptrdiff_t>(iy) * t.G + ix) * t.K * 8;
  constexpr int kMaxSol = 16;
  double sols[kMaxSol][2];
  double best_rel = std::numeric_limits<double>::infinity();
  int nsol = 0;
  auto record = [&](double u, double v, double rel) {
    for (int k = 0; k < nsol; ++k)
      if (std::fabs(sols[k][0] - u) < o.dedup && std::fabs(sols[k][1] - v) < o.dedup) {
        return;
      }
    if (nsol < kMaxSol) { sols[nsol][0] = u; sols[nsol][1] = v; ++nsol; }
    // the answer is the solution reached from the first (nearest-direction) seed that succeeds;
    // all exact solutions are equally valid for the model, later ones are only counted
    if (nsol == 1) { best_rel = rel; uv[0] = u; uv[1] = v; }
  };
  for (int k = 0; k < t.K; ++k) {
    const double* sd = cell + 8 * k;
    if (!std::isfinite(sd[0])) continue;
    const double ex = wx - sd[2], ey = wy - sd[3];
    double u = std::min(1.0, std::max(0.0, sd[0] + sd[4] * ex + sd[5] * ey));
    double v = std::min(1.0, std::max(0.0, sd[1] + sd[6] * ex + sd[7] * ey));
    double rel;
    if (solve_from(s, rho, X, u, v, o, o.max_iter, &rel)) record(u, v, rel);
  }
  if (nsol == 0 && o.fallback > 0) {
    // coarse multi-start: evaluate the cost at n x n starts, refine the two best
    const int n = o.fallback;
    double bestc[2] = {INFINITY, INFINITY}, bu[2] = {0, 0}, bv[2] = {0, 0};
    for (int j = 0; j < n; ++j)
      for (int i = 0; i < n; ++i) {
        const double u = (i + 0.5) / n, v = (j + 0.5) / n;
        double L[6], r[3];
        if (!line_and_jac(s, rho, u, v, L, nullptr)) continue;
        residual(X, L, r);
        const double XF0 = X[0] - (L[1] * L[5] - L[2] * L[4]);
        const double XF1 = X[1] - (L[2] * L[3] - L[0] * L[5]);
        const double XF2 = X[2] - (L[0] * L[4] - L[1] * L[3]);
        if (XF0 * L[0] + XF1 * L[1] + XF2 * L[2] <= 0.0) continue;
        const double c = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
        if (c < bestc[0]) { bestc[1] = bestc[0]; bu[1] = bu[0]; bv[1] = bv[0]; bestc[0] = c; bu[0] = u; bv[0] = v; }
        else if (c < bestc[1]) { bestc[1] = c; bu[1] = u; bv[1] = v; }
      }
    for (int k = 0; k < 2; ++k) {
      if (!std::isfinite(bestc[k])) continue;
      double u = bu[k], v = bv[k], rel;
      if (solve_from(s, rho, X, u, v, o, o.max_iter, &rel)) record(u, v, rel);
    }
  }
  for (int k = 0; k < std::min(nsol, max_all); ++k) { all_uv[2 * k] = sols[k][0]; all_uv[2 * k + 1] = sols[k][1]; }
  return nsol;
}

}  // namespace surface
}  // namespace raycal
