// raycal.core._models: batch forward and back projection of the OpenCV-equivalent central models
// (cpp/include/raycal/central_models.hpp) on (N, 3) / (N, 2) float64 arrays. The GIL is released
// and batches of at least 2 × 32768 points are split over std::threads (threads = 0: automatic).
// Back projection returns Plücker lines (N, 6) [d, m] with |d| = 1 and m = 0, all NaN where the
// pixel is outside the model's valid domain.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <thread>
#include <vector>

#include "raycal/central_jacobians.hpp"
#include "raycal/central_models.hpp"
#include "raycal/reprojection.hpp"
#include "raycal/version.hpp"

namespace nb = nanobind;
using namespace nb::literals;
namespace rc = raycal::central;

using In = nb::ndarray<const double, nb::c_contig, nb::device::cpu>;
using Out = nb::ndarray<nb::numpy, double>;
using InI = nb::ndarray<const int64_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;

// automatic threading from 2 x 32768 points (a few milliseconds of work per thread)
static constexpr size_t kChunk = 32768;

template <class F>
static void parallel_for(size_t n, int threads, F&& f) {
  // automatic (threads <= 0): only for large batches; an explicit count is honoured down to
  // 4096 points per thread
  const size_t per = threads <= 0 ? 2 * kChunk : 4096;
  if (threads <= 0) threads = static_cast<int>(raycal::default_threads());
  threads = static_cast<int>(std::min<size_t>(threads, std::max<size_t>(1, n / per)));
  if (threads <= 1) {
    f(size_t(0), n);
    return;
  }
  std::vector<std::thread> pool;
  size_t chunk = (n + threads - 1) / threads;
  for (int t = 1; t < threads; ++t) {
    size_t a = t * chunk, b = std::min(n, a + chunk);
    if (a >= b) break;
    pool.emplace_back([&f, a, b] { f(a, b); });
  }
  f(size_t(0), std::min(n, chunk));
  for (auto& th : pool) th.join();
}

static Out owned(size_t n, size_t k) {
  double* data = new double[std::max<size_t>(n * k, 1)];
  nb::capsule owner(data, [](void* p) noexcept { delete[] static_cast<double*>(p); });
  size_t shape[2] = {n, k};
  return Out(data, 2, shape, owner);
}

static size_t rows(const In& a, size_t k, const char* what) {
  if (a.ndim() != 2 || a.shape(1) != k)
    throw std::invalid_argument(std::string(what) + " must have shape (N, " + std::to_string(k) + ")");
  return a.shape(0);
}

static void need(const In& c, size_t k, const char* what) {
  if (c.ndim() != 1 || c.shape(0) != k)
    throw std::invalid_argument(std::string(what) + " must have " + std::to_string(k) + " entries");
}

template <class Cam>
static Out project_batch(const Cam& cam, const In& P, int threads) {
  size_t n = rows(P, 3, "points");
  Out out = owned(n, 2);
  double* o = out.data();
  const double* p = P.data();
  {
    nb::gil_scoped_release rel;
    parallel_for(n, threads, [&](size_t a, size_t b) {
      for (size_t i = a; i < b; ++i) cam.project(p + 3 * i, o + 2 * i);
    });
  }
  return out;
}

// Newton-based models: the radial inverse's bracket needs the batch's largest distorted radius
// when the radial map is monotonic everywhere (as in the Python reference).
template <class Cam>
static Out backproject_newton(const Cam& cam, const In& uv, int threads) {
  size_t n = rows(uv, 2, "pixels");
  Out out = owned(n, 6);
  double* o = out.data();
  const double* q = uv.data();
  {
    nb::gil_scoped_release rel;
    double top = 0.0;
    bool any = false;
    if (!std::isfinite(cam.s_max)) {
      for (size_t i = 0; i < n; ++i) {
        double tx, ty;
        cam.target(q + 2 * i, tx, ty);
        if (std::isfinite(tx) && std::isfinite(ty)) {
          const double r = std::hypot(tx, ty);
          if (!any || r > top) top = r;
          any = true;
        }
      }
    }
    const rc::RadialInverse ri = cam.radial_inverse(top);
    parallel_for(n, threads, [&](size_t a, size_t b) {
      constexpr int B = 8;
      size_t i = a;
      for (; i + B <= b; i += B) cam.template backproject_block<B>(q + 2 * i, ri, o + 6 * i);
      if (i < b) {                  // the tail through the same block code (rows independent)
        double qq[2 * B], oo[6 * B];
        std::fill(qq, qq + 2 * B, rc::kNaN);
        std::copy(q + 2 * i, q + 2 * b, qq);
        cam.template backproject_block<B>(qq, ri, oo);
        std::copy(oo, oo + 6 * (b - i), o + 6 * i);
      }
    });
  }
  return out;
}

