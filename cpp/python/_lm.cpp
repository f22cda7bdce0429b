// raycal.core._lm: one robust Levenberg–Marquardt run of the calibration problem in compiled
// code (cpp/include/raycal/lm_reprojection.hpp), called by src/raycal/solver/lm_native.py in
// place of the Python loop of src/raycal/solver/lm.py where the problem and the loss allow it.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <stdexcept>
#include <vector>

#include "raycal/lm_reprojection.hpp"

namespace nb = nanobind;
using namespace nb::literals;
namespace rl = raycal::lm;

using In = nb::ndarray<const double, nb::c_contig, nb::device::cpu>;
using InI = nb::ndarray<const int64_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using InB = nb::ndarray<const uint8_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Out = nb::ndarray<nb::numpy, double>;

static Out owned(const std::vector<double>& v, std::initializer_list<size_t> shape) {
  double* data = new double[std::max<size_t>(v.size(), 1)];
  std::copy(v.begin(), v.end(), data);
  nb::capsule owner(data, [](void* p) noexcept { delete[] static_cast<double*>(p); });
  std::vector<size_t> sh(shape);
  return Out(data, sh.size(), sh.data(), owner);
}

NB_MODULE(_lm, m) {
  m.doc() = "Compiled Levenberg-Marquardt run of the reprojection problem (lm.py's loop)";
  m.def("run", [](int kind, int n_params, In field, bool unrestricted, In g0, In lo, In hi,
                  InI free, In L0, In X, In q, InB mask, InI blocks, InI starts, InB active,
                  int loss, double c, double sigma, int max_iter, double tol, double lam,
                  int it0, int n_global, In Bw, InI wcol, In model, nb::object step) {
    if (kind == 0 && n_params != 9 && n_params != 12 && n_params != 16)
      throw std::invalid_argument("n_params must be 9, 12 or 16 (untilted Brown family)");
    if (kind == 1 && n_params != 8) throw std::invalid_argument("Kannala-Brandt has 8 parameters");
    if (kind != 0 && kind != 1) throw std::invalid_argument("kind must be 0 (Brown) or 1 (KB)");
    if (loss != 0 && loss != 1) throw std::invalid_argument("loss must be 0 (linear) or 1 (Huber)");
    const bool posed = model.ndim() == 1 && model.shape(0) > 0;
    if (posed && (static_cast<int>(model.shape(0)) != n_params || n_global != 6 || Bw.ndim() == 3))
      throw std::invalid_argument("a fixed model: n_params entries, the 6 pose parameters, no warp");
    if (!posed && n_global < n_params) throw std::invalid_argument("n_global < n_params");
    const size_t ng = static_cast<size_t>(n_global);
    if (g0.ndim() != 1 || g0.shape(0) != ng || lo.shape(0) != ng || hi.shape(0) != ng)
      throw std::invalid_argument("g, lo, hi must have n_global entries");
    if (L0.ndim() != 2 || (L0.shape(1) != 6 && L0.shape(1) != 0))
      throw std::invalid_argument("L must have shape (B, 6) or (B, 0)");
    const size_t nl = L0.shape(1);
    const size_t B = L0.shape(0), n = X.shape(0);
    if (X.ndim() != 2 || X.shape(1) != 3 || q.ndim() != 2 || q.shape(0) != n || q.shape(1) != 2 ||
        mask.shape(0) != n || active.shape(0) != B || starts.shape(0) != blocks.shape(0) + 1)
      throw std::invalid_argument("inconsistent shapes");
    if (field.ndim() != 1 || field.shape(0) != 3) throw std::invalid_argument("field: 3 entries");
    rl::Problem pr;
    pr.kind = kind;
    pr.n_params = n_params;
    pr.n_global = n_global;
    if (Bw.ndim() == 3) {
      if (Bw.shape(0) != n || Bw.shape(1) != 3 || wcol.shape(0) != n)
        throw std::invalid_argument("Bw must have shape (N, 3, k) and wcol (N,)");
      pr.nwp = Bw.shape(2);
      pr.Bw = Bw.data();
      pr.wcol = wcol.data();
      for (size_t k = 0; k < n; ++k)
        if (pr.wcol[k] >= 0 && n_params + pr.wcol[k] + static_cast<int64_t>(pr.nwp) > n_global)
          throw std::invalid_argument("wcol outside the warp parameters");
    } else if (!posed && n_global != n_params) {
      throw std::invalid_argument("extra global parameters need a warp basis Bw");
    }
    if (posed) {
      if (L0.shape(1) != 0) throw std::invalid_argument("a fixed model has no local parameters");
      pr.model = model.data();
    }
    pr.unrestricted = unrestricted;
    pr.field.cx = field.data()[0];
    pr.field.cy = field.data()[1];
    pr.field.r = field.data()[2];
    pr.n = n;
    pr.nl = nl;
    pr.X = X.data();
    pr.q = q.data();
    pr.mask = mask.data();
    pr.blocks.assign(blocks.data(), blocks.data() + blocks.shape(0));
    pr.starts.assign(starts.data(), starts.data() + starts.shape(0));
    pr.free.assign(free.data(), free.data() + free.shape(0));
    for (int64_t b : pr.blocks)
      if (b < 0 || static_cast<size_t>(b) >= B) throw std::invalid_argument("block outside L");
    if (pr.starts.front() != 0 || pr.starts.back() != static_cast<int64_t>(n))
      throw std::invalid_argument("starts must run from 0 to the number of points");
    for (size_t i = 0; i + 1 < pr.starts.size(); ++i)
      if (pr.starts[i] > pr.starts[i + 1]) throw std::invalid_argument("starts must not decrease");
    for (int64_t j : pr.free)
      if (j < 0 || static_cast<size_t>(j) >= ng) throw std::invalid_argument("free index");
    pr.lo.assign(lo.data(), lo.data() + ng);
    pr.hi.assign(hi.data(), hi.data() + ng);
    pr.loss = loss;
    pr.c = c;
    pr.sigma = sigma;
    std::vector<double> g(g0.data(), g0.data() + ng), L(L0.data(), L0.data() + nl * B);
    std::vector<uint8_t> act(active.data(), active.data() + B);
    rl::Run out;
    rl::State st;
    const size_t nf = pr.free.size();
    // the step where the compiled factorisation fails: step(A, bg, Bb, Db, lb, lam) →
    // (dg, dl, pred) or None (lm.py _step's NumPy fallbacks on this state's normal equations)
    rl::StepFallback fb = nullptr;
    if (!step.is_none()) {
      fb = [&step, nf, nl](const rl::State& s, double lam_, std::vector<double>& dg,
                            std::vector<double>& dl, double& pred) -> bool {
        nb::gil_scoped_acquire acq;
        const size_t Q = s.pb.size();
        nb::object res = step(owned(s.A, {nf, nf}), owned(s.bg, {nf}), owned(s.Bb, {Q, nf, nl}),
                              owned(s.Db, {Q, nl, nl}), owned(s.lb, {Q, nl}), lam_);
        if (res.is_none()) return false;
        nb::tuple t = nb::cast<nb::tuple>(res);
        auto a = nb::cast<nb::ndarray<const double, nb::c_contig, nb::device::cpu>>(t[0]);
        auto b = nb::cast<nb::ndarray<const double, nb::c_contig, nb::device::cpu>>(t[1]);
        dg.assign(a.data(), a.data() + a.size());
        dl.assign(b.data(), b.data() + b.size());
        pred = nb::cast<double>(t[2]);
        return true;
      };
    }
    {
      nb::gil_scoped_release rel;
      out = rl::run(pr, g, L, B, act, max_iter, tol, lam, st, it0, fb);
    }
    // the state at (g, L): lm.py's _Raw and _State pieces
    const size_t Q = st.pb.size();
    nb::dict state;
    state["r"] = owned(st.r, {n, 2});
    state["Jg"] = owned(st.Jg, {n, 2, ng});
    state["Jl"] = nl ? owned(st.Jl, {n, 2, 6}) : owned({}, {n, 2, 0});
    state["wn"] = owned(st.wn, {n});
    state["cost"] = st.cost;
    state["n"] = st.n;
    state["A"] = owned(st.A, {nf, nf});
    state["bg"] = owned(st.bg, {nf});
    state["Bb"] = owned(st.Bb, {Q, nf, nl});
    state["Db"] = owned(st.Db, {Q, nl, nl});
    state["lb"] = owned(st.lb, {Q, nl});
    std::vector<double> pb(st.pb.begin(), st.pb.end());
    state["pb"] = owned(pb, {pb.size()});
    return nb::make_tuple(owned(g, {ng}), owned(L, {B, nl}), out.it, out.converged, out.lam,
                          static_cast<int>(out.status), state);
  }, "kind"_a, "n_params"_a, "field"_a, "unrestricted"_a, "g"_a, "lo"_a, "hi"_a, "free"_a,
     "L"_a, "X"_a, "q"_a, "mask"_a, "blocks"_a, "starts"_a, "active"_a, "loss"_a, "c"_a,
     "sigma"_a, "max_iter"_a, "tol"_a, "lam"_a, "it0"_a, "n_global"_a, "Bw"_a, "wcol"_a, "model"_a,
     "step"_a = nb::none(),
     "(g, L, iterations, converged, lam, status) of levenberg_marquardt (lm.py) from iteration "
     "it0 with damping lam; where a Cholesky factorisation fails, step(A, bg, Bb, Db, lb, lam) "
     "gives (dg, dl, pred) or None; without step, status 1: it failed at iteration `iterations` "
     "(the caller continues there in Python).");
}
