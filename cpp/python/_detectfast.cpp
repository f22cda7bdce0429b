// Compiled helpers of the chessboard detector's checks (raycal.detect.refine.xjunction_ok).
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <cstdint>
#include <stdexcept>
#include <vector>

#include "raycal/xjunction.hpp"

namespace nb = nanobind;
using namespace nb::literals;

using In2 = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using In1 = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;

NB_MODULE(_detectfast, m) {
  m.doc() = "Compiled checks of the chessboard detector (X-junction ring test)";
  m.def(
      "ring_test",
      [](In2 img, In2 pixels, In1 rho, In1 ct, In1 st, double min_range) {
        const int64_t h = (int64_t)img.shape(0), w = (int64_t)img.shape(1);
        const size_t n = pixels.shape(0), na = ct.shape(0);
        if (pixels.shape(1) != 2 || rho.shape(0) != n || st.shape(0) != na || na < 2 || h < 2 || w < 2)
          throw std::invalid_argument("ring_test: inconsistent shapes");
        bool* ok = new bool[std::max<size_t>(n, 1)]();
        nb::capsule own_ok(ok, [](void* p) noexcept { delete[] static_cast<bool*>(p); });
        const double *im = img.data(), *pp = pixels.data(), *rr = rho.data(), *c = ct.data(), *s = st.data();
        {
          nb::gil_scoped_release rel;
          std::vector<double> v(na);
          for (size_t i = 0; i < n; ++i)
            ok[i] = raycal::xjunction::ring_test(im, h, w, pp[2 * i], pp[2 * i + 1], rr[i], c, s, (int)na,
                                                 min_range, v.data());
        }
        size_t shape[1] = {n};
        return nb::ndarray<nb::numpy, bool>(ok, 1, shape, own_ok);
      },
      "img"_a, "pixels"_a, "rho"_a, "ct"_a, "st"_a, "min_range"_a,
      "Ring test of xjunction_ok for points (N, 2) with ring radii (N,): ok (N,)");
}
