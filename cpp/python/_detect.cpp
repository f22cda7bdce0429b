// raycal.core._detect: the point-symmetry corner refinement of raycal.detect.refine
// (refine_symmetric, interp="bspline") in compiled code, corners in one call. The Python
// reference is refine.py's NumPy implementation (used when this module is not built);
// tests/test_detect_native.py checks both agree.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/tuple.h>
#include <nanobind/stl/vector.h>

#include <cstdint>
#include <stdexcept>
#include <vector>

#include "raycal/symmetric_corner.hpp"

namespace nb = nanobind;
using namespace nb::literals;

using In2 = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using In1 = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
template <typename T>
using Out = nb::ndarray<nb::numpy, T>;

template <typename T>
static Out<T> make(std::vector<size_t> shape) {
  size_t n = 1;
  for (size_t s : shape) n *= s;
  T* data = new T[std::max<size_t>(n, 1)]();
  nb::capsule owner(data, [](void* p) noexcept { delete[] static_cast<T*>(p); });
  return Out<T>(data, shape.size(), shape.data(), owner);
}

NB_MODULE(_detect, m) {
  m.doc() = "Compiled chessboard-corner refinement by point symmetry, with covariance";
  m.def(
      "refine_symmetric",
      [](In2 img, In2 at, In2 pixels, In1 radius, In1 max_shift, In1 kern, double sigma_n,
         int max_iter, double tol, double settle, bool quadratic, bool inflate, bool want_cov,
         bool want_influence, int64_t rmax, double dof_div) {
        const size_t h = img.shape(0), w = img.shape(1), n = pixels.shape(0);
        if (at.shape(0) != h || at.shape(1) != w || pixels.shape(1) != 2 || radius.shape(0) != n ||
            max_shift.shape(0) != n || kern.shape(0) % 2 != 1 || h < 6 || w < 6)
          throw std::invalid_argument("refine_symmetric: inconsistent shapes");
        raycal::symcorner::Image im{img.data(), at.data(), (int64_t)h, (int64_t)w};
        raycal::symcorner::Options o;
        o.sigma_n = sigma_n;
        o.max_iter = max_iter;
        o.tol = tol;
        o.settle = settle;
        o.quadratic = quadratic;
        o.inflate = inflate;
        o.want_cov = want_cov;
        o.want_influence = want_influence && want_cov;
        o.rmax = rmax;
        o.kern.assign(kern.data(), kern.data() + kern.shape(0));
        o.dof_div = dof_div;
        const int64_t kr = ((int64_t)kern.shape(0) - 1) / 2;
        const size_t side = (size_t)(2 * (rmax + 4 + 1 + kr) + 1);
        auto px = make<double>({n, 2});
        auto ok = make<bool>({n});
        auto sres = make<double>({n});
        auto dof = make<double>({n});
        auto cov = make<double>({n, 2, 2});
        auto org = make<int64_t>({n, 2});
        auto inf = make<double>(o.want_influence ? std::vector<size_t>{n, 2, side, side}
                                                 : std::vector<size_t>{0, 2, side, side});
        const double *pp = pixels.data(), *rr = radius.data(), *ms = max_shift.data();
        double *po = px.data(), *so = sres.data(), *dd = dof.data(), *co = cov.data(), *io = inf.data();
        bool* oo = ok.data();
        int64_t* og = org.data();
        {
          nb::gil_scoped_release rel;
          raycal::symcorner::Refiner ref(im, o);
          raycal::symcorner::Result r;
          for (size_t i = 0; i < n; ++i) {
            ref.run(pp + 2 * i, rr[i], ms[i], r, o.want_influence ? io + i * 2 * side * side : nullptr);
            po[2 * i] = r.c[0];
            po[2 * i + 1] = r.c[1];
            oo[i] = r.ok;
            so[i] = r.sres;
            dd[i] = r.dof;
            for (int k = 0; k < 4; ++k) co[4 * i + k] = r.cov[k];
            og[2 * i] = r.origin[0];
            og[2 * i + 1] = r.origin[1];
          }
        }
        return nb::make_tuple(px, ok, sres, dof, cov, inf, org);
      },
      "img"_a, "at"_a, "pixels"_a, "radius"_a, "max_shift"_a, "kern"_a, "sigma_n"_a, "max_iter"_a,
      "tol"_a, "settle"_a, "quadratic"_a, "inflate"_a, "want_cov"_a, "want_influence"_a, "rmax"_a,
      "dof_div"_a);
}
