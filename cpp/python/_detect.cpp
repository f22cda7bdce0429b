// raycal.core._detect: the point-symmetry corner refinement of raycal.detect.refine
// (refine_symmetric, interp="bspline") in compiled code, corners in one call. The Python
// reference is refine.py's NumPy implementation (used when this module is not built);
// tests/test_detect_native.py checks both agree.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/tuple.h>
#include <nanobind/stl/vector.h>

#include <cstdint>
#include <limits>
#include <stdexcept>
#include <vector>

#include "raycal/corner_noise.hpp"
#include "raycal/symmetric_corner.hpp"

namespace nb = nanobind;
using namespace nb::literals;

using In2 = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using In1 = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
template <typename T>
using Out = nb::ndarray<nb::numpy, T>;

template <typename T>
static Out<T> make(std::vector<size_t> shape) {
  size_t n = 1;
  for (size_t s : shape) n *= s;
  T* data = new T[std::max<size_t>(n, 1)]();
  nb::capsule owner(data, [](void* p) noexcept { delete[] static_cast<T*>(p); });
  return Out<T>(data, shape.size(), shape.data(), owner);
}

NB_MODULE(_detect, m) {
  m.doc() = "Compiled chessboard-corner refinement by point symmetry, with covariance";
  m.def(
      "refine_symmetric",
      [](In2 img, In2 at, In2 pixels, In1 radius, In1 max_shift, In1 kern, double sigma_n,
         int max_iter, double tol, double settle, bool quadratic, bool inflate, bool want_cov,
         bool want_influence, int64_t rmax, double dof_div, In2 acov) {
        const size_t h = img.shape(0), w = img.shape(1), n = pixels.shape(0);
        if (at.shape(0) != h || at.shape(1) != w || pixels.shape(1) != 2 || radius.shape(0) != n ||
            max_shift.shape(0) != n || kern.shape(0) % 2 != 1 || h < 6 || w < 6)
          throw std::invalid_argument("refine_symmetric: inconsistent shapes");
        raycal::symcorner::Image im{img.data(), at.data(), (int64_t)h, (int64_t)w};
        raycal::symcorner::Options o;
        o.sigma_n = sigma_n;
        o.max_iter = max_iter;
        o.tol = tol;
        o.settle = settle;
        o.quadratic = quadratic;
        o.inflate = inflate;
        o.want_cov = want_cov;
        o.want_influence = want_influence && want_cov;
        o.rmax = rmax;
        o.kern.assign(kern.data(), kern.data() + kern.shape(0));
        o.dof_div = dof_div;
        // acov (2L+1, 2L+1): the noise terms of corner_noise.hpp per corner; (0, 0): none
        const bool with_acov = acov.shape(0) > 0 && want_cov;
        if (with_acov && (acov.shape(0) != acov.shape(1) || acov.shape(0) % 2 != 1))
          throw std::invalid_argument("refine_symmetric: acov (2L+1, 2L+1) expected");
        if (with_acov) {
          o.acov = acov.data();
          o.acov_lag = ((int64_t)acov.shape(0) - 1) / 2;
        }
        const int64_t kr = ((int64_t)kern.shape(0) - 1) / 2;
        const size_t side = (size_t)(2 * (rmax + 4 + 1 + kr) + 1);
        auto px = make<double>({n, 2});
        auto ok = make<bool>({n});
        auto sres = make<double>({n});
        auto dof = make<double>({n});
        auto cov = make<double>({n, 2, 2});
        auto org = make<int64_t>({n, 2});
        auto noise = make<double>({with_acov ? n : 0, 2, 2});
        auto qq = make<double>({with_acov ? n : 0, 2, 2});
        double *no = noise.data(), *qo = qq.data();
        auto inf = make<double>(o.want_influence ? std::vector<size_t>{n, 2, side, side}
                                                 : std::vector<size_t>{0, 2, side, side});
        const double *pp = pixels.data(), *rr = radius.data(), *ms = max_shift.data();
        double *po = px.data(), *so = sres.data(), *dd = dof.data(), *co = cov.data(), *io = inf.data();
        bool* oo = ok.data();
        int64_t* og = org.data();
        {
          nb::gil_scoped_release rel;
          raycal::symcorner::Refiner ref(im, o);
          raycal::symcorner::Result r;
          for (size_t i = 0; i < n; ++i) {
            ref.run(pp + 2 * i, rr[i], ms[i], r, o.want_influence ? io + i * 2 * side * side : nullptr);
            po[2 * i] = r.c[0];
            po[2 * i + 1] = r.c[1];
            oo[i] = r.ok;
            so[i] = r.sres;
            dd[i] = r.dof;
            for (int k = 0; k < 4; ++k) co[4 * i + k] = r.cov[k];
            og[2 * i] = r.origin[0];
            og[2 * i + 1] = r.origin[1];
            if (with_acov)
              for (int k = 0; k < 4; ++k) { no[4 * i + k] = r.noise[k]; qo[4 * i + k] = r.q[k]; }
          }
        }
        return nb::make_tuple(px, ok, sres, dof, cov, inf, org, noise, qq);
      },
      "img"_a, "at"_a, "pixels"_a, "radius"_a, "max_shift"_a, "kern"_a, "sigma_n"_a, "max_iter"_a,
      "tol"_a, "settle"_a, "quadratic"_a, "inflate"_a, "want_cov"_a, "want_influence"_a, "rmax"_a,
      "dof_div"_a, "acov"_a);
  // mean of e(x) e(x + d) over the flat pixels x whose partner x + d is flat too, for every lag
  // |d|inf <= lag: the inner loop of raycal.detect.covariance.noise_autocov (flat pixels lie at
  // least ``lag`` pixels inside the array)
  m.def(
      "lag_products",
      [](In2 e, nb::ndarray<const uint8_t, nb::ndim<2>, nb::c_contig, nb::device::cpu> flat, int64_t lag) {
        const int64_t h = (int64_t)e.shape(0), w = (int64_t)e.shape(1);
        if ((int64_t)flat.shape(0) != h || (int64_t)flat.shape(1) != w || lag < 0)
          throw std::invalid_argument("lag_products: inconsistent shapes");
        const size_t L = (size_t)(2 * lag + 1);
        auto out = make<double>({L, L});
        double* o = out.data();
        const double* ed = e.data();
        const uint8_t* fd = flat.data();
        {
          nb::gil_scoped_release rel;
          std::vector<double> sum(L * L, 0.0), cnt(L * L, 0.0);
          for (int64_t y = lag; y < h - lag; ++y)
            for (int64_t x = lag; x < w - lag; ++x) {
              if (!fd[y * w + x]) continue;
              const double e0 = ed[y * w + x];
              for (int64_t dy = -lag; dy <= lag; ++dy) {
                const int64_t row = (y + dy) * w + x;
                double* sr = sum.data() + (dy + lag) * L + lag;
                double* cr = cnt.data() + (dy + lag) * L + lag;
                // e is zero off the flat pixels: the product needs no mask, the count does
                for (int64_t dx = -lag; dx <= lag; ++dx) {
                  sr[dx] += e0 * ed[row + dx];
                  cr[dx] += (double)fd[row + dx];
                }
              }
            }
          for (size_t i = 0; i < L * L; ++i)
            o[i] = cnt[i] > 0 ? sum[i] / cnt[i] : std::numeric_limits<double>::quiet_NaN();
        }
        return out;
      },
      "e"_a, "flat"_a, "lag"_a);
  // sum_d a(d) sum_x u_i(x) u_j(x + d) for influence maps u (N, 2, S, S) (zero outside) and the
  // lags d of ``acov`` (2L+1, 2L+1) with nonzero entries: the correlated-noise propagation of
  // raycal.detect.covariance.corner_covariance (its symmetrised form), (N, 2, 2)
  m.def(
      "acov_quadform",
      [](nb::ndarray<const double, nb::ndim<4>, nb::c_contig, nb::device::cpu> u, In2 acov) {
        const size_t n = u.shape(0), S = u.shape(2);
        const int64_t L = ((int64_t)acov.shape(0) - 1) / 2;
        if (u.shape(1) != 2 || u.shape(3) != S || acov.shape(1) != acov.shape(0))
          throw std::invalid_argument("acov_quadform: u (N, 2, S, S), acov (2L+1, 2L+1) expected");
        auto out = make<double>({n, 2, 2});
        double* o = out.data();
        const double* ud = u.data();
        const double* ad = acov.data();
        {
          nb::gil_scoped_release rel;
          const int64_t s = (int64_t)S;
          for (size_t k = 0; k < n; ++k) {
            const double* u0 = ud + k * 2 * S * S;
            const double* u1 = u0 + S * S;
            // rows/columns holding nonzeros: the influence has compact support in its patch
            int64_t y0 = s, y1 = -1, x0 = s, x1 = -1;
            for (int64_t y = 0; y < s; ++y)
              for (int64_t x = 0; x < s; ++x)
                if (u0[y * s + x] != 0.0 || u1[y * s + x] != 0.0) {
                  y0 = std::min(y0, y); y1 = std::max(y1, y); x0 = std::min(x0, x); x1 = std::max(x1, x);
                }
            double white[4];
            raycal::cornernoise::quadform(u0, u1, s, y0, y1, x0, x1, ad, L, o + 4 * k, white);
          }
        }
        return out;
      },
      "u"_a, "acov"_a);
  // median of |I * L| over the interior pixels of an 8-bit image, L = [[1,-2,1],[-2,4,-2],[1,-2,1]]
  // (the integer fast path of raycal.detect.covariance.noise_sigma without a mask; exact)
  m.def(
      "laplacian_median",
      [](nb::ndarray<const uint8_t, nb::ndim<2>, nb::c_contig, nb::device::cpu> img) {
        const int64_t h = (int64_t)img.shape(0), w = (int64_t)img.shape(1);
        if (h < 3 || w < 3) throw std::invalid_argument("laplacian_median: image of at least 3x3 expected");
        const uint8_t* p = img.data();
        const size_t nh = 16 * 255 + 1;
        std::vector<int64_t> hist(nh, 0);
        {
          nb::gil_scoped_release rel;
          // the responses of a row first (vectorises), then counted into four histograms by x mod 4
          // (runs of equal responses in flat regions would serialise on one counter), summed
          std::vector<int32_t> row((size_t)w);
          std::vector<int64_t> h4(4 * nh, 0);
          for (int64_t y = 1; y < h - 1; ++y) {
            const uint8_t *a = p + (y - 1) * w, *b = p + y * w, *c = p + (y + 1) * w;
            for (int64_t x = 1; x < w - 1; ++x) {
              const int v = (a[x - 1] + a[x + 1] + c[x - 1] + c[x + 1]) - 2 * (a[x] + c[x] + b[x - 1] + b[x + 1]) + 4 * b[x];
              row[x] = v < 0 ? -v : v;
            }
            for (int64_t x = 1; x < w - 1; ++x) ++h4[(size_t)(x & 3) * nh + (size_t)row[x]];
          }
          for (size_t v = 0; v < nh; ++v) hist[v] = (h4[v] + h4[nh + v]) + (h4[2 * nh + v] + h4[3 * nh + v]);
        }
        const int64_t n = (h - 2) * (w - 2);
        // np.searchsorted(cumsum, t) (left): the first value whose cumulative count reaches t
        auto quant = [&](int64_t t) {
          int64_t cum = 0;
          for (size_t v = 0; v < hist.size(); ++v) {
            cum += hist[v];
            if (cum >= t) return (double)v;
          }
          return (double)(hist.size() - 1);
        };
        return 0.5 * (quant((n - 1) / 2 + 1) + quant(n / 2 + 1));
      },
      "img"_a);
}
