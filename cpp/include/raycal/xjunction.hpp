// The ring test of raycal.detect.refine.xjunction_ok, compiled: the intensity on a ring of
// radius rho around each point (bilinear, on the raw image), classified dark/bright at the
// midpoint of its range, must change class exactly four times and the range must exceed
// min_range. The arithmetic is the NumPy reference's, operation for operation (no FMA: this
// header is compiled for the baseline instruction set), so the verdicts are identical
// (tests/test_detect_fast.py).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace raycal {
namespace xjunction {

// one point; ct, st: cos and sin of the n ring angles; v: n doubles of work space
inline bool ring_test(const double* img, int64_t h, int64_t w, double cx, double cy, double rho,
                      const double* ct, const double* st, int n, double min_range, double* v) {
  bool inside = true;
  double lo = 0, hi = 0;
  for (int i = 0; i < n; ++i) {
    const double x = cx + rho * ct[i], y = cy + rho * st[i];
    inside = inside && x >= 0 && x < (double)(w - 1) && y >= 0 && y < (double)(h - 1);
    const double xc = std::min(std::max(x, 0.0), (double)w - 1.000001);
    const double yc = std::min(std::max(y, 0.0), (double)h - 1.000001);
    int64_t x0 = (int64_t)std::floor(xc), y0 = (int64_t)std::floor(yc);
    x0 = std::min(std::max<int64_t>(x0, 0), w - 2);
    y0 = std::min(std::max<int64_t>(y0, 0), h - 2);
    const double fx = xc - (double)x0, fy = yc - (double)y0;
    const double w00 = (1 - fx) * (1 - fy), w10 = fx * (1 - fy), w01 = (1 - fx) * fy, w11 = fx * fy;
    const double* p = img + y0 * w + x0;
    const double s = w00 * p[0] + w10 * p[1] + w01 * p[w] + w11 * p[w + 1];
    v[i] = s;
    if (i == 0 || s < lo) lo = s;
    if (i == 0 || s > hi) hi = s;
  }
  const double mid = 0.5 * (lo + hi);
  int changes = 0;
  for (int i = 0; i < n; ++i) changes += (v[i] > mid) != (v[(i + n - 1) % n] > mid);
  return inside && changes == 4 && hi - lo > min_range;
}

}  // namespace xjunction
}  // namespace raycal
