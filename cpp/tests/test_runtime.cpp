// Pure C++ tests of the runtime headers (no Python, no OpenCV): g++ -std=c++17 -O2 -I cpp/include.
// Run by tests/test_runtime_cpp.py. Exit status 0 = all passed; each failure prints one line.
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <vector>

#include "raycal/directions.hpp"
#include "raycal/ff_tables.hpp"
#include "raycal/rectify.hpp"

using namespace raycal;
static int failures = 0;
#define CHECK(cond, ...)                                   \
  do {                                                     \
    if (!(cond)) {                                         \
      ++failures;                                          \
      std::printf("FAIL %s:%d: ", __FILE__, __LINE__);     \
      std::printf(__VA_ARGS__);                            \
      std::printf("\n");                                   \
    }                                                      \
  } while (0)

struct Tab {
  int W, H, s, n;
  std::vector<float> lhx, lhy, lv;
  ff::Tables t;
  Tab(int W_, int H_, int s_, int n_) : W(W_), H(H_), s(s_), n(n_) {
    int nc = ff::n_nodes(W, s), nr = ff::n_nodes(H, s);
    lhx.assign(static_cast<size_t>(nc) * n, 0.f); lhy = lhx; lv.assign(static_cast<size_t>(nr) * n, 0.f);
    t = ff::make_tables(W, H, s, n, lhx.data(), lhy.data(), lv.data());
  }
  // constant field (cx, cy): term 0 with LV = 1
  void constant(float cx, float cy) {
    for (int l = 0; l < t.nrow; ++l) lv[static_cast<size_t>(l) * n] = 1.f;
    for (int k = 0; k < t.ncol; ++k) { lhx[static_cast<size_t>(k) * n] = cx; lhy[static_cast<size_t>(k) * n] = cy; }
  }
};

static double node(int k, int s) { return (k + 0.5) * s - 0.5; }

static void test_eval_point() {
  // field that is linear in x and y per term is reproduced exactly by the linear interpolation
  Tab T(64, 48, 4, 3);
  for (int k = 0; k < T.t.ncol; ++k) {
    double x = node(k, 4);
    for (int i = 0; i < 3; ++i) { T.lhx[k * 3 + i] = float(0.01 * x + i); T.lhy[k * 3 + i] = float(-0.02 * x + 0.5 * i); }
  }
  for (int l = 0; l < T.t.nrow; ++l) {
    double y = node(l, 4);
    for (int i = 0; i < 3; ++i) T.lv[l * 3 + i] = float(0.1 * (i + 1) + 0.001 * y * i);
  }
  double worst = 0;
  for (double y = 2.0; y < 45.0; y += 3.3)
    for (double x = 2.0; x < 61.0; x += 2.7) {
      double dx, dy, ex = 0, ey = 0;
      ff::eval_point(T.t, x, y, dx, dy);
      for (int i = 0; i < 3; ++i) {
        double v = 0.1 * (i + 1) + 0.001 * y * i;
        ex += (0.01 * x + i) * v; ey += (-0.02 * x + 0.5 * i) * v;
      }
      worst = std::fmax(worst, std::fmax(std::fabs(dx - ex), std::fabs(dy - ey)));
    }
  CHECK(worst < 1e-5, "eval_point bilinear reproduction error %g", worst);
}

template <class T>
static std::vector<T> pattern(int W, int H, int C, int scale) {
  std::vector<T> v(static_cast<size_t>(W) * H * C);
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x)
      for (int c = 0; c < C; ++c)
        v[(static_cast<size_t>(y) * W + x) * C + c] = static_cast<T>(((x * 7 + y * 13 + c * 50) % 256) * scale);
  return v;
}

