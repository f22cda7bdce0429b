// raycal.core._info: build information of the compiled core.
#include <nanobind/nanobind.h>
#include <nanobind/stl/string.h>
#include <string>
#include "raycal/version.hpp"

namespace nb = nanobind;

NB_MODULE(_info, m) {
  m.doc() = "build information of raycal's C++ core";
  m.def("version", []() { return std::string(raycal::version); });
  m.def("default_threads", &raycal::default_threads, "hardware threads the runtime uses by default");
}
