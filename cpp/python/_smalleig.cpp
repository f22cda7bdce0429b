// raycal.core._smalleig: many small symmetric eigen-problems and polar factors at once
// (cpp/include/raycal/small_eig.hpp), for the generic initialisation's centre grid
// (src/raycal/calibrate/init.py); each output row comes with an ok flag, NumPy's LAPACK
// calls take the rows that are not ok.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <cstdint>
#include <stdexcept>

#include "ndarray_io.hpp"
#include "raycal/small_eig.hpp"

namespace nb = nanobind;
using namespace nb::literals;
namespace se = raycal::small_eig;

using raycal_py::In;
using raycal_py::Out;
using raycal_py::zeros;
using OutB = nb::ndarray<nb::numpy, uint8_t>;

static OutB zeros_u8(size_t n) {
  uint8_t* data = new uint8_t[std::max<size_t>(n, 1)]();
  nb::capsule owner(data, [](void* p) noexcept { delete[] static_cast<uint8_t*>(p); });
  size_t sh[1] = {n};
  return OutB(data, 1, sh, owner);
}

NB_MODULE(_smalleig, m) {
  m.doc() = "Small symmetric eigen-problems and 3x2 polar factors, many at a time";
  m.def("min_eigvec6", [](In G) {
    if (G.ndim() != 3 || G.shape(1) != 6 || G.shape(2) != 6)
      throw std::invalid_argument("G: (S, 6, 6) symmetric matrices");
    const size_t S = G.shape(0);
    Out v = zeros({S, 6});
    OutB ok = zeros_u8(S);
    {
      nb::gil_scoped_release rel;
      for (size_t k = 0; k < S; ++k)
        ok.data()[k] = se::min_eigvec<6>(G.data() + 36 * k, v.data() + 6 * k) ? 1 : 0;
    }
    return nb::make_tuple(v, ok);
  }, "G"_a, "Per (6, 6) symmetric matrix the unit eigenvector of its smallest eigenvalue "
            "(largest-magnitude entry positive) and an ok flag.");
  m.def("polar32", [](In A) {
    if (A.ndim() != 3 || A.shape(1) != 3 || A.shape(2) != 2)
      throw std::invalid_argument("A: (S, 3, 2) matrices");
    const size_t S = A.shape(0);
    Out P = zeros({S, 3, 2});
    OutB ok = zeros_u8(S);
    {
      nb::gil_scoped_release rel;
      for (size_t k = 0; k < S; ++k)
        ok.data()[k] = se::polar32(A.data() + 6 * k, P.data() + 6 * k) ? 1 : 0;
    }
    return nb::make_tuple(P, ok);
  }, "A"_a, "Per (3, 2) matrix its polar factor U Vt (thin SVD) and an ok flag.");
}
