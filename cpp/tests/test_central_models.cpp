// Standalone test of cpp/include/raycal/central_models.hpp (no Python): round trips of the Brown
// family, Kannala–Brandt and Mei cameras on dense pixel grids that reach past the valid domain,
// the block (lockstep / SIMD) back projection against the scalar routine (same NaN pattern, rays
// equal to round-off), SSE2 vs AVX2 kernels, the radial monotonic limit against a brute-force
// scan, and the tilt matrix inverse. Prints "all central model tests passed" on success.
#include <cmath>
#include <cstdio>
#include <vector>

#include "raycal/central_models.hpp"

using namespace raycal::central;

static int failures = 0;
#define CHECK(cond, ...)                 \
  do {                                   \
    if (!(cond)) {                       \
      std::printf("FAIL: " __VA_ARGS__); \
      std::printf("\n");                 \
      ++failures;                        \
    }                                    \
  } while (0)

static std::vector<double> grid(double w, double h, int n) {
  std::vector<double> q;
  for (int j = 0; j < n; ++j)
    for (int i = 0; i < n; ++i) {
      q.push_back(-1.0 * w + 3.0 * w * i / (n - 1));
      q.push_back(-1.0 * h + 3.0 * h * j / (n - 1));
    }
  return q;
}

// scalar vs block back projection, and the round trip through project()
template <class Cam, class Scalar, class Block>
static bool check_camera(const char* name, const Cam& cam, double w, double h, Scalar scalar,
                         Block block) {
  std::vector<double> q = grid(w, h, 96);
  const size_t n = q.size() / 2;
  std::vector<double> Lb(6 * n);
  for (size_t i = 0; i + 8 <= n; i += 8) block(&q[2 * i], &Lb[6 * i]);
  size_t valid = 0, mismatch = 0;
  double maxdiff = 0, maxrt = 0;
  for (size_t i = 0; i < (n / 8) * 8; ++i) {
    double d[3];
    const bool ok = scalar(&q[2 * i], d);
    const bool okb = !std::isnan(Lb[6 * i]);
    if (ok != okb) ++mismatch;
    if (!ok || !okb) continue;
    ++valid;
    for (int k = 0; k < 3; ++k) maxdiff = std::max(maxdiff, std::abs(d[k] - Lb[6 * i + k]));
    double uv[2];
    cam.project(d, uv);
    maxrt = std::max(maxrt, std::max(std::abs(uv[0] - q[2 * i]), std::abs(uv[1] - q[2 * i + 1])));
    CHECK(Lb[6 * i + 3] == 0 && Lb[6 * i + 4] == 0 && Lb[6 * i + 5] == 0, "%s: m != 0", name);
  }
  std::printf("%-20s valid %5zu / %5zu  block-vs-scalar %.1e  round trip %.1e px\n", name, valid,
              (n / 8) * 8, maxdiff, maxrt);
  CHECK(mismatch == 0, "%s: %zu NaN-pattern mismatches between block and scalar", name, mismatch);
  CHECK(valid > n / 200, "%s: almost no valid pixel (%zu)", name, valid);
  // the same root to round-off (near r_max the inverse is ill-conditioned in angle; another
  // preimage would differ by orders of magnitude more)
  CHECK(maxdiff <= 1e-12, "%s: block vs scalar rays differ by %g", name, maxdiff);
  CHECK(maxrt <= 1e-8, "%s: round trip %g px", name, maxrt);
  return valid < (n / 8) * 8;             // the grid reached the invalid region
}

