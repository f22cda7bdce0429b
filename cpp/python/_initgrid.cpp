// raycal.core._initgrid: the per-point sums of the generic initialisation's centre-grid pass
// (cpp/include/raycal/centre_grid.hpp), called by src/raycal/calibrate/init.py
// _fit_at_centres_planar in place of its NumPy sums (the same bits; the NumPy pass is the
// reference where this module is not built).
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <algorithm>
#include <cstdint>
#include <stdexcept>
#include <vector>

#include "ndarray_io.hpp"
#include "raycal/centre_grid.hpp"

namespace nb = nanobind;
using namespace nb::literals;
namespace cg = raycal::centre_grid;

using raycal_py::In;
using raycal_py::InI;
using raycal_py::Out;
using raycal_py::zeros;

// segment starts (S + 1 entries: the last is N), non-decreasing, within [0, N]
static size_t check_starts(const InI& starts, size_t N) {
  if (starts.shape(0) < 1) throw std::invalid_argument("starts: at least one entry");
  const int64_t* s = starts.data();
  const size_t S = starts.shape(0) - 1;
  if (s[0] != 0 || s[S] != static_cast<int64_t>(N))
    throw std::invalid_argument("starts must run from 0 to the number of points");
  for (size_t k = 0; k < S; ++k)
    if (s[k + 1] <= s[k]) throw std::invalid_argument("every segment needs a point");
  return S;
}

static void check_1d(const In& a, size_t N, const char* name) {
  if (a.ndim() != 1 || a.shape(0) != N)
    throw std::invalid_argument(std::string(name) + ": one entry per point");
}

