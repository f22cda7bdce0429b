// raycal.core._normal: the normal-equation pieces of raycal's sparse Levenberg–Marquardt
// (src/raycal/solver/lm.py, _evaluate) in one pass over the residual groups: with whitening W,
// robust weights w (0: group not used) and the free global columns, per group k of block b
//   J̃g = √w W Jg[:, free],  J̃l = √w W Jl,  r̃ = √w W r   (r̃ given: rw = W r)
//   A += J̃gᵀ J̃g,  bg −= J̃gᵀ r̃,  B_b += J̃gᵀ J̃l,  D_b += J̃lᵀ J̃l,  l_b −= J̃lᵀ r̃.
// The Python reference is the NumPy assembly in lm.py (used when this module is not built);
// tests/test_normal_kernel.py checks both agree.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <stdexcept>
#include <vector>

namespace nb = nanobind;
using namespace nb::literals;

using In = nb::ndarray<const double, nb::c_contig, nb::device::cpu>;
using InI = nb::ndarray<const int64_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Out = nb::ndarray<nb::numpy, double>;

static Out zeros(std::initializer_list<size_t> shape) {
  size_t n = 1;
  for (size_t s : shape) n *= s;
  double* data = new double[std::max<size_t>(n, 1)]();
  nb::capsule owner(data, [](void* p) noexcept { delete[] static_cast<double*>(p); });
  std::vector<size_t> sh(shape);
  return Out(data, sh.size(), sh.data(), owner);
}

// The accumulation of assemble (whitening switched at compile time: the un-whitened case is
// the common one and runs without the per-entry branch).
template <bool WHITE>
static void accumulate(const double* jg, const double* jl, const double* r, const double* Wd,
                       const double* wd, const int64_t* fr, const int64_t* st, size_t N, size_t d,
                       size_t ng, size_t nl, size_t nf, size_t P, double* a, double* g, double* B,
                       double* D, double* l) {
  (void)N;
  std::vector<double> tg(d * nf), tl(d * nl), tr(d);
  for (size_t b = 0; b < P; ++b) {
    double *Bk = B + b * nf * nl, *Dk = D + b * nl * nl, *lk = l + b * nl;
    for (int64_t k = st[b]; k < st[b + 1]; ++k) {
      const double wk = wd[k];
      if (!(wk > 0)) continue;
      const double sw = std::sqrt(wk);
      const double* G = jg + k * d * ng;
      const double* L = jl + k * d * nl;
      for (size_t i = 0; i < d; ++i) {
        tr[i] = sw * r[k * d + i];
        for (size_t j = 0; j < nf; ++j) {
          double s = 0;
          if (WHITE) {
            for (size_t c = 0; c < d; ++c) s += Wd[k * d * d + i * d + c] * G[c * ng + fr[j]];
          } else {
            s = G[i * ng + fr[j]];
          }
          tg[i * nf + j] = sw * s;
        }
        for (size_t j = 0; j < nl; ++j) {
          double s = 0;
          if (WHITE) {
            for (size_t c = 0; c < d; ++c) s += Wd[k * d * d + i * d + c] * L[c * nl + j];
          } else {
            s = L[i * nl + j];
          }
          tl[i * nl + j] = sw * s;
        }
      }
      for (size_t i = 0; i < d; ++i) {
        const double* gi = &tg[i * nf];
        const double* li = &tl[i * nl];
        const double ri = tr[i];
        for (size_t p = 0; p < nf; ++p) {
          const double gp = gi[p];
          double* ap = a + p * nf;
          for (size_t q = p; q < nf; ++q) ap[q] += gp * gi[q];
          g[p] -= gp * ri;
          double* bp = Bk + p * nl;
          for (size_t q = 0; q < nl; ++q) bp[q] += gp * li[q];
        }
        for (size_t p = 0; p < nl; ++p) {
          const double lp = li[p];
          double* dp = Dk + p * nl;
          for (size_t q = p; q < nl; ++q) dp[q] += lp * li[q];
          lk[p] -= lp * ri;
        }
      }
    }
    for (size_t p = 0; p < nl; ++p)
      for (size_t q = 0; q < p; ++q) Dk[p * nl + q] = Dk[q * nl + p];
  }
  for (size_t p = 0; p < nf; ++p)
    for (size_t q = 0; q < p; ++q) a[p * nf + q] = a[q * nf + p];
}