template <class T>
static void test_shift(int C, int threads, int scale) {
  const int W = 67, H = 41;
  Tab tab(W, H, 4, 2);
  tab.constant(2.0f, 1.0f);     // source = output + (2, 1): an exact integer shift
  auto src = pattern<T>(W, H, C, scale);
  std::vector<T> dst(src.size(), 7);
  ImageView<const T> s; s.data = src.data(); s.width = W; s.height = H; s.channels = C; s.stride = W * C;
  ImageView<T> d; d.data = dst.data(); d.width = W; d.height = H; d.channels = C; d.stride = W * C;
  CHECK(rectify<T>(tab.t, s, d, nullptr, T(3), threads), "rectify refused valid arguments");
  int bad = 0;
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x)
      for (int c = 0; c < C; ++c) {
        const T got = dst[(static_cast<size_t>(y) * W + x) * C + c];
        const bool inside = x + 2 <= W - 1 && y + 1 <= H - 1;
        const T want = inside ? src[(static_cast<size_t>(y + 1) * W + x + 2) * C + c] : T(3);
        bad += got != want;
      }
  CHECK(bad == 0, "integer shift (C=%d, threads=%d, %zu-byte): %d wrong samples", C, threads, sizeof(T), bad);
}

template <class T>
static void test_half(int C, int scale) {
  // a shift of (0.5, 0.25): bilinear value = exact weighted mean, rounded half up
  const int W = 50, H = 30;
  Tab tab(W, H, 5, 1);
  tab.constant(0.5f, 0.25f);
  auto src = pattern<T>(W, H, C, scale);
  std::vector<T> dst(src.size());
  ImageView<const T> s; s.data = src.data(); s.width = W; s.height = H; s.channels = C; s.stride = W * C;
  ImageView<T> d; d.data = dst.data(); d.width = W; d.height = H; d.channels = C; d.stride = W * C;
  rectify<T>(tab.t, s, d, nullptr, T(0), 1);
  double worst = 0;
  for (int y = 0; y + 1 < H - 1; ++y)
    for (int x = 0; x + 1 < W - 1; ++x)
      for (int c = 0; c < C; ++c) {
        auto at = [&](int xx, int yy) { return double(src[(static_cast<size_t>(yy) * W + xx) * C + c]); };
        double top = 0.5 * (at(x, y) + at(x + 1, y)), bot = 0.5 * (at(x, y + 1) + at(x + 1, y + 1));
        double ref = 0.75 * top + 0.25 * bot;
        worst = std::fmax(worst, std::fabs(dst[(static_cast<size_t>(y) * W + x) * C + c] - ref));
      }
  CHECK(worst <= 0.5 + 1e-9, "bilinear (C=%d, %zu-byte) differs from the exact mean by %g", C, sizeof(T), worst);
}

static void test_threads_identical() {
  const int W = 200, H = 150;
  Tab tab(W, H, 4, 4);
  for (size_t i = 0; i < tab.lhx.size(); ++i) { tab.lhx[i] = float(std::sin(0.1 * i)); tab.lhy[i] = float(std::cos(0.07 * i)); }
  for (size_t i = 0; i < tab.lv.size(); ++i) tab.lv[i] = float(0.5 * std::cos(0.05 * i));
  for (int C : {1, 3}) {
    auto src = pattern<uint8_t>(W, H, C, 1);
    std::vector<uint8_t> a(src.size()), b(src.size());
    ImageView<const uint8_t> s; s.data = src.data(); s.width = W; s.height = H; s.channels = C; s.stride = W * C;
    ImageView<uint8_t> d1; d1.data = a.data(); d1.width = W; d1.height = H; d1.channels = C; d1.stride = W * C;
    ImageView<uint8_t> d2 = d1; d2.data = b.data();
    rectify<uint8_t>(tab.t, s, d1, nullptr, 0, 1);
    rectify<uint8_t>(tab.t, s, d2, nullptr, 0, 3);
    CHECK(a == b, "multi-threaded output differs from single-threaded (C=%d)", C);
    // the dense maps reproduce the same sampling positions
    std::vector<float> mx(W * H), my(W * H);
    dense_maps(tab.t, mx.data(), my.data());
    double dx, dy;
    ff::eval_point(tab.t, 17, 33, dx, dy);
    CHECK(std::fabs(mx[33 * W + 17] - (17 + dx)) < 1e-4 && std::fabs(my[33 * W + 17] - (33 + dy)) < 1e-4,
          "dense map (%g, %g) vs eval_point (%g, %g)", mx[33 * W + 17], my[33 * W + 17], 17 + dx, 33 + dy);
  }
}

