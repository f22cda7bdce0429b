// One robust Levenberg–Marquardt run of the calibration problem (reprojection residuals of
// object points in per-view poses, src/raycal/calibrate/problem.py ReprojectionProblem; with the
// board-warp columns of warp.py WarpProblem; points already in the camera frame, one block and
// no poses: init.py _RayFitProblem; one pose as the global parameters with the model fixed:
// FixedModelPoseProblem) without a return to Python per iteration: the loop of src/raycal/solver/lm.py levenberg_marquardt
// with its evaluation (_evaluate: residual norms, used points, robust cost and IRLS weights,
// normal-equation assembly) and damped Schur step (_step) in the same arithmetic, operation by
// operation, so that it reaches the same iterate as the Python loop (tests/test_native_lm.py).
//
// Not covered (the caller runs the Python loop instead): whitening (point covariances), losses
// other than linear and Huber. Where a Cholesky factorisation of the damped system fails, the
// run asks the caller's step fallback (lm.py _step's pseudo-inverse and least-squares solves on
// this state's normal equations) for the step and goes on; without one it stops with status
// kFallback and the caller continues in Python from the returned iterate, damping and iteration.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <functional>
#include <vector>

#include "raycal/reprojection.hpp"
#include "raycal/schur.hpp"

namespace raycal {
namespace lm {

// numpy's pairwise summation of a contiguous float64 array (np.add.reduce: initial 0, blocks of
// 8 partial sums up to 128 elements, halves above), so that a cost sums to numpy's bits.
inline double pairwise_sum(const double* a, size_t n) {
  if (n < 8) {
    double res = 0.;
    for (size_t i = 0; i < n; ++i) res += a[i];
    return res;
  }
  if (n <= 128) {
    double r[8];
    for (int j = 0; j < 8; ++j) r[j] = a[j];
    size_t i = 8;
    for (; i < n - (n % 8); i += 8)
      for (int j = 0; j < 8; ++j) r[j] += a[i + j];
    double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    for (; i < n; ++i) res += a[i];
    return res;
  }
  size_t n2 = n / 2;
  n2 -= n2 % 8;
  return pairwise_sum(a, n2) + pairwise_sum(a + n2, n - n2);
}

constexpr int kNl = 6;          // pose parameters per view
constexpr int kMaxParams = 24;  // model parameters (reproject_point's Jt buffer)

// The problem: the points of the evaluated (active) views stacked view after view.
struct Problem {
  int kind = 0;                 // 0: untilted Brown family, 1: Kannala–Brandt
  int n_params = 0;             // model parameters: g[0, n_params)
  int n_global = 0;             // model then board-warp parameters (warp.py WarpProblem)
  size_t nwp = 0;               // warp parameters per target (0: no warp)
  const double* model = nullptr;  // fixed model parameters: the global parameters are then one
                                  // pose (problem.py FixedModelPoseProblem: n_global 6, nl 0)
  const double* Bw = nullptr;   // (n, 3, nwp) per-point warp basis
  const int64_t* wcol = nullptr;  // (n,) offset of the point's target in the warp vector, -1 none
  bool unrestricted = false;
  central::Field field;
  size_t n = 0;                 // points
  const double* X = nullptr;    // (n, 3)
  const double* q = nullptr;    // (n, 2)
  const uint8_t* mask = nullptr;  // (n,) the inlier masks
  std::vector<int64_t> blocks;  // the evaluated views (rows of L), in order
  std::vector<int64_t> starts;  // (blocks + 1) row offsets
  std::vector<int64_t> free;    // free global columns
  std::vector<double> lo, hi;   // bounds (ng)
  size_t nl = kNl;              // local parameters per block: 6 (a pose per view) or 0 (one
                                // block of points in the camera frame: init.py _RayFitProblem)
  int loss = 0;                 // 0 linear, 1 Huber
  double c = 2.0, sigma = 1.0;
};

// Residuals, used points, cost and the normal-equation pieces at one point (lm.py _State).
struct State {
  std::vector<double> r, Jg, Jl, wn, w;
  double cost = 0;
  int64_t n = 0;
  std::vector<double> A, bg, Bb, Db, lb;  // Bb/Db/lb: the views with used points (pb)
  std::vector<int64_t> pb;                // indices into Problem::blocks
  std::vector<int64_t> nuse;              // used points per evaluated view (for assemble)
};

inline void accumulate_point(const double* tg, const double* tl, const double* tr, size_t nf,
                             size_t nl, double* a, double* gv, double* Bk, double* Dk,
                             double* lk) {
#define RAYCAL_ACC(F, L) schur::accumulate_rows<F, L>(2, tg, tl, tr, nf, nl, a, gv, Bk, Dk, lk); return
  if (nl == 6) {
    switch (nf) {
      case 6: RAYCAL_ACC(6, 6);
      case 8: RAYCAL_ACC(8, 6);
      case 9: RAYCAL_ACC(9, 6);
      case 10: RAYCAL_ACC(10, 6);
      case 11: RAYCAL_ACC(11, 6);
      case 12: RAYCAL_ACC(12, 6);
      case 14: RAYCAL_ACC(14, 6);
      case 16: RAYCAL_ACC(16, 6);
      default: break;
    }
  } else if (nl == 0) {
    switch (nf) {
      case 6: RAYCAL_ACC(6, 0);
      case 8: RAYCAL_ACC(8, 0);
      case 9: RAYCAL_ACC(9, 0);
      case 12: RAYCAL_ACC(12, 0);
      default: break;
    }
  }
#undef RAYCAL_ACC
  schur::accumulate_rows<0, 0>(2, tg, tl, tr, nf, nl, a, gv, Bk, Dk, lk);
}

// The per-point part of lm.py _evaluate at (g, L): residuals, Jacobians, norms, used points,
// IRLS weights and the cost (no normal equations: see assemble).
inline void evaluate_terms(const Problem& pr, const double* g, const double* L, State& st) {
  const int np = pr.n_params, ng = pr.n_global;
  const size_t nwp = pr.nwp;
  const double* wv = g + np;
  const bool posed = pr.model != nullptr;
  const double* mp = posed ? pr.model : g;
  double jg_model[2 * kMaxParams];
  const size_t n = pr.n, P = pr.blocks.size();
  st.r.assign(2 * n, 0.0);
  st.Jg.assign(2 * ng * n, 0.0);
  st.Jl.assign(12 * n, 0.0);
  st.wn.assign(n, 0.0);
  st.w.assign(n, 0.0);
  central::BrownCamera bc;
  central::KannalaBrandtCamera kc;
  if (pr.kind == 0) {
    double coef[18] = {0};
    for (int i = 0; i < np; ++i) coef[i] = mp[i];
    bc = central::BrownCamera::make(coef, false);
    bc.field = pr.field;
  } else {
    kc = central::KannalaBrandtCamera::make(mp, -1.0);
    kc.field = pr.field;
  }
  const bool unr = pr.unrestricted;
  auto proj = [&](const double* Pc, double* uv, double* JP, double* Jt) {
    if (pr.kind == 0) central::brown_project_jac(bc, np, Pc, uv, JP, Jt, unr);
    else central::kb_project_jac(kc, Pc, uv, JP, Jt);
  };
  std::vector<double> rh;      // ρ of the used points, in order
  rh.reserve(n);
  st.nuse.assign(P, 0);
  std::vector<int64_t>& nuse = st.nuse;
  st.cost = 0.0;
  st.n = 0;
  const double s2 = pr.sigma * pr.sigma;
  for (size_t b = 0; b < P; ++b) {
    static const double zero[6] = {0, 0, 0, 0, 0, 0};
    // nl = 0: R = I, t = 0 exactly (points in the camera frame), or the pose is g
    const double* Lb = posed ? g : pr.nl ? L + 6 * pr.blocks[b] : zero;
    const central::PoseRotation rot = central::pose_rotation(Lb);
    const size_t r0 = rh.size();
    for (int64_t k = pr.starts[b]; k < pr.starts[b + 1]; ++k) {
      double JPR[6];
      double Xo[3] = {pr.X[3 * k], pr.X[3 * k + 1], pr.X[3 * k + 2]};
      const double* Bk = nullptr;
      int64_t wc = -1;
      if (nwp && pr.wcol[k] >= 0) {     // the warped object point (as _models.reproject)
        wc = pr.wcol[k];
        Bk = pr.Bw + 3 * nwp * k;
        for (int i = 0; i < 3; ++i)
          for (size_t j = 0; j < nwp; ++j) Xo[i] += Bk[nwp * i + j] * wv[wc + j];
      }
      double* rk = &st.r[2 * k];
      // posed: the pose Jacobian is the global one (the model's is not used)
      double* jg = &st.Jg[2 * ng * k];
      double* jl = posed ? jg : &st.Jl[12 * k];
      central::reproject_point(proj, np, posed ? np : ng, rot, Lb + 3, Xo, pr.q + 2 * k, rk,
                               posed ? jg_model : jg, jl, JPR);
      if (wc >= 0)
        for (int i = 0; i < 2; ++i)
          for (size_t j = 0; j < nwp; ++j) {
            double s = 0;
            for (int l = 0; l < 3; ++l) s += JPR[3 * i + l] * Bk[nwp * l + j];
            jg[i * ng + np + wc + j] = -s;
          }
      // |r| as np.linalg.norm(axis=1): sqrt(0 + r0² + r1²)
      const double wn = std::sqrt(rk[0] * rk[0] + rk[1] * rk[1]);
      st.wn[k] = wn;
      bool use = pr.mask[k] && std::isfinite(wn);
      for (int i = 0; use && i < 2 * ng; ++i) use = std::isfinite(jg[i]);
      for (int i = 0; use && pr.nl && i < 12; ++i) use = std::isfinite(jl[i]);
      if (!use) continue;
      const double t = wn / pr.sigma;
      const double s = t * t;
      double rho = s, wt = 1.0;
      if (pr.loss == 1) {
        const double rs = std::sqrt(s);
        rho = rs <= pr.c ? s : 2.0 * pr.c * rs - pr.c * pr.c;
        wt = rs <= pr.c ? 1.0 : pr.c / std::max(rs, 1e-300);
      }
      rh.push_back(rho);
      st.w[k] = wt;
      ++nuse[b];
    }
    st.cost += s2 * pairwise_sum(rh.data() + r0, rh.size() - r0);
    st.n += nuse[b];
  }
}

// The normal-equation pieces of a state from evaluate_terms: the assembly of
// cpp/python/_normal.cpp (accumulate<false>), over the views with used points. Separate so that
// a trial point the LM refuses (a cost increase) is not assembled: the same sums where it is.
inline void assemble(const Problem& pr, State& st) {
  const int ng = pr.n_global;
  const size_t nf = pr.free.size(), P = pr.blocks.size();
  const std::vector<int64_t>& nuse = st.nuse;
  st.pb.clear();
  for (size_t b = 0; b < P; ++b)
    if (nuse[b] > 0) st.pb.push_back(static_cast<int64_t>(b));
  const size_t Q = pr.nl ? st.pb.size() : 0, nl = pr.nl;
  st.A.assign(nf * nf, 0.0);
  st.bg.assign(nf, 0.0);
  st.Bb.assign(Q * nf * nl, 0.0);
  st.Db.assign(Q * nl * nl, 0.0);
  st.lb.assign(Q * nl, 0.0);
  double *a = st.A.data(), *gv = st.bg.data();
  std::vector<double> tg(2 * nf), tl(2 * nl), tr(2);
  for (size_t qb = 0; qb < st.pb.size(); ++qb) {
    const size_t b = static_cast<size_t>(st.pb[qb]);
    double *Bk = st.Bb.data() + (nl ? qb : 0) * nf * nl, *Dk = st.Db.data() + (nl ? qb : 0) * nl * nl,
           *lk = st.lb.data() + (nl ? qb : 0) * nl;
    for (int64_t k = pr.starts[b]; k < pr.starts[b + 1]; ++k) {
      const double wk = st.w[k];
      if (!(wk > 0)) continue;
      const double sw = std::sqrt(wk);
      const double* G = &st.Jg[2 * ng * k];
      const double* Lk = &st.Jl[12 * k];
      for (size_t i = 0; i < 2; ++i) {
        tr[i] = sw * st.r[2 * k + i];
        for (size_t j = 0; j < nf; ++j) tg[i * nf + j] = sw * G[i * ng + pr.free[j]];
        for (size_t j = 0; j < nl; ++j) tl[i * nl + j] = sw * Lk[i * nl + j];
      }
      accumulate_point(tg.data(), tl.data(), tr.data(), nf, nl, a, gv, Bk, Dk, lk);
    }
    for (size_t p = 0; p < nl; ++p)
      for (size_t qq = 0; qq < p; ++qq) Dk[p * nl + qq] = Dk[qq * nl + p];
  }
  for (size_t p = 0; p < nf; ++p)
    for (size_t qq = 0; qq < p; ++qq) a[p * nf + qq] = a[qq * nf + p];
}

// lm.py _evaluate at (g, L): the point terms and the normal equations.
inline void evaluate(const Problem& pr, const double* g, const double* L, State& st) {
  evaluate_terms(pr, g, L, st);
  assemble(pr, st);
}

// The damped Schur step of lm.py _step on the state's normal equations (schur.hpp).
inline bool schur_step(const State& st, size_t nf, size_t nl, double lam,
                       std::vector<double>& dg, std::vector<double>& dl, double& pred_out) {
  const size_t P = nl ? st.pb.size() : 0;
  dg.assign(nf, 0.0);
  dl.assign(P * nl, 0.0);
  return schur::step(st.A.data(), st.bg.data(), st.Bb.data(), st.Db.data(), st.lb.data(), nf, P,
                     nl, lam, dg.data(), dl.data(), pred_out);
}

// problem.py wrap_rotvec on every row of L (B, 6): rotation angle into [0, π]
inline void wrap_rotvecs(double* L, size_t B) {
  const double pi = 3.141592653589793;
  for (size_t b = 0; b < B; ++b) {
    double* r = L + 6 * b;
    const double th = std::sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
    if (th > pi) {
      const double tw = std::fmod(th + pi, 2 * pi) - pi;
      const double f = tw / th;
      for (int i = 0; i < 3; ++i) r[i] = r[i] * f;
    }
  }
}

enum Status { kDone = 0, kFallback = 1 };

struct Run {
  int it = 0;
  bool converged = false;
  double lam = 0;
  Status status = kDone;
};

// The step where the compiled damped Schur solve fails to factorise: (state, λ) → δg (nf),
// δl (P × nl, P = nl ? |pb| : 0) and the predicted decrease; false where that step fails too
// (lm.py: a LinAlgError, treated as a non-finite step).
using StepFallback = std::function<bool(const State&, double, std::vector<double>&,
                                        std::vector<double>&, double&)>;

// levenberg_marquardt of lm.py from iteration `it0` (1 at the start) with damping lam; st: the
// state at the returned (g, L).
inline Run run(const Problem& pr, std::vector<double>& g, std::vector<double>& L, size_t B,
               const std::vector<uint8_t>& active, int max_iter, double tol, double lam,
               State& st, int it0 = 1, const StepFallback& fallback = nullptr) {
  const size_t nf = pr.free.size(), nl = pr.nl;
  State sn;
  evaluate(pr, g.data(), L.data(), st);
  Run out;
  out.lam = lam;
  std::vector<double> dg, dl, gn(g.size()), Ln(L.size());
  double pred = 0;
  int it = it0 - 1;
  for (it = it0; it <= max_iter; ++it) {
    bool fin = true;
    if (!schur_step(st, nf, nl, lam, dg, dl, pred)) {
      if (!fallback) {
        out.status = kFallback;
        out.it = it;
        out.lam = lam;
        return out;
      }
      const size_t P = nl ? st.pb.size() : 0;
      fin = fallback(st, lam, dg, dl, pred) && dg.size() == nf && dl.size() == P * nl;
    }
    for (double v : dg) fin = fin && std::isfinite(v);
    for (double v : dl) fin = fin && std::isfinite(v);
    if (!fin) {
      lam *= 5.0;
      if (lam > 1e12) break;
      continue;
    }
    gn = g;
    for (size_t j = 0; j < nf; ++j) gn[pr.free[j]] += dg[j];
    for (size_t j = 0; j < gn.size(); ++j) {  // np.clip(g, lo, hi)
      double v = gn[j];
      v = v < pr.lo[j] ? pr.lo[j] : v;
      v = v > pr.hi[j] ? pr.hi[j] : v;
      gn[j] = v;
    }
    Ln = L;
    if (pr.model) wrap_rotvecs(gn.data(), 1);     // FixedModelPoseProblem.normalize_global
    if (nl) {
      for (size_t qb = 0; qb < st.pb.size(); ++qb) {
        double* row = &Ln[6 * pr.blocks[st.pb[qb]]];
        for (size_t i = 0; i < nl; ++i) row[i] += dl[qb * nl + i];
      }
      wrap_rotvecs(Ln.data(), B);
    }
    bool ok = true;
    for (double v : gn) ok = ok && std::isfinite(v);
    for (size_t b = 0; ok && b < B; ++b)
      if (active[b])
        for (size_t i = 0; i < nl; ++i) ok = ok && std::isfinite(Ln[6 * b + i]);
    if (ok) {
      evaluate_terms(pr, gn.data(), Ln.data(), sn);
      ok = std::isfinite(sn.cost) && sn.cost <= st.cost && sn.n == st.n;
    }
    if (ok) {
      const double rel = (st.cost - sn.cost) / std::max(st.cost, 1e-300);
      g.swap(gn);
      L.swap(Ln);
      std::swap(st, sn);
      assemble(pr, st);          // only an accepted point needs its normal equations
      lam = std::max(lam / 3.0, 1e-12);
      if (rel < tol || (pred <= tol * std::max(st.cost, 1e-300))) {
        out.converged = true;
        break;
      }
    } else {
      lam *= 5.0;
      if (lam > 1e12) {
        out.converged = pred <= 1e-10 * std::max(st.cost, 1e-300);
        break;
      }
    }
  }
  out.it = std::min(it, max_iter);
  out.lam = lam;
  return out;
}

}  // namespace lm
}  // namespace raycal