// In-place Cholesky L Lᵀ of an n×n SPD matrix (lower triangle of a; false if not SPD).
static bool cholesky(double* a, size_t n) {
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

// x := (L Lᵀ)⁻¹ x
static void chol_solve(const double* a, size_t n, double* x) {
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

NB_MODULE(_normal, m) {
  m.def("schur_step", [](In A, In bg, In Bb, In Db, In lb, double lam) -> nb::object {
    // the damped Schur step of lm.py _step; None where a Cholesky factorisation fails (the
    // caller's NumPy path then takes its own fallbacks: pseudo-inverse, least squares)
    const size_t nf = A.shape(0), P = Db.shape(0), nl = Db.ndim() == 3 ? Db.shape(1) : 0;
    if (A.ndim() != 2 || A.shape(1) != nf || bg.shape(0) != nf || Bb.ndim() != 3 ||
        Bb.shape(0) != P || (P && (Bb.shape(1) != nf || Bb.shape(2) != nl || Db.shape(2) != nl ||
                                   lb.shape(0) != P || lb.shape(1) != nl)))
      throw std::invalid_argument("schur_step: inconsistent shapes");
    if (nl > 64) return nb::none();
    Out dg = zeros({nf}), dl = zeros({P, nl});
    const double *a = A.data(), *g = bg.data(), *B = Bb.data(), *D = Db.data(), *l = lb.data();
    double *x = dg.data(), *y = dl.data();
    double pred = 0.0, dlam = 0.0;
    bool ok = true;
    {
      nb::gil_scoped_release rel;
      std::vector<double> S(nf * nf), rhs(g, g + nf), dA(nf), Dinv(P * nl * nl), Dc(nl * nl),
          BD(nf * nl);
      for (size_t i = 0; i < nf; ++i) dA[i] = a[i * nf + i];
      for (size_t i = 0; i < nf * nf; ++i) S[i] = a[i];
      for (size_t i = 0; i < nf; ++i) S[i * nf + i] += lam * dA[i] + 1e-12 * std::max(dA[i], 1e-300);
      for (size_t b = 0; ok && b < P; ++b) {
        const double* Dk = D + b * nl * nl;
        double mx = -INFINITY;
        for (size_t i = 0; i < nl; ++i) mx = std::max(mx, Dk[i * nl + i]);
        const double fl = 1e-12 * std::max(mx, 1e-300);
        for (size_t i = 0; i < nl * nl; ++i) Dc[i] = Dk[i];
        for (size_t i = 0; i < nl; ++i) Dc[i * nl + i] += lam * Dk[i * nl + i] + fl;
        if (!cholesky(Dc.data(), nl)) { ok = false; break; }
        double* Di = Dinv.data() + b * nl * nl;          // the inverse, column by column
        for (size_t j = 0; j < nl; ++j) {
          double e[64];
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
      if (ok && nf) {
        // the scaled system of _solve_spd: unit diagonal, then Cholesky
        std::vector<double> dd(nf);
        for (size_t i = 0; i < nf; ++i) dd[i] = std::sqrt(std::max(S[i * nf + i], 1e-300));
        for (size_t i = 0; i < nf && ok; ++i)
          for (size_t j = 0; j < nf; ++j) {
            S[i * nf + j] = S[i * nf + j] / dd[i] / dd[j];
            if (!std::isfinite(S[i * nf + j])) ok = false;
          }
        if (ok) ok = cholesky(S.data(), nf);
        if (ok) {
          for (size_t i = 0; i < nf; ++i) x[i] = rhs[i] / dd[i];
          chol_solve(S.data(), nf, x);
          for (size_t i = 0; i < nf; ++i) x[i] /= dd[i];
        }
      }
      if (ok) {
        for (size_t i = 0; i < nf; ++i) {
          pred += x[i] * g[i];
          dlam += x[i] * (lam * dA[i] * x[i]);
        }
        for (size_t b = 0; b < P; ++b) {
          const double *Bk = B + b * nf * nl, *lk = l + b * nl, *Di = Dinv.data() + b * nl * nl;
          double v[64];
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
      }
    }
    if (!ok) return nb::none();
    return nb::make_tuple(dg, dl, 0.5 * (pred + dlam));
  }, "A"_a, "bg"_a, "Bb"_a, "Db"_a, "lb"_a, "lam"_a,
     "(dg, dl, predicted decrease) of the damped Schur step (lm.py _step), or None where a "
     "Cholesky factorisation fails.");
  m.doc() = "Normal-equation assembly of the sparse LM (global + per-block parameters)";
  m.def("assemble", [](In Jg, In Jl, In rw, In W, In w, InI free, InI starts) {
    if (Jg.ndim() != 3 || Jl.ndim() != 3 || rw.ndim() != 2 || w.ndim() != 1)
      throw std::invalid_argument("Jg (N,d,ng), Jl (N,d,nl), rw (N,d), w (N,) expected");
    const size_t N = Jg.shape(0), d = Jg.shape(1), ng = Jg.shape(2), nl = Jl.shape(2);
    const bool white = W.ndim() == 3;
    if (Jl.shape(0) != N || Jl.shape(1) != d || rw.shape(0) != N || rw.shape(1) != d ||
        w.shape(0) != N || (white && (W.shape(0) != N || W.shape(1) != d || W.shape(2) != d)))
      throw std::invalid_argument("inconsistent shapes");
    const size_t nf = free.shape(0), P = starts.shape(0) - 1;
    Out A = zeros({nf, nf}), bg = zeros({nf}), Bb = zeros({P, nf, nl}), Db = zeros({P, nl, nl}),
        lb = zeros({P, nl});
    const double *jg = Jg.data(), *jl = Jl.data(), *r = rw.data(), *Wd = W.data(), *wd = w.data();
    const int64_t *fr = free.data(), *st = starts.data();
    double *a = A.data(), *g = bg.data(), *B = Bb.data(), *D = Db.data(), *l = lb.data();
    {
      nb::gil_scoped_release rel;
      if (white) accumulate<true>(jg, jl, r, Wd, wd, fr, st, N, d, ng, nl, nf, P, a, g, B, D, l);
      else accumulate<false>(jg, jl, r, Wd, wd, fr, st, N, d, ng, nl, nf, P, a, g, B, D, l);
    }
    return nb::make_tuple(A, bg, Bb, Db, lb);
  }, "Jg"_a, "Jl"_a, "rw"_a, "W"_a, "w"_a, "free"_a, "starts"_a,
     "(A, bg, Bb, Db, lb) of the whitened, weighted groups; W: (N,d,d) or an empty array "
     "(identity); w = 0 leaves a group out; starts: (P+1,) row offsets of the blocks.");
}