// A strongly curved map (barrel-like: output rows cross source rows every few pixels, a scale
// from ~0.6 to ~1.3, parts of the output mapping outside the source): every output sample is
// the float64 bilinear value at the dense map's position within the rounding (0.5 + 1e-3), or
// the fill where that position is outside [0, W-1] x [0, H-1]. Checks the SIMD fast paths
// (window per block across two source rows) against the plain formula, mono and RGB, widths
// that are not multiples of 8, one and three threads.
static void test_curved_map_vs_reference() {
  for (int W : {203, 96}) {
    const int H = 77;
    Tab tab(W, H, 3, 3);
    const double cx = 0.5 * (W - 1), cy = 0.5 * (H - 1), r2max = cx * cx + cy * cy;
    for (int k = 0; k < tab.t.ncol; ++k) {
      const double x = node(k, 3) - cx;
      // dx = a x + b x^3 + c x y^2 ; dy = a' y + b' y x^2 + c' y^3 as 3 separable terms
      tab.lhx[k * 3 + 0] = float(-0.25 * x * x * x / r2max);  tab.lhy[k * 3 + 0] = float(0.1 * x);
      tab.lhx[k * 3 + 1] = float(-0.25 * x / r2max);          tab.lhy[k * 3 + 1] = float(-0.25 * x * x / r2max);
      tab.lhx[k * 3 + 2] = float(0.05 * x);                    tab.lhy[k * 3 + 2] = float(1.0);
    }
    for (int l = 0; l < tab.t.nrow; ++l) {
      const double y = node(l, 3) - cy;
      tab.lv[l * 3 + 0] = 1.f;
      tab.lv[l * 3 + 1] = float(y * y);
      tab.lv[l * 3 + 2] = float(-0.2 * y * y * y / r2max + 0.3);
    }
    // the term products: dx = -0.25 (x^3 + x y^2)/r2 + 0.05 x (-0.2 y^3/r2 + 0.3) and
    // dy = 0.1 x - 0.25 x^2 y^2 / r2 + (-0.2 y^3 / r2 + 0.3): curved rows, shifted source
    std::vector<float> mx(static_cast<size_t>(W) * H), my(mx.size());
    dense_maps(tab.t, mx.data(), my.data());
    for (int C : {1, 3}) {
      auto src = pattern<uint8_t>(W, H, C, 1);
      for (auto& v : src) v = static_cast<uint8_t>((v * 37 + 11) % 256);   // large neighbour differences
      for (int th : {1, 3}) {
        std::vector<uint8_t> dst(src.size(), 1);
        ImageView<const uint8_t> s; s.data = src.data(); s.width = W; s.height = H; s.channels = C; s.stride = W * C;
        ImageView<uint8_t> d; d.data = dst.data(); d.width = W; d.height = H; d.channels = C; d.stride = W * C;
        rectify<uint8_t>(tab.t, s, d, nullptr, uint8_t(5), th);
        double worst = 0; int wrong_fill = 0, crossings = 0, inside = 0;
        for (int y = 0; y < H; ++y)
          for (int x = 0; x < W; ++x) {
            const double sx = mx[y * W + x], sy = my[y * W + x];
            if (x > 0 && std::floor(sy) != std::floor(my[y * W + x - 1])) ++crossings;
            const bool in = sx >= 0 && sy >= 0 && sx <= W - 1 && sy <= H - 1;
            for (int c = 0; c < C; ++c) {
              const uint8_t got = dst[(static_cast<size_t>(y) * W + x) * C + c];
              if (!in) { wrong_fill += got != 5; continue; }
              const int ix = std::min(int(sx), W - 2), iy = std::min(int(sy), H - 2);
              const double fx = sx - ix, fy = sy - iy;
              auto at = [&](int xx, int yy) { return double(src[(static_cast<size_t>(yy) * W + xx) * C + c]); };
              const double ref = (at(ix, iy) * (1 - fx) + at(ix + 1, iy) * fx) * (1 - fy) +
                                 (at(ix, iy + 1) * (1 - fx) + at(ix + 1, iy + 1) * fx) * fy;
              worst = std::fmax(worst, std::fabs(got - ref));
              inside += c == 0;
            }
          }
        CHECK(worst <= 0.5 + 1e-3 && wrong_fill == 0,
              "curved map (W=%d, C=%d, threads=%d): max error %g grey levels, %d wrong fill samples",
              W, C, th, worst, wrong_fill);
        // the map does what it is meant to: many source-row crossings, and both inside and outside
        CHECK(crossings > 3 * H && inside > W * H / 2 && inside < W * H,
              "curved map test is degenerate: %d crossings, %d of %d inside", crossings, inside, W * H);
      }
    }
  }
}