// field: (centre x, centre y, radius) of the field disc (CameraModel.field); empty: unbounded
static rc::Field field_of(const In& f) {
  rc::Field out;
  if (f.ndim() == 1 && f.shape(0) == 0) return out;
  need(f, 3, "field (centre x, centre y, radius)");
  out.cx = f.data()[0];
  out.cy = f.data()[1];
  out.r = f.data()[2];
  return out;
}

static rc::BrownCamera brown(const In& coef, bool tilted, double s_max, const In& field) {
  need(coef, 18, "coef (fx fy cx cy + 14 OpenCV coefficients)");
  rc::BrownCamera cam = rc::BrownCamera::make(coef.data(), tilted);
  if (!std::isnan(s_max)) cam.s_max = s_max;
  cam.field = field_of(field);
  return cam;
}

static rc::KannalaBrandtCamera kb(const In& coef, double theta_max, const In& field) {
  need(coef, 8, "coef (fx fy cx cy k1 k2 k3 k4)");
  rc::KannalaBrandtCamera cam =
      rc::KannalaBrandtCamera::make(coef.data(), std::isnan(theta_max) ? -1.0 : theta_max);
  cam.field = field_of(field);
  return cam;
}

static rc::MeiCamera mei(const In& coef, double s_max, const In& field) {
  need(coef, 10, "coef (xi fx fy s cx cy k1 k2 p1 p2)");
  rc::MeiCamera cam = rc::MeiCamera::make(coef.data());
  if (!std::isnan(s_max)) cam.s_max = s_max;
  cam.field = field_of(field);
  return cam;
}

static Out owned3(size_t n, size_t a, size_t b) {
  double* data = new double[std::max<size_t>(n * a * b, 1)];
  nb::capsule owner(data, [](void* p) noexcept { delete[] static_cast<double*>(p); });
  size_t shape[3] = {n, a, b};
  return Out(data, 3, shape, owner);
}

// (uv (N, 2), J_P (N, 2, 3), J_theta (N, 2, n)) of a batch; f(point, uv, JP, Jt) per row
template <class F>
static nb::tuple project_jac_batch(const In& P, size_t n_params, int threads, F&& f) {
  size_t n = rows(P, 3, "points");
  Out uv = owned(n, 2), JP = owned3(n, 2, 3), Jt = owned3(n, 2, n_params);
  double *o = uv.data(), *jp = JP.data(), *jt = Jt.data();
  const double* p = P.data();
  {
    nb::gil_scoped_release rel;
    parallel_for(n, threads, [&](size_t a, size_t b) {
      for (size_t i = a; i < b; ++i) f(p + 3 * i, o + 2 * i, jp + 6 * i, jt + 2 * n_params * i);
    });
  }
  return nb::make_tuple(uv, JP, Jt);
}