int main() {
  int crossed = 0, cameras = 0;
  // radial limit vs a brute-force scan of d(r R(r²))/dr
  const double ks[3][6] = {{-0.291, 0.0864, -0.0107, 0, 0, 0},
                           {0.6, -0.02, 0.001, 0.95, 0.11, -0.002},
                           {-0.45, 0.05, 0.0, 0.0, 0.0, 0.0}};
  for (const auto& k : ks) {
    const double s_max = radial_limit_s(k);
    double first = kInf;
    RadialInverse ri(k, kInf, 1.0);
    for (double r = 1e-4; r < 4.0; r += 1e-5) {
      double f, df;
      ri.fd(r, f, df);
      if (!(df > 0)) { first = r; break; }
    }
    const double r_max = std::sqrt(s_max);
    CHECK((std::isinf(first) && std::isinf(s_max)) || std::abs(first - r_max) < 2e-5,
          "radial limit %g vs scan %g", r_max, first);
  }
  // tilt matrix and its inverse
  double T[9], Ti[9];
  tilt_matrix(0.09, -0.07, T);
  CHECK(invert3(T, Ti), "tilt matrix singular");
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      double v = 0;
      for (int l = 0; l < 3; ++l) v += T[3 * i + l] * Ti[3 * l + j];
      CHECK(std::abs(v - (i == j)) < 1e-15, "T * T^-1 != I");
    }

  // Brown family: strong decentering, prism and tilt, and a pinhole with a finite r_max
  const double brown_c[3][18] = {
      {812.4, 810.9, 641.7, 398.2, -0.291, 0.0864, 6.1e-4, -3.2e-4, -0.0107},
      {1003.2, 1002.7, 648.3, 481.9, 0.6, -0.02, 3e-3, -2.5e-3, 0.001, 0.95, 0.11, -0.002, 6e-3,
       -1e-3, -4e-3, 1e-3, 0.09, -0.07},
      {700.0, 701.0, 640.0, 400.0, -0.45, 0.05, 2e-3, 1e-3, 0.0}};
  const char* bn[3] = {"pinhole", "rational-tilted", "strong barrel"};
  for (int c = 0; c < 3; ++c) {
    const BrownCamera cam = BrownCamera::make(brown_c[c], c == 1);
    const RadialInverse ri = cam.radial_inverse(10.0);
    ++cameras;
    crossed += check_camera(bn[c], cam, 1280, 900,
                 [&](const double* uv, double* d) { return cam.unproject(uv, ri, d); },
                 [&](const double* uv, double* L) { cam.backproject_block<8>(uv, ri, L); });
#ifdef RAYCAL_CENTRAL_VECTOR
    // the SSE2 and AVX2 kernels give identical results
    if (vector_isa() >= 1) {
      std::vector<double> q = grid(1280, 900, 40), tx(q.size() / 2), ty(q.size() / 2);
      for (size_t i = 0; i < tx.size(); ++i) cam.target(&q[2 * i], tx[i], ty[i]);
      for (size_t i = 0; i + 8 <= tx.size(); i += 8) {
        double px0[8], py0[8], px1[8], py1[8];
        bool ok0[8], ok1[8];
        newton_undistort_block<8>(cam.dist, cam.s_max, ri, &tx[i], &ty[i], px0, py0, ok0, 0);
        newton_undistort_block<8>(cam.dist, cam.s_max, ri, &tx[i], &ty[i], px1, py1, ok1, 1);
        for (int l = 0; l < 8; ++l)
          CHECK(ok0[l] == ok1[l] && (!ok0[l] || (px0[l] == px1[l] && py0[l] == py1[l])),
                "%s: SSE2 and AVX2 kernels differ", bn[c]);
      }
    }
#endif
  }
  // Kannala–Brandt, 200° field of view and a folding lens
  const double kb_c[2][8] = {{458.1, 457.6, 641.3, 511.8, 0.0181, -0.0052, 0.00087, -6.1e-5},
                             {300.0, 300.0, 640.0, 512.0, 0.2, -0.3, 0.1, -0.02}};
  for (int c = 0; c < 2; ++c) {
    const KannalaBrandtCamera cam = KannalaBrandtCamera::make(kb_c[c]);
    ++cameras;
    crossed += check_camera(c ? "kannala-brandt fold" : "kannala-brandt", cam, 1280, 1024,
                 [&](const double* uv, double* d) { return cam.unproject(uv, d); },
                 [&](const double* uv, double* L) { cam.backproject_block8(uv, L); });
  }
  // Mei, xi < 1 and xi > 1
  const double mei_c[2][10] = {{1.12, 735.4, 734.9, 0.21, 639.6, 401.3, -0.262, 0.0715, 4.1e-4, -2.7e-4},
                               {0.6, 700.0, 702.0, 0.3, 640.0, 400.0, -0.25, 0.07, 3e-3, -2e-3}};
  for (int c = 0; c < 2; ++c) {
    const MeiCamera cam = MeiCamera::make(mei_c[c]);
    const RadialInverse ri = cam.radial_inverse(10.0);
    ++cameras;
    crossed += check_camera(c ? "mei xi=0.6" : "mei xi=1.12", cam, 1280, 800,
                 [&](const double* uv, double* d) { return cam.unproject(uv, ri, d); },
                 [&](const double* uv, double* L) { cam.backproject_block<8>(uv, ri, L); });
  }
  CHECK(crossed >= cameras - 2, "only %d of %d grids reach an invalid region", crossed, cameras);
  if (failures) {
    std::printf("%d failures\n", failures);
    return 1;
  }
  std::printf("all central model tests passed\n");
  return 0;
}
