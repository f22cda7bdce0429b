// raycal.core._spline: batch B-spline surface evaluation and the surface camera's back and
// forward projection (cpp/include/raycal/bspline.hpp, surface_project.hpp).
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <stdexcept>
#include <thread>
#include <vector>

#include "raycal/bspline.hpp"
#include "raycal/surface_project.hpp"
#include "raycal/version.hpp"

namespace nb = nanobind;
using namespace nb::literals;

using In = nb::ndarray<const double, nb::c_contig, nb::device::cpu>;

template <class F>
static void parallel_for(size_t n, int threads, F&& f) {
  if (threads <= 0) threads = static_cast<int>(raycal::default_threads());
  threads = static_cast<int>(std::min<size_t>(threads, std::max<size_t>(1, n / 2048)));
  if (threads <= 1) { f(size_t(0), n); return; }
  std::vector<std::thread> pool;
  size_t chunk = (n + threads - 1) / threads;
  for (int t = 0; t < threads; ++t) {
    size_t a = t * chunk, b = std::min(n, a + chunk);
    if (a >= b) break;
    pool.emplace_back([&f, a, b] { f(a, b); });
  }
  for (auto& th : pool) th.join();
}

static raycal::bspline::Surface make_surface(const In& ctrl, const In& ku, const In& kv, int p) {
  if (ctrl.ndim() != 3) throw std::invalid_argument("ctrl must be (nv, nu, dim)");
  if (p < 1 || p > raycal::bspline::kMaxDegree) throw std::invalid_argument("degree out of range");
  raycal::bspline::Surface s;
  s.ctrl = ctrl.data();
  s.nv = static_cast<int>(ctrl.shape(0));
  s.nu = static_cast<int>(ctrl.shape(1));
  s.dim = static_cast<int>(ctrl.shape(2));
  s.p = p;
  s.ku = ku.data();
  s.kv = kv.data();
  if (s.dim > 16) throw std::invalid_argument("control point dimension must be <= 16");
  if (static_cast<int>(ku.shape(0)) != s.nu + p + 1 || static_cast<int>(kv.shape(0)) != s.nv + p + 1)
    throw std::invalid_argument("knot vectors must have n_ctrl + p + 1 entries");
  return s;
}

template <class T>
static nb::ndarray<nb::numpy, T> owned(std::vector<size_t> shape) {
  size_t n = 1;
  for (auto s : shape) n *= s;
  T* data = new T[std::max<size_t>(n, 1)];
  nb::capsule owner(data, [](void* p) noexcept { delete[] static_cast<T*>(p); });
  return nb::ndarray<nb::numpy, T>(data, shape.size(), shape.data(), owner);
}