NB_MODULE(_initgrid, m) {
  m.doc() = "Per-point sums of the generic initialisation's centre-grid pass (init.py)";
  m.def("stage1", [](In u, In v, In x, In y, InI starts) {
    const size_t N = u.shape(0);
    check_1d(u, N, "u"); check_1d(v, N, "v"); check_1d(x, N, "x"); check_1d(y, N, "y");
    const size_t S = check_starts(starts, N);
    Out sc = zeros({S, 6}), G = zeros({S, 21});
    {
      nb::gil_scoped_release rel;
      cg::stage1(u.data(), v.data(), x.data(), y.data(), starts.data(), S, sc.data(), G.data());
    }
    return nb::make_tuple(sc, G);
  }, "u"_a, "v"_a, "x"_a, "y"_a, "starts"_a,
     "(sc (S, 6), G (S, 21)): per segment the column norms of the radial-constraint rows and "
     "the lower triangle of the Gram matrix of the column-scaled rows (numpy's sums).");
  m.def("flip_sums", [](In cand, In x, In y, In u, In v, InI starts) {
    const size_t N = x.shape(0);
    check_1d(x, N, "x"); check_1d(y, N, "y"); check_1d(u, N, "u"); check_1d(v, N, "v");
    const size_t S = check_starts(starts, N);
    if (cand.ndim() != 2 || cand.shape(0) != S || cand.shape(1) != 6)
      throw std::invalid_argument("cand: (S, 6) = c1x, c2x, tx, c1y, c2y, ty per segment");
    Out out = zeros({S});
    {
      nb::gil_scoped_release rel;
      cg::flip_sums(cand.data(), x.data(), y.data(), u.data(), v.data(), starts.data(), S,
                    out.data());
    }
    return out;
  }, "cand"_a, "x"_a, "y"_a, "u"_a, "v"_a, "starts"_a,
     "Σ (A u + B v) per segment, A = c1x x + c2x y + tx, B = c1y x + c2y y + ty.");
  m.def("stage2", [](In R, In Xl, In tt, In u, In v, In basis, In pp, InI starts) {
    const size_t N = u.shape(0);
    check_1d(u, N, "u"); check_1d(v, N, "v"); check_1d(pp, N, "pp");
    if (Xl.ndim() != 2 || Xl.shape(0) != N || Xl.shape(1) != 3)
      throw std::invalid_argument("Xl: (N, 3)");
    if (basis.ndim() != 2 || basis.shape(0) != N || basis.shape(1) != 4)
      throw std::invalid_argument("basis: (N, 4)");
    const size_t S = check_starts(starts, N);
    if (tt.ndim() != 2 || tt.shape(0) != S || tt.shape(1) != 2)
      throw std::invalid_argument("tt: (S, 2)");
    if (R.ndim() != 3 || R.shape(0) != S || R.shape(1) != 3 || R.shape(2) != 3)
      throw std::invalid_argument("R: (S, 3, 3)");
    Out MtM = zeros({S, 10}), Mm = zeros({S, 4}), Mb = zeros({S, 4}), mb = zeros({S}),
        bb = zeros({S});
    {
      nb::gil_scoped_release rel;
      cg::stage2(R.data(), Xl.data(), tt.data(), u.data(), v.data(), basis.data(), pp.data(),
                 starts.data(), S, MtM.data(), Mm.data(), Mb.data(), mb.data(), bb.data());
    }
    return nb::make_tuple(MtM, Mm, Mb, mb, bb);
  }, "R"_a, "Xl"_a, "tt"_a, "u"_a, "v"_a, "basis"_a, "pp"_a, "starts"_a,
     "(MtM (S, 10), Mm (S, 4), Mb (S, 4), mb (S,), bb (S,)): the stage-2 pieces of one pose "
     "candidate (rotation R, translation tt) per segment (numpy's sums).");
  m.def("basis", [](In p, size_t degree) {
    if (p.ndim() != 2 || p.shape(1) != 2 || degree < 1)
      throw std::invalid_argument("p: (N, 2), degree ≥ 1");
    const size_t N = p.shape(0);
    Out out = zeros({N, degree});
    {
      nb::gil_scoped_release rel;
      cg::basis(p.data(), N, degree, out.data());
    }
    return out;
  }, "p"_a, "degree"_a, "(1, ρ², …, ρ^degree) per point, ρ = |p| (init.py _stage2_basis).");
  m.def("joint_cost", [](In q, In X, In cs, double N, In a, In Rw, In tw, InI starts,
                         In basis) {
    const size_t n = q.shape(0);
    if (q.ndim() != 2 || q.shape(1) != 2 || X.ndim() != 2 || X.shape(0) != n || X.shape(1) != 3)
      throw std::invalid_argument("q: (N, 2), X: (N, 3)");
    const size_t S = check_starts(starts, n);
    if (cs.ndim() != 2 || cs.shape(1) != 2 || a.ndim() != 2 || a.shape(0) != cs.shape(0))
      throw std::invalid_argument("cs: (C, 2), a: (C, degree)");
    const size_t C = cs.shape(0);
    if (C == 0 || n % C != 0) throw std::invalid_argument("the points: K per centre");
    if (Rw.ndim() != 3 || Rw.shape(0) != S || Rw.shape(1) != 3 || Rw.shape(2) != 3 ||
        tw.ndim() != 2 || tw.shape(0) != S || tw.shape(1) != 3)
      throw std::invalid_argument("Rw: (S, 3, 3), tw: (S, 3)");
    if (basis.ndim() != 2 || basis.shape(0) != n || basis.shape(1) != a.shape(1))
      throw std::invalid_argument("basis: (N, degree)");
    Out cost = zeros({C});
    {
      nb::gil_scoped_release rel;
      cg::joint_cost(q.data(), X.data(), cs.data(), N, a.data(), a.shape(1), Rw.data(),
                     tw.data(), starts.data(), S, C, n / C, basis.data(), cost.data());
    }
    return cost;
  }, "q"_a, "X"_a, "cs"_a, "N"_a, "a"_a, "Rw"_a, "tw"_a, "starts"_a, "basis"_a,
     "The angular cost of each centre's polynomial and poses (init.py _joint_stage2_all).");
}
