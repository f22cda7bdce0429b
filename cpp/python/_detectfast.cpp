// Compiled helpers of the chessboard detector: its checks (raycal.detect.refine.xjunction_ok) and
// the blur x curvature correction of refine_grid (chessboard._line_geometry + refine.blur_curvature_shift).
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <algorithm>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <vector>

#include "raycal/blur_shift.hpp"
#include "raycal/xjunction.hpp"

namespace nb = nanobind;
using namespace nb::literals;

using In2 = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using In1 = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using In3 = nb::ndarray<const double, nb::ndim<3>, nb::c_contig, nb::device::cpu>;
using InB2 = nb::ndarray<const bool, nb::ndim<2>, nb::c_contig, nb::device::cpu>;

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
  m.def(
      "blur_shift_grid",
      [](In2 img, In3 px, InB2 ok, In1 rad) {
        const int64_t h = (int64_t)img.shape(0), w = (int64_t)img.shape(1);
        const int64_t rows = (int64_t)px.shape(0), cols = (int64_t)px.shape(1), n = rows * cols;
        if (px.shape(2) != 2 || (int64_t)ok.shape(0) != rows || (int64_t)ok.shape(1) != cols ||
            (int64_t)rad.shape(0) != n || h < 5 || w < 5)
          throw std::invalid_argument("blur_shift_grid: inconsistent shapes");
        double* d = new double[std::max<int64_t>(3 * n, 1)];
        nb::capsule own(d, [](void* p) noexcept { delete[] static_cast<double*>(p); });
        const double *im = img.data(), *p = px.data(), *r = rad.data();
        const bool* o = ok.data();
        {
          nb::gil_scoped_release rel;
          const double nan = std::numeric_limits<double>::quiet_NaN();
          std::vector<double> g((size_t)(2 * n)), t((size_t)(4 * n)), kn((size_t)(4 * n));
          for (int64_t i = 0; i < n; ++i) {
            g[2 * i] = o[i] ? p[2 * i] : nan;
            g[2 * i + 1] = o[i] ? p[2 * i + 1] : nan;
          }
          raycal::blurshift::line_geometry(g.data(), rows, cols, t.data(), kn.data());
          for (int64_t i = 0; i < n; ++i)
            raycal::blurshift::corner_shift(im, h, w, p + 2 * i, t.data() + 4 * i, kn.data() + 4 * i, r[i],
                                            d + 2 * i, d + 2 * n + i);
        }
        size_t flat[1] = {(size_t)(3 * n)};     // d (n, 2) followed by s2 (n)
        return nb::ndarray<nb::numpy, double>(d, 1, flat, own);
      },
      "img"_a, "px"_a, "ok"_a, "rad"_a,
      "Blur x curvature shifts of a grid px (rows, cols, 2) whose good corners are ok (rows, cols), "
      "windows rad (rows*cols): flat (3 N,) = d (N, 2) then sigma^2 (N,)");
}
