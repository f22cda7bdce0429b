// The normal equations' accumulation and the damped Schur-complement step of raycal's sparse
// Levenberg–Marquardt (src/raycal/solver/lm.py _evaluate and _step; the step: one Cholesky per
// local block, the reduced global system scaled to unit diagonal and factorised). Shared by
// raycal.core._normal (the Python loop's pieces) and lm_reprojection.hpp (the compiled loop), so
// that both reach the same iterate operation by operation.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <vector>

namespace raycal {
namespace schur {

constexpr size_t kMaxLocal = 64;  // local parameters per block

// One whitened row's local part (tl row li, residual ri) added to its block's Dk (upper
// triangle) and lk.
template <int NL>
inline void accumulate_local(const double* li, double ri, size_t nl_, double* Dk, double* lk) {
  const size_t nl = NL ? NL : nl_;
  for (size_t p = 0; p < nl; ++p) {
    const double lp = li[p];
    double* dp = Dk + p * nl;
    for (size_t qq = p; qq < nl; ++qq) dp[qq] += lp * li[qq];
    lk[p] -= lp * ri;
  }
}

// A residual group's whitened rows (tg: rows × nf, tl: rows × nl, tr: rows) added to the
// normal equations of its block (upper triangles of a and Dk; gv, Bk, lk), every entry receiving
// the same sums in the same order whichever caller. NF, NL > 0: the sizes at compile time
// (vectorised across entries, the same bits); 0: the runtime sizes.
template <int NF, int NL>
inline void accumulate_rows(size_t rows, const double* tg, const double* tl, const double* tr,
                            size_t nf_, size_t nl_, double* a, double* gv, double* Bk, double* Dk,
                            double* lk) {
  const size_t nf = NF ? NF : nf_, nl = NL ? NL : nl_;
  for (size_t i = 0; i < rows; ++i) {
    const double* gi = tg + i * nf;
    const double* li = tl + i * nl;
    const double ri = tr[i];
    for (size_t p = 0; p < nf; ++p) {
      const double gp = gi[p];
      double* ap = a + p * nf;
      for (size_t qq = p; qq < nf; ++qq) ap[qq] += gp * gi[qq];
      gv[p] -= gp * ri;
      double* bp = Bk + p * nl;
      for (size_t qq = 0; qq < nl; ++qq) bp[qq] += gp * li[qq];
    }
    accumulate_local<NL>(li, ri, nl, Dk, lk);
  }
}

// accumulate_rows over the global columns nz only, where the other entries of tg are zero (a
// target-point adjustment's group touches its own point's three of thousands of columns): every
// entry receives the same nonzero terms in the same order, and a skipped term is an exact zero
// added to a sum that starts at +0, so the result is the same bit for bit.
inline void accumulate_rows_at(size_t rows, const double* tg, const double* tl, const double* tr,
                               const std::vector<size_t>& nz, size_t nf, size_t nl, double* a,
                               double* gv, double* Bk, double* Dk, double* lk) {
  const size_t m = nz.size();
  for (size_t i = 0; i < rows; ++i) {
    const double* gi = tg + i * nf;
    const double* li = tl + i * nl;
    const double ri = tr[i];
    for (size_t pi = 0; pi < m; ++pi) {
      const size_t p = nz[pi];
      const double gp = gi[p];
      double* ap = a + p * nf;
      for (size_t qi = pi; qi < m; ++qi) ap[nz[qi]] += gp * gi[nz[qi]];
      gv[p] -= gp * ri;
      double* bp = Bk + p * nl;
      for (size_t qq = 0; qq < nl; ++qq) bp[qq] += gp * li[qq];
    }
    accumulate_local<0>(li, ri, nl, Dk, lk);
  }
}

// In-place Cholesky L Lᵀ of an n×n SPD matrix (lower triangle; false if not SPD), and
// x := (L Lᵀ)⁻¹ x.
inline bool cholesky(double* a, size_t n) {
  for (size_t j = 0; j < n; ++j) {
    double d = a[j * n + j];
    for (size_t k = 0; k < j; ++k) d -= a[j * n + k] * a[j * n + k];
    if (!(d > 0) || !std::isfinite(d)) return false;
    d = std::sqrt(d);
    a[j * n + j] = d;
    for (size_t i = j + 1; i < n; ++i) {
      double s = a[i * n + j];
      for (size_t k = 0; k < j; ++k) s -= a[i * n + k] * a[j * n + k];
      a[i * n + j] = s / d;
    }
  }
  return true;
}

inline void chol_solve(const double* a, size_t n, double* x) {
  for (size_t i = 0; i < n; ++i) {
    double s = x[i];
    for (size_t k = 0; k < i; ++k) s -= a[i * n + k] * x[k];
    x[i] = s / a[i * n + i];
  }
  for (size_t i = n; i-- > 0;) {
    double s = x[i];
    for (size_t k = i + 1; k < n; ++k) s -= a[k * n + i] * x[k];
    x[i] = s / a[i * n + i];
  }
}

// The damped Schur step of src/raycal/solver/lm.py _step on the normal equations of nf global
// and P blocks of nl ≤ kMaxLocal local parameters: A (nf, nf), g (nf), B (P, nf, nl),
// D (P, nl, nl), l (P, nl); writes the steps x (nf) and y (P, nl), both zeroed by the caller,
// and the predicted decrease; false where a Cholesky factorisation fails.
inline bool step(const double* a, const double* g, const double* B, const double* D,
                 const double* l, size_t nf, size_t P, size_t nl, double lam, double* x,
                 double* y, double& pred_out) {
  if (nl > kMaxLocal) return false;
  double pred = 0.0, dlam = 0.0;
  std::vector<double> S(nf * nf), rhs(g, g + nf), dA(nf), Dinv(P * nl * nl), Dc(nl * nl),
      BD(nf * nl);
  for (size_t i = 0; i < nf; ++i) dA[i] = a[i * nf + i];
  for (size_t i = 0; i < nf * nf; ++i) S[i] = a[i];
  for (size_t i = 0; i < nf; ++i) S[i * nf + i] += lam * dA[i] + 1e-12 * std::max(dA[i], 1e-300);
  for (size_t b = 0; b < P; ++b) {
    const double* Dk = D + b * nl * nl;
    double mx = -INFINITY;
    for (size_t i = 0; i < nl; ++i) mx = std::max(mx, Dk[i * nl + i]);
    const double fl = 1e-12 * std::max(mx, 1e-300);
    for (size_t i = 0; i < nl * nl; ++i) Dc[i] = Dk[i];
    for (size_t i = 0; i < nl; ++i) Dc[i * nl + i] += lam * Dk[i * nl + i] + fl;
    if (!cholesky(Dc.data(), nl)) return false;
    double* Di = Dinv.data() + b * nl * nl;
    for (size_t j = 0; j < nl; ++j) {
      double e[kMaxLocal];
      for (size_t i = 0; i < nl; ++i) e[i] = i == j ? 1.0 : 0.0;
      chol_solve(Dc.data(), nl, e);
      for (size_t i = 0; i < nl; ++i) Di[i * nl + j] = e[i];
    }
    const double* Bk = B + b * nf * nl;
    for (size_t i = 0; i < nf; ++i)
      for (size_t j = 0; j < nl; ++j) {
        double s = 0;
        for (size_t k = 0; k < nl; ++k) s += Bk[i * nl + k] * Di[k * nl + j];
        BD[i * nl + j] = s;
      }
    const double* lk = l + b * nl;
    for (size_t i = 0; i < nf; ++i) {
      double r = 0;
      for (size_t k = 0; k < nl; ++k) r += BD[i * nl + k] * lk[k];
      rhs[i] -= r;
      for (size_t j = 0; j < nf; ++j) {
        double s = 0;
        for (size_t k = 0; k < nl; ++k) s += BD[i * nl + k] * Bk[j * nl + k];
        S[i * nf + j] -= s;
      }
    }
  }
  if (nf) {
    std::vector<double> dd(nf);
    for (size_t i = 0; i < nf; ++i) dd[i] = std::sqrt(std::max(S[i * nf + i], 1e-300));
    for (size_t i = 0; i < nf; ++i)
      for (size_t j = 0; j < nf; ++j) {
        S[i * nf + j] = S[i * nf + j] / dd[i] / dd[j];
        if (!std::isfinite(S[i * nf + j])) return false;
      }
    if (!cholesky(S.data(), nf)) return false;
    for (size_t i = 0; i < nf; ++i) x[i] = rhs[i] / dd[i];
    chol_solve(S.data(), nf, x);
    for (size_t i = 0; i < nf; ++i) x[i] /= dd[i];
  }
  for (size_t i = 0; i < nf; ++i) {
    pred += x[i] * g[i];
    dlam += x[i] * (lam * dA[i] * x[i]);
  }
  for (size_t b = 0; b < P; ++b) {
    const double *Bk = B + b * nf * nl, *lk = l + b * nl, *Di = Dinv.data() + b * nl * nl;
    double v[kMaxLocal];
    for (size_t j = 0; j < nl; ++j) {
      double s = lk[j];
      for (size_t i = 0; i < nf; ++i) s -= Bk[i * nl + j] * x[i];
      v[j] = s;
    }
    for (size_t i = 0; i < nl; ++i) {
      double s = 0;
      for (size_t j = 0; j < nl; ++j) s += Di[i * nl + j] * v[j];
      y[b * nl + i] = s;
      pred += s * lk[i];
    }
  }
  pred_out = 0.5 * (pred + dlam);
  return true;
}

}  // namespace schur
}  // namespace raycal
