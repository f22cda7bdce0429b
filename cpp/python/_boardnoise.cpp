// raycal.core._boardnoise: the flat-region noise residuals and their lag products of
// raycal.detect.covariance.noise_autocov (cpp/include/raycal/board_noise.hpp), one compiled pass
// over the cropped region instead of a dozen NumPy/OpenCV passes.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/tuple.h>

#include <cstdint>
#include <stdexcept>

#include "raycal/board_noise.hpp"

namespace nb = nanobind;
using namespace nb::literals;

NB_MODULE(_boardnoise, m) {
  m.doc() = "Compiled noise autocovariance residuals on the flat parts of a board";
  // (c (2L+1, 2L+1), nflat, nbar) for the cropped image f and region mask (see noise_autocov)
  m.def(
      "flat_noise",
      // f and reg may be crops of larger arrays (rows strided, pixels contiguous): read in place
      [](nb::ndarray<const double, nb::ndim<2>, nb::device::cpu> f,
         nb::ndarray<const uint8_t, nb::ndim<2>, nb::device::cpu> reg, int64_t lag) {
        const int64_t h = (int64_t)f.shape(0), w = (int64_t)f.shape(1);
        if ((int64_t)reg.shape(0) != h || (int64_t)reg.shape(1) != w || lag < 0 || h < 2 * lag + 1 ||
            w < 2 * lag + 1)
          throw std::invalid_argument("flat_noise: f and region of one shape, larger than the lags");
        if ((w > 1 && (f.stride(1) != 1 || reg.stride(1) != 1)) || f.stride(0) < w || reg.stride(0) < w)
          throw std::invalid_argument("flat_noise: f and region need contiguous rows");
        raycal::boardnoise::FlatNoise r;
        {
          nb::gil_scoped_release rel;
          r = raycal::boardnoise::flat_noise(f.data(), reg.data(), h, w, lag, (int64_t)f.stride(0),
                                             (int64_t)reg.stride(0));
        }
        const size_t L = (size_t)(2 * lag + 1);
        double* data = new double[L * L];
        for (size_t i = 0; i < L * L; ++i) data[i] = r.c[i];
        nb::capsule owner(data, [](void* p) noexcept { delete[] static_cast<double*>(p); });
        size_t shape[2] = {L, L};
        return nb::make_tuple(nb::ndarray<nb::numpy, double>(data, 2, shape, owner), r.nflat, r.nbar);
      },
      "f"_a, "region"_a, "lag"_a);
}
