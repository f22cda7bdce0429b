// raycal free-function tables: evaluate a separable field (001 Eq 4.16-4.17) from look-up tables.
// Header-only, dependency-free C++17 (embeddable: no Python, no OpenCV, no allocation in the
// per-point functions).
//
//   dx(x, y) = sum_i LHx_i(x) * LV_i(y),   dy(x, y) = sum_i LHy_i(x) * LV_i(y),   i < n
//
// Tables are sampled at step s on cell-centred nodes x_k = (k + 1/2) s - 1/2, k < ceil(W/s), and
// linearly interpolated between nodes (linear extrapolation from the end nodes up to one step
// beyond the image border, [-1/2 - s, W - 1/2 + s], constant beyond) -- exactly the arithmetic of
// raycal.calibrate.ff_tables.SeparableTables. Layout: lhx[k * n + i], lhy[k * n + i],
// lv[l * n + i] (float32, row-major), so one node's n values are contiguous.
//
// Cost: a single point takes 2n multiply-adds per coordinate after the two interpolations
// (eval_point). Whole rows are cheaper (row_offsets): the n-term dot products are done once per
// node column (n * ceil(W/s) MACs per row and component), then each pixel is a linear interpolation.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstddef>

namespace raycal {
namespace ff {

struct Tables {
  int width = 0, height = 0;  // domain in pixels
  int step = 1;               // table step s
  int n = 0;                  // number of terms
  int ncol = 0, nrow = 0;     // ceil(W/s), ceil(H/s)
  const float* lhx = nullptr; // ncol * n
  const float* lhy = nullptr; // ncol * n
  const float* lv = nullptr;  // nrow * n
};

inline int n_nodes(int length, int step) { return (length + step - 1) / step; }

inline Tables make_tables(int width, int height, int step, int n, const float* lhx, const float* lhy,
                          const float* lv) {
  Tables t;
  t.width = width; t.height = height; t.step = step; t.n = n;
  t.ncol = n_nodes(width, step); t.nrow = n_nodes(height, step);
  t.lhx = lhx; t.lhy = lhy; t.lv = lv;
  return t;
}

// Index i0 and weight t of the linear interpolation along one axis at pixel coordinate c.
inline void axis_weight(double c, int length, int step, int count, int& i0, double& t) {
  if (count < 2) { i0 = 0; t = 0.0; return; }
  double cc = std::min(std::max(c, -0.5 - step), length - 0.5 + step);
  double k = (cc + 0.5) / step - 0.5;
  int i = static_cast<int>(std::floor(k));
  i = std::min(std::max(i, 0), count - 2);
  i0 = i;
  t = k - i;
}

// Interpolated LV row at y (n values).
inline void lv_at(const Tables& T, double y, float* out) {
  int l; double t;
  axis_weight(y, T.height, T.step, T.nrow, l, t);
  const float* a = T.lv + static_cast<size_t>(l) * T.n;
  const float* b = (T.nrow > 1) ? a + T.n : a;
  const float ft = static_cast<float>(t);
  for (int i = 0; i < T.n; ++i) out[i] = a[i] + ft * (b[i] - a[i]);
}

// One point: the field (dx, dy) at (x, y). 2n multiply-adds per coordinate.
inline void eval_point(const Tables& T, double x, double y, double& dx, double& dy) {
  int l, k; double ty, tx;
  axis_weight(y, T.height, T.step, T.nrow, l, ty);
  axis_weight(x, T.width, T.step, T.ncol, k, tx);
  const float* va = T.lv + static_cast<size_t>(l) * T.n;
  const float* vb = (T.nrow > 1) ? va + T.n : va;
  const float* xa = T.lhx + static_cast<size_t>(k) * T.n;
  const float* xb = (T.ncol > 1) ? xa + T.n : xa;
  const float* ya = T.lhy + static_cast<size_t>(k) * T.n;
  const float* yb = (T.ncol > 1) ? ya + T.n : ya;
  double sxa = 0, sxb = 0, sya = 0, syb = 0;
  for (int i = 0; i < T.n; ++i) {
    double v = va[i] + ty * (static_cast<double>(vb[i]) - va[i]);
    sxa += xa[i] * v; sxb += xb[i] * v;
    sya += ya[i] * v; syb += yb[i] * v;
  }
  dx = sxa + tx * (sxb - sxa);
  dy = sya + tx * (syb - sya);
}

// Node values of one row y: dxn[k], dyn[k] for k < ncol (lvbuf: n floats of scratch).
inline void row_nodes(const Tables& T, double y, float* lvbuf, float* dxn, float* dyn) {
  lv_at(T, y, lvbuf);
  const int n = T.n;
  for (int k = 0; k < T.ncol; ++k) {
    const float* a = T.lhx + static_cast<size_t>(k) * n;
    const float* b = T.lhy + static_cast<size_t>(k) * n;
    float sx = 0.f, sy = 0.f;
    for (int i = 0; i < n; ++i) { sx += a[i] * lvbuf[i]; sy += b[i] * lvbuf[i]; }
    dxn[k] = sx; dyn[k] = sy;
  }
}

// Node values of table row l (not interpolated): dxn[k] = sum_i LHx[k][i] LV[l][i], same for dy.
inline void node_row(const Tables& T, int l, float* dxn, float* dyn) {
  const int n = T.n;
  const float* v = T.lv + static_cast<size_t>(l) * n;
  for (int k = 0; k < T.ncol; ++k) {
    const float* a = T.lhx + static_cast<size_t>(k) * n;
    const float* b = T.lhy + static_cast<size_t>(k) * n;
    float sx = 0.f, sy = 0.f;
    for (int i = 0; i < n; ++i) { sx += a[i] * v[i]; sy += b[i] * v[i]; }
    dxn[k] = sx; dyn[k] = sy;
  }
}

// Per-pixel offsets of the output pixels x = x0 .. x0 + count - 1 of one row from its node values
// (linear interpolation between node columns; x0 + count <= T.width).
inline void row_offsets(const Tables& T, const float* dxn, const float* dyn, int x0, int count,
                        float* dx, float* dy) {
  const int s = T.step;
  const float inv = 1.0f / s;
  if (T.ncol < 2) {
    for (int j = 0; j < count; ++j) { dx[j] = dxn[0]; dy[j] = dyn[0]; }
    return;
  }
  for (int j = 0; j < count; ++j) {
    const int x = x0 + j;
    // k = (x + 0.5)/s - 0.5 ; interval index clamped to [0, ncol - 2]
    const float kf = (x + 0.5f) * inv - 0.5f;
    int k = static_cast<int>(std::floor(kf));
    k = k < 0 ? 0 : (k > T.ncol - 2 ? T.ncol - 2 : k);
    const float t = kf - k;
    dx[j] = dxn[k] + t * (dxn[k + 1] - dxn[k]);
    dy[j] = dyn[k] + t * (dyn[k + 1] - dyn[k]);
  }
}

// Apply: distorted = p + field(p) (U2D tables) or undistorted = p + field(p) (D2U tables) for
// count points xy[2 * j], xy[2 * j + 1] -> out (may alias xy).
inline void apply_points(const Tables& T, const double* xy, double* out, size_t count) {
  for (size_t j = 0; j < count; ++j) {
    double dx, dy;
    eval_point(T, xy[2 * j], xy[2 * j + 1], dx, dy);
    out[2 * j] = xy[2 * j] + dx;
    out[2 * j + 1] = xy[2 * j + 1] + dy;
  }
}

}  // namespace ff
}  // namespace raycal
