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

#include "ndarray_io.hpp"
#include "raycal/hat_sums.hpp"
#include "raycal/schur.hpp"

namespace nb = nanobind;
using namespace nb::literals;

using raycal_py::In;
using raycal_py::InI;
using raycal_py::Out;
using raycal_py::zeros;

// The accumulation of assemble (whitening switched at compile time: the un-whitened case is
// the common one and runs without the per-entry branch).
template <bool WHITE>
static void accumulate(const double* jg, const double* jl, const double* r, const double* Wd,
                       const double* wd, const int64_t* fr, const int64_t* st, size_t N, size_t d,
                       size_t ng, size_t nl, size_t nf, size_t P, double* a, double* g, double* B,
                       double* D, double* l) {
  (void)N;
  std::vector<double> tg(d * nf), tl(d * nl), tr(d);
  std::vector<size_t> nz;
  nz.reserve(nf);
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
      // the global columns this group touches: a target-point adjustment's group sees its
      // own point's three of thousands, the dense accumulation spent O(nf²) per group on zeros
      nz.clear();
      for (size_t j = 0; j < nf; ++j)
        for (size_t i = 0; i < d; ++i)
          if (tg[i * nf + j] != 0.0) {
            nz.push_back(j);
            break;
          }
      if (2 * nz.size() > nf)
        raycal::schur::accumulate_rows<0, 0>(d, tg.data(), tl.data(), tr.data(), nf, nl, a, g, Bk,
                                             Dk, lk);
      else
        raycal::schur::accumulate_rows_at(d, tg.data(), tl.data(), tr.data(), nz, nf, nl, a, g, Bk, Dk, lk);
    }
    for (size_t p = 0; p < nl; ++p)
      for (size_t q = 0; q < p; ++q) Dk[p * nl + q] = Dk[q * nl + p];
  }
  for (size_t p = 0; p < nf; ++p)
    for (size_t q = 0; q < p; ++q) a[p * nf + q] = a[q * nf + p];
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
    if (nl > raycal::schur::kMaxLocal) return nb::none();
    Out dg = zeros({nf}), dl = zeros({P, nl});
    double pred = 0.0;
    bool ok;
    {
      nb::gil_scoped_release rel;
      ok = raycal::schur::step(A.data(), bg.data(), Bb.data(), Db.data(), lb.data(), nf, P, nl,
                               lam, dg.data(), dl.data(), pred);
    }
    if (!ok) return nb::none();
    return nb::make_tuple(dg, dl, pred);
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
  m.def("hat_sums", [](In G, In H, InI sizes) {
    if (G.ndim() != 3 || H.ndim() != 3 || G.shape(0) != H.shape(0) || G.shape(1) != H.shape(1))
      throw std::invalid_argument("G: (N, d, nf), H: (N, d, nl)");
    const size_t N = G.shape(0), d = G.shape(1), nf = G.shape(2), nl = H.shape(2);
    const size_t nb = sizes.shape(0);
    int64_t tot = 0;
    for (size_t b = 0; b < nb; ++b) {
      if (sizes.data()[b] < 0) throw std::invalid_argument("sizes must not be negative");
      tot += sizes.data()[b];
    }
    if (tot != static_cast<int64_t>(N)) throw std::invalid_argument("sizes must sum to N");
    Out A = zeros({nf, nf}), Bb = zeros({nb, nf, nl}), Db = zeros({nb, nl, nl});
    {
      nb::gil_scoped_release rel;
      raycal::hat::sums(G.data(), H.data(), N, d, nf, nl, sizes.data(), nb, A.data(), Bb.data(),
                        Db.data());
    }
    return nb::make_tuple(A, Bb, Db);
  }, "G"_a, "H"_a, "sizes"_a,
     "(A, Bb, Db) of data snooping's hat blocks (redundancy.py hat_blocks) in numpy's order.");
}