NB_MODULE(_models, m) {
  m.doc() = "Batch projection / exact back projection of the Brown, Kannala-Brandt and Mei models";
  const double nan = rc::kNaN;

  m.def("brown_project", [](In coef, bool tilted, double s_max, In P, In field, int threads) {
    return project_batch(brown(coef, tilted, s_max, field), P, threads);
  }, "coef"_a, "tilted"_a, "s_max"_a, "points"_a, "field"_a, "threads"_a = 0,
     "Brown family projection; coef = fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tau_x "
     "tau_y; s_max = NaN computes the radial limit in C++; field = (centre x, centre y, "
     "radius) of the field disc, or empty for none.");
  m.def("brown_backproject", [](In coef, bool tilted, double s_max, In uv, In field, int threads) {
    return backproject_newton(brown(coef, tilted, s_max, field), uv, threads);
  }, "coef"_a, "tilted"_a, "s_max"_a, "pixels"_a, "field"_a, "threads"_a = 0);
  m.def("kb_project", [](In coef, double theta_max, In P, In field, int threads) {
    return project_batch(kb(coef, theta_max, field), P, threads);
  }, "coef"_a, "theta_max"_a, "points"_a, "field"_a, "threads"_a = 0);
  m.def("kb_backproject", [](In coef, double theta_max, In uv, In field, int threads) {
    const auto cam = kb(coef, theta_max, field);
    size_t n = rows(uv, 2, "pixels");
    Out out = owned(n, 6);
    double* o = out.data();
    const double* q = uv.data();
    {
      nb::gil_scoped_release rel;
      parallel_for(n, threads, [&](size_t a, size_t b) {
        size_t i = a;
        for (; i + 8 <= b; i += 8) cam.backproject_block8(q + 2 * i, o + 6 * i);
        if (i < b) {
          double qq[16], oo[48];
          std::fill(qq, qq + 16, rc::kNaN);
          std::copy(q + 2 * i, q + 2 * b, qq);
          cam.backproject_block8(qq, oo);
          std::copy(oo, oo + 6 * (b - i), o + 6 * i);
        }
      });
    }
    return out;
  }, "coef"_a, "theta_max"_a, "pixels"_a, "field"_a, "threads"_a = 0);
  m.def("mei_project", [](In coef, double s_max, In P, In field, int threads) {
    return project_batch(mei(coef, s_max, field), P, threads);
  }, "coef"_a, "s_max"_a, "points"_a, "field"_a, "threads"_a = 0);
  m.def("mei_backproject", [](In coef, double s_max, In uv, In field, int threads) {
    return backproject_newton(mei(coef, s_max, field), uv, threads);
  }, "coef"_a, "s_max"_a, "pixels"_a, "field"_a, "threads"_a = 0);
  m.def("brown_project_jac", [](In coef, int n_params, double s_max, In P, In field, int threads,
                                 bool unrestricted) {
    if (n_params != 9 && n_params != 12 && n_params != 16)
      throw std::invalid_argument("n_params must be 9, 12 or 16 (untilted Brown family)");
    const auto cam = brown(coef, false, s_max, field);
    return project_jac_batch(P, n_params, threads, [&](const double* p, double* uv, double* jp,
                                                       double* jt) {
      rc::brown_project_jac(cam, n_params, p, uv, jp, jt, unrestricted);
    });
  }, "coef"_a, "n_params"_a, "s_max"_a, "points"_a, "field"_a, "threads"_a = 0,
     "unrestricted"_a = false,
     "Brown projection with Jacobians (uv, d uv/d P, d uv/d params); not tilted. unrestricted: "
     "OpenCV's formula wherever defined (no monotonic limit, fold, field or Z > 0 test).");
  m.def("brown_project_unrestricted", [](In coef, int n_params, In P, int threads) {
    if (n_params != 9 && n_params != 12 && n_params != 16)
      throw std::invalid_argument("n_params must be 9, 12 or 16 (untilted Brown family)");
    need(coef, 18, "coef (fx fy cx cy and 14 coefficients)");
    const auto cam = rc::BrownCamera::make(coef.data(), false);
    size_t n = rows(P, 3, "points");
    Out uv = owned(n, 2);
    double* o = uv.data();
    const double* p = P.data();
    {
      nb::gil_scoped_release rel;
      parallel_for(n, threads, [&](size_t a, size_t b) {
        for (size_t i = a; i < b; ++i)
          rc::brown_project_jac(cam, n_params, p + 3 * i, o + 2 * i, nullptr, nullptr, true);
      });
    }
    return uv;
  }, "coef"_a, "n_params"_a, "points"_a, "threads"_a = 0,
     "Brown projection by OpenCV's formula wherever defined (the unrestricted estimation model); "
     "not tilted.");
  m.def("kb_project_jac", [](In coef, double theta_max, In P, In field, int threads) {
    const auto cam = kb(coef, theta_max, field);
    return project_jac_batch(P, 8, threads, [&](const double* p, double* uv, double* jp,
                                                double* jt) {
      rc::kb_project_jac(cam, p, uv, jp, jt);
    });
  }, "coef"_a, "theta_max"_a, "points"_a, "field"_a, "threads"_a = 0);
  m.def("reproject", [](int kind, In coef, int n_params, In field, bool unrestricted, In L, In X,
                        InI rep, In q, In Bw, InI wcol, In w, int n_global, bool jac) {
    // kind 0: untilted Brown family (coef: fx fy cx cy + 14), 1: Kannala–Brandt (coef: 8)
    if (kind == 0 && n_params != 9 && n_params != 12 && n_params != 16)
      throw std::invalid_argument("n_params must be 9, 12 or 16 (untilted Brown family)");
    if (kind == 1 && n_params != 8) throw std::invalid_argument("Kannala-Brandt has 8 parameters");
    if (kind != 0 && kind != 1) throw std::invalid_argument("kind must be 0 (Brown) or 1 (KB)");
    if (L.ndim() != 2 || L.shape(1) != 6) throw std::invalid_argument("L must have shape (B, 6)");
    const size_t n = rows(X, 3, "points"), nb_ = L.shape(0);
    if (rows(q, 2, "pixels") != n || rep.shape(0) != n)
      throw std::invalid_argument("X, q and rep must have the same length");
    const bool warped = Bw.ndim() == 3;
    const size_t nwp = warped ? Bw.shape(2) : 0;
    if (warped && (Bw.shape(0) != n || Bw.shape(1) != 3 || wcol.shape(0) != n))
      throw std::invalid_argument("Bw must have shape (N, 3, k) and wcol (N,)");
    const int ng = n_global;
    if (ng < n_params) throw std::invalid_argument("n_global < n_params");
    const int64_t* rp = rep.data();
    for (size_t k = 0; k < n; ++k)
      if (rp[k] < 0 || static_cast<size_t>(rp[k]) >= nb_)
        throw std::invalid_argument("rep holds a block index outside L");
    if (warped)
      for (size_t k = 0; k < n; ++k)
        if (wcol.data()[k] >= 0 && (static_cast<size_t>(wcol.data()[k]) + nwp > w.shape(0) ||
                                    n_params + wcol.data()[k] + static_cast<int64_t>(nwp) > ng))
          throw std::invalid_argument("wcol outside the warp parameters");
    rc::BrownCamera bc;
    rc::KannalaBrandtCamera kc;
    if (kind == 0) bc = brown(coef, false, rc::kNaN, field);
    else kc = kb(coef, rc::kNaN, field);
    Out r = owned(n, 2);
    Out Jg = jac ? owned3(n, 2, ng) : owned3(0, 2, ng);
    Out Jl = jac ? owned3(n, 2, 6) : owned3(0, 2, 6);
    double *ro = r.data(), *jg = jac ? Jg.data() : nullptr, *jl = jac ? Jl.data() : nullptr;
    const double *Lp = L.data(), *Xp = X.data(), *qp = q.data();
    const double *Bp = warped ? Bw.data() : nullptr, *wp = w.data();
    const int64_t* wc = warped ? wcol.data() : nullptr;
    {
      nb::gil_scoped_release rel;
      std::vector<rc::PoseRotation> rot(nb_);
      std::vector<char> done(nb_, 0);
      auto proj = [&](const double* P, double* uv, double* JP, double* Jt) {
        if (kind == 0) rc::brown_project_jac(bc, n_params, P, uv, JP, Jt, unrestricted);
        else rc::kb_project_jac(kc, P, uv, JP, Jt);
      };
      for (size_t k = 0; k < n; ++k) {
        const size_t b = static_cast<size_t>(rp[k]);
        if (!done[b]) {
          rot[b] = rc::pose_rotation(Lp + 6 * b);
          done[b] = 1;
        }
        double Xo[3] = {Xp[3 * k], Xp[3 * k + 1], Xp[3 * k + 2]};
        const double* Bk = nullptr;
        int64_t c = -1;
        if (warped && wc[k] >= 0) {
          c = wc[k];
          Bk = Bp + 3 * nwp * k;
          for (int i = 0; i < 3; ++i)
            for (size_t j = 0; j < nwp; ++j) Xo[i] += Bk[nwp * i + j] * wp[c + j];
        }
        double JPR[6];
        rc::reproject_point(proj, n_params, ng, rot[b], Lp + 6 * b + 3, Xo, qp + 2 * k,
                            ro + 2 * k, jac ? jg + 2 * ng * k : nullptr,
                            jac ? jl + 12 * k : nullptr, JPR);
        if (jac && c >= 0) {
          for (int i = 0; i < 2; ++i)
            for (size_t j = 0; j < nwp; ++j) {
              double s = 0;
              for (int l = 0; l < 3; ++l) s += JPR[3 * i + l] * Bk[nwp * l + j];
              jg[2 * ng * k + i * ng + n_params + c + j] = -s;
            }
        }
      }
    }
    if (!jac) return nb::make_tuple(r);
    return nb::make_tuple(r, Jg, Jl);
  }, "kind"_a, "coef"_a, "n_params"_a, "field"_a, "unrestricted"_a, "L"_a, "X"_a, "rep"_a,
     "q"_a, "Bw"_a, "wcol"_a, "w"_a, "n_global"_a, "jac"_a,
     "Reprojection residuals q - pi(R(r_b) (X + B w) + t_b) of object points X in the poses L "
     "(rep: each point's row of L) with d/d params (N, 2, n_global; warp columns after the "
     "model's), d/d pose (N, 2, 6); jac = False: the residuals only.");
  m.def("radial_limit_s", [](In k) {
    need(k, 6, "k (k1 k2 k3 k4 k5 k6)");
    return rc::radial_limit_s(k.data());
  }, "k"_a);
  m.def("tilt_matrix", [](double tx, double ty) {
    Out out = owned(3, 3);
    rc::tilt_matrix(tx, ty, out.data());
    return out;
  });
  (void)nan;
}