static void test_spans() {
  const int W = 20, H = 10;
  Tab tab(W, H, 4, 1);
  auto src = pattern<uint8_t>(W, H, 1, 1);
  std::vector<uint8_t> dst(src.size());
  std::vector<int32_t> spans(2 * H);
  for (int y = 0; y < H; ++y) { spans[2 * y] = 5; spans[2 * y + 1] = 12; }
  ImageView<const uint8_t> s; s.data = src.data(); s.width = W; s.height = H; s.stride = W;
  ImageView<uint8_t> d; d.data = dst.data(); d.width = W; d.height = H; d.stride = W;
  rectify<uint8_t>(tab.t, s, d, spans.data(), uint8_t(9), 1);
  int bad = 0;
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) bad += dst[y * W + x] != ((x >= 5 && x < 12) ? src[y * W + x] : 9);
  CHECK(bad == 0, "valid spans: %d wrong pixels", bad);
}

static void test_directions() {
  // unified (Mei) C2W inverts the forward projection x = X/(Z + xi |P|)
  double worst = 0;
  for (double xi : {0.0, 0.3, 0.9, 1.0, 1.4})
    for (double th = 0.0; th < 1.5; th += 0.17)
      for (double ph = 0.0; ph < 6.2; ph += 0.5) {
        double P[3] = {std::sin(th) * std::cos(ph), std::sin(th) * std::sin(ph), std::cos(th)};
        double xn = P[0] / (P[2] + xi), yn = P[1] / (P[2] + xi), d[3];
        c2w::unified(xn, yn, xi, d);
        for (int i = 0; i < 3; ++i) worst = std::fmax(worst, std::fabs(d[i] - P[i]));
        if (xi == 1.0) {
          double e[3];
          c2w::sqrt_free(xn, yn, e);
          for (int i = 0; i < 3; ++i) worst = std::fmax(worst, std::fabs(e[i] - P[i]));
        }
      }
  CHECK(worst < 1e-12, "C2W direction error %g", worst);
  double d[3];
  c2w::pinhole(0.3, -0.4, d);
  CHECK(std::fabs(d[0] / d[2] - 0.3) < 1e-15 && std::fabs(d[1] / d[2] + 0.4) < 1e-15 &&
        std::fabs(d[0] * d[0] + d[1] * d[1] + d[2] * d[2] - 1) < 1e-15, "pinhole direction");
}

int main() {
  test_eval_point();
  for (int th : {1, 2, 4}) {
    test_shift<uint8_t>(1, th, 1);
    test_shift<uint8_t>(3, th, 1);
    test_shift<uint16_t>(1, th, 250);
    test_shift<uint8_t>(4, th, 1);
  }
  test_half<uint8_t>(1, 1);
  test_half<uint8_t>(3, 1);
  test_half<uint16_t>(1, 257);
  test_threads_identical();
  test_curved_map_vs_reference();
  test_spans();
  test_directions();
  if (failures) { std::printf("%d failure(s)\n", failures); return 1; }
  std::printf("all runtime tests passed\n");
  return 0;
}