NB_MODULE(_spline, m) {
  m.doc() = "B-spline surface evaluation and the Plücker surface camera's projections";

  m.def("surface_eval", [](In ctrl, In ku, In kv, int p, In uv, int nder, int threads) {
    auto s = make_surface(ctrl, ku, kv, p);
    if (uv.ndim() != 2 || uv.shape(1) != 2) throw std::invalid_argument("uv must be (N, 2)");
    size_t n = uv.shape(0);
    int nd = nder ? 3 : 1;
    auto out = owned<double>({n, size_t(nd), size_t(s.dim)});
    double* o = out.data();
    const double* q = uv.data();
    {
      nb::gil_scoped_release rel;
      parallel_for(n, threads, [&](size_t a, size_t b) {
        for (size_t i = a; i < b; ++i) raycal::bspline::eval(s, q[2 * i], q[2 * i + 1], nder ? 1 : 0, o + i * nd * s.dim);
      });
    }
    return out;
  }, "ctrl"_a, "knots_u"_a, "knots_v"_a, "p"_a, "uv"_a, "nder"_a = 0, "threads"_a = 0,
     "S (and S_u, S_v with nder=1) at (u, v): (N, 1 or 3, dim)");

  m.def("correct", [](In L, double rho) {
    size_t n = L.shape(0);
    auto out = owned<double>({n, 6});
    auto jac = owned<double>({n, 6, 6});
    for (size_t i = 0; i < n; ++i)
      if (!raycal::surface::correct(L.data() + 6 * i, rho, out.data() + 6 * i, jac.data() + 36 * i))
        for (int k = 0; k < 6; ++k) out.data()[6 * i + k] = NAN;
    return nb::make_tuple(out, jac);
  }, "lines"_a, "rho"_a, "metric constraint correction and its Jacobian (for tests)");

  m.def("backproject", [](In ctrl, In ku, In kv, int p, double rho, In uv, bool jac, int threads) {
    auto s = make_surface(ctrl, ku, kv, p);
    if (s.dim != 6) throw std::invalid_argument("a Plücker surface has 6-D control points");
    size_t n = uv.shape(0);
    auto out = owned<double>({n, 6});
    auto J = owned<double>({jac ? n : 0, 6, 2});
    double* o = out.data();
    double* jo = J.data();
    const double* q = uv.data();
    {
      nb::gil_scoped_release rel;
      parallel_for(n, threads, [&](size_t a, size_t b) {
        for (size_t i = a; i < b; ++i) {
          double* L = o + 6 * i;
          bool ok = std::isfinite(q[2 * i]) && std::isfinite(q[2 * i + 1]) &&
                    raycal::surface::line_and_jac(s, rho, q[2 * i], q[2 * i + 1], L, jac ? jo + 12 * i : nullptr);
          if (!ok) {
            for (int k = 0; k < 6; ++k) L[k] = NAN;
            if (jac) for (int k = 0; k < 12; ++k) jo[12 * i + k] = NAN;
          }
        }
      });
    }
    return nb::make_tuple(out, J);
  }, "ctrl"_a, "knots_u"_a, "knots_v"_a, "p"_a, "rho"_a, "uv"_a, "jac"_a = false, "threads"_a = 0,
     "lines (N, 6) at (u, v) and optionally dL/d(u, v) (N, 6, 2)");

  m.def("backproject_pixels", [](In ctrl, In ku, In kv, int p, double rho, In q, In region,
                                 nb::ndarray<const uint8_t, nb::c_contig, nb::device::cpu> mask,
                                 double mask_step, int threads) {
    // The whole of SurfaceModel.backproject (no Jacobians) in one pass: pixel -> (u, v) (4.2.1)-
    // (4.2.2), the domain and mask test of SurfaceModel._valid_uv, clamping to [0, 1], the
    // spline from its per-span power-basis table, the metric constraint correction. NaN rows
    // where invalid.
    auto s = make_surface(ctrl, ku, kv, p);
    if (s.dim != 6) throw std::invalid_argument("a Plücker surface has 6-D control points");
    if (q.ndim() != 2 || q.shape(1) != 2) throw std::invalid_argument("pixels must be (N, 2)");
    if (region.ndim() != 1 || region.shape(0) != 4) throw std::invalid_argument("region must be (4,)");
    const bool use_mask = mask.ndim() == 2 && mask.shape(0) > 0 && mask.shape(1) > 0;
    if (use_mask && !(mask_step > 0.0)) throw std::invalid_argument("mask_step must be positive");
    const double x0 = region.data()[0], y0 = region.data()[1];
    const double wx = region.data()[2] - x0, wy = region.data()[3] - y0;
    const int mh = use_mask ? static_cast<int>(mask.shape(0)) : 0;
    const int mw = use_mask ? static_cast<int>(mask.shape(1)) : 0;
    const uint8_t* mk = use_mask ? mask.data() : nullptr;
    size_t n = q.shape(0);
    auto out = owned<double>({n, 6});
    double* o = out.data();
    const double* qq = q.data();
    {
      nb::gil_scoped_release rel;
      const raycal::bspline::SpanTable tab(s);
      parallel_for(n, threads, [&](size_t a, size_t b) {
        constexpr double eps = 1e-12;
        for (size_t i = a; i < b; ++i) {
          double* L = o + 6 * i;
          const double u = (qq[2 * i] - x0) / wx, v = (qq[2 * i + 1] - y0) / wy;
          bool ok = std::isfinite(u) && std::isfinite(v) && u >= -eps && u <= 1 + eps && v >= -eps && v <= 1 + eps;
          if (ok && mk) {
            const double px = x0 + u * wx, py = y0 + v * wy;
            const double fx = std::nearbyint((px - x0) / mask_step), fy = std::nearbyint((py - y0) / mask_step);
            const int ix = static_cast<int>(std::min<double>(mw - 1, std::max(0.0, fx)));
            const int iy = static_cast<int>(std::min<double>(mh - 1, std::max(0.0, fy)));
            ok = mk[static_cast<size_t>(iy) * mw + ix] != 0;
          }
          if (ok) {
            double ev[6];
            tab.eval<6>(std::min(1.0, std::max(0.0, u)), std::min(1.0, std::max(0.0, v)), ev);
            ok = raycal::surface::correct(ev, rho, L, nullptr);
          }
          if (!ok) for (int k = 0; k < 6; ++k) L[k] = NAN;
        }
      });
    }
    return out;
  }, "ctrl"_a, "knots_u"_a, "knots_v"_a, "p"_a, "rho"_a, "pixels"_a, "region"_a, "mask"_a,
     "mask_step"_a, "threads"_a = 0,
     "back projection of pixels (N, 2) -> lines (N, 6), NaN outside the region or the mask");

  m.def("project", [](In ctrl, In ku, In kv, int p, double rho, In R, In C, In w0, double dw,
                      In seeds, In X, int max_iter, double tol_step, double tol_angle, double dedup,
                      int fallback, int threads, int max_all) {
    auto s = make_surface(ctrl, ku, kv, p);
    if (s.dim != 6) throw std::invalid_argument("a Plücker surface has 6-D control points");
    if (seeds.ndim() != 4 || seeds.shape(0) != seeds.shape(1) || seeds.shape(3) != 8)
      throw std::invalid_argument("seeds must be (G, G, K, 8)");
    raycal::surface::SeedTable t;
    for (int k = 0; k < 9; ++k) t.R[k] = R.data()[k];
    for (int k = 0; k < 3; ++k) t.C[k] = C.data()[k];
    t.w0[0] = w0.data()[0]; t.w0[1] = w0.data()[1];
    t.dw = dw;
    t.G = static_cast<int>(seeds.shape(0));
    t.K = static_cast<int>(seeds.shape(2));
    t.seeds = seeds.data();
    raycal::surface::Options o;
    o.max_iter = max_iter; o.tol_step = tol_step; o.tol_angle = tol_angle; o.dedup = dedup;
    o.fallback = fallback;
    size_t n = X.shape(0);
    auto uv = owned<double>({n, 2});
    auto ns = owned<int32_t>({n});
    auto all = owned<double>({max_all > 0 ? n : 0, size_t(std::max(max_all, 1)), 2});
    double* ao = all.data();
    double* uo = uv.data();
    int32_t* no = ns.data();
    const double* x = X.data();
    {
      nb::gil_scoped_release rel;
      parallel_for(n, threads, [&](size_t a, size_t b) {
        for (size_t i = a; i < b; ++i) no[i] = raycal::surface::project_one(s, rho, t, x + 3 * i, o, uo + 2 * i,
                                                                       max_all > 0 ? ao + 2 * max_all * i : nullptr, max_all);
      });
    }
    return nb::make_tuple(uv, ns, all);
  }, "ctrl"_a, "knots_u"_a, "knots_v"_a, "p"_a, "rho"_a, "R"_a, "C"_a, "w0"_a, "dw"_a, "seeds"_a,
     "X"_a, "max_iter"_a = 40, "tol_step"_a = 1e-13, "tol_angle"_a = 1e-9, "dedup"_a = 1e-7,
     "fallback"_a = 6, "threads"_a = 0, "max_all"_a = 0,
     "forward projection: (u, v) (N, 2), NaN where no solution, and the number of distinct solutions");
}
