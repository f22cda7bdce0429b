// raycal C++ core: version and platform queries. Header-only, no dependencies.
#pragma once
#include <thread>

namespace raycal {
inline constexpr const char* version = "0.1.0";
// Number of worker threads the runtime uses by default (at least 1).
inline unsigned default_threads() {
  unsigned n = std::thread::hardware_concurrency();
  return n ? n : 1u;
}
}  // namespace raycal
