// raycal C++ core: B-spline basis functions and tensor-product surface evaluation.
// Header-only, dependency-free C++17. Mirrors src/raycal/spline/basis.py and tensor.py:
// clamped knot vectors on [0, 1], degree p <= kMaxDegree, basis and derivatives by the
// Cox–de Boor recursion in the form of Piegl & Tiller's algorithm A2.3 (000 (2.3.1), (2.3.7) with
// the sign typo corrected), surface control grid stored row-major as ctrl[(j * nu + i) * dim + k]
// (row j follows v, column i follows u).
#pragma once
#include <algorithm>
#include <cstddef>
#include <vector>

namespace raycal {
namespace bspline {

inline constexpr int kMaxDegree = 7;

// Knot span s with t[s] <= u < t[s+1], clamped to [p, n_ctrl - 1] (last span closed).
inline int find_span(const double* t, int n_ctrl, int p, double u) {
  if (u >= t[n_ctrl]) return n_ctrl - 1;
  if (u <= t[p]) return p;
  int lo = p, hi = n_ctrl;  // t[lo] <= u < t[hi]
  while (hi - lo > 1) {
    int mid = (lo + hi) / 2;
    if (u < t[mid]) hi = mid; else lo = mid;
  }
  return lo;
}

// Non-zero basis functions and derivatives: ders[k * (p + 1) + r] = d^k N_{s-p+r,p}(u) / du^k
// for k = 0..nder (nder <= p). Piegl & Tiller A2.3.
inline void ders_basis(const double* t, int span, double u, int p, int nder, double* ders) {
  double ndu[kMaxDegree + 1][kMaxDegree + 1];
  double left[kMaxDegree + 1], right[kMaxDegree + 1];
  ndu[0][0] = 1.0;
  for (int j = 1; j <= p; ++j) {
    left[j] = u - t[span + 1 - j];
    right[j] = t[span + j] - u;
    double saved = 0.0;
    for (int r = 0; r < j; ++r) {
      ndu[j][r] = right[r + 1] + left[j - r];
      double temp = ndu[r][j - 1] / ndu[j][r];
      ndu[r][j] = saved + right[r + 1] * temp;
      saved = left[j - r] * temp;
    }
    ndu[j][j] = saved;
  }
  for (int r = 0; r <= p; ++r) ders[r] = ndu[r][p];
  double a[2][kMaxDegree + 1] = {};
  for (int r = 0; r <= p; ++r) {
    int s1 = 0, s2 = 1;
    a[0][0] = 1.0;
    for (int k = 1; k <= nder; ++k) {
      double d = 0.0;
      int rk = r - k, pk = p - k;
      if (r >= k) {
        a[s2][0] = a[s1][0] / ndu[pk + 1][rk];
        d = a[s2][0] * ndu[rk][pk];
      }
      int j1 = rk >= -1 ? 1 : -rk;
      int j2 = (r - 1 <= pk) ? k - 1 : p - r;
      for (int j = j1; j <= j2; ++j) {
        a[s2][j] = (a[s1][j] - a[s1][j - 1]) / ndu[pk + 1][rk + j];
        d += a[s2][j] * ndu[rk + j][pk];
      }
      if (r <= pk) {
        a[s2][k] = -a[s1][k - 1] / ndu[pk + 1][r];
        d += a[s2][k] * ndu[r][pk];
      }
      ders[k * (p + 1) + r] = d;
      std::swap(s1, s2);
    }
  }
  double f = p;
  for (int k = 1; k <= nder; ++k) {
    for (int r = 0; r <= p; ++r) ders[k * (p + 1) + r] *= f;
    f *= (p - k);
  }
}

// A tensor-product surface view (non-owning).
struct Surface {
  const double* ctrl;   // (nv, nu, dim) row-major
  int nu, nv, dim, p;
  const double* ku;     // nu + p + 1 knots
  const double* kv;     // nv + p + 1 knots
};

// S, S_u, S_v at (u, v) for a compile-time dimension DIM (DIM = 0: runtime s.dim <= 16):
// out[0..dim) = S, out[dim..2dim) = S_u, out[2dim..3dim) = S_v (nder = 0 writes only S).
template <int DIM = 0>
inline void eval_t(const Surface& s, double u, double v, int nder, double* out) {
  const int p = s.p;
  const int dim = DIM ? DIM : s.dim;
  double bu[2 * (kMaxDegree + 1)], bv[2 * (kMaxDegree + 1)];
  int su = find_span(s.ku, s.nu, p, u), sv = find_span(s.kv, s.nv, p, v);
  ders_basis(s.ku, su, u, p, nder, bu);
  ders_basis(s.kv, sv, v, p, nder, bv);
  const int nout = nder ? 3 * dim : dim;
  for (int k = 0; k < nout; ++k) out[k] = 0.0;
  for (int j = 0; j <= p; ++j) {
    const double* row = s.ctrl + (static_cast<std::ptrdiff_t>(sv - p + j) * s.nu + (su - p)) * dim;
    double t0[16], t1[16];
    for (int k = 0; k < dim; ++k) { t0[k] = 0.0; t1[k] = 0.0; }
    for (int i = 0; i <= p; ++i) {
      const double* P = row + i * dim;
      const double b0 = bu[i];
      for (int k = 0; k < dim; ++k) t0[k] += b0 * P[k];
      if (nder) {
        const double b1 = bu[p + 1 + i];
        for (int k = 0; k < dim; ++k) t1[k] += b1 * P[k];
      }
    }
    const double w0 = bv[j];
    for (int k = 0; k < dim; ++k) out[k] += w0 * t0[k];
    if (nder) {
      const double w1 = bv[p + 1 + j];
      for (int k = 0; k < dim; ++k) {
        out[dim + k] += w0 * t1[k];
        out[2 * dim + k] += w1 * t0[k];
      }
    }
  }
}

inline void eval(const Surface& s, double u, double v, int nder, double* out) {
  if (s.dim == 6) eval_t<6>(s, u, v, nder, out); else eval_t<0>(s, u, v, nder, out);
}


// Per-span power-basis form of a surface (fast batch evaluation). On the knot span
// [t_s, t_{s+1}) of u (length h_u) every basis function is a cubic (degree p) polynomial in the
// local coordinate a = (u - t_s)/h_u in [0, 1]: N(u) = sum_k N^(k)(t_s) h_u^k / k! a^k (the
// Taylor expansion is exact). Per span pair (su, sv) the surface is therefore
//   S(u, v) = sum_{k,l <= p} C[su, sv, l, k] a^k b^l,
// C = sum over the (p+1)^2 active control points of (Taylor coefficients in u) x (in v) x P.
// Evaluation is one span lookup and a 2-D Horner scheme: no Cox-de Boor recursion per query.
// Agrees with eval() to round-off (the coefficients are O(|P|) because a is normalised).
struct SpanTable {
  int p = 3, dim = 6, nsu = 0, nsv = 0;     // spans in u and v
  const double* ku = nullptr;
  const double* kv = nullptr;
  int nu = 0, nv = 0;
  std::vector<double> coef;                 // (nsv, nsu, p+1 (l), p+1 (k), dim)

  explicit SpanTable(const Surface& s) : p(s.p), dim(s.dim), ku(s.ku), kv(s.kv), nu(s.nu), nv(s.nv) {
    nsu = s.nu - s.p;
    nsv = s.nv - s.p;
    const int q = p + 1;
    coef.assign(static_cast<size_t>(nsu) * nsv * q * q * dim, 0.0);
    std::vector<double> Tu(static_cast<size_t>(nsu) * q * q), Tv(static_cast<size_t>(nsv) * q * q);
    auto taylor = [&](const double* t, int ns, std::vector<double>& T) {
      double ders[(kMaxDegree + 1) * (kMaxDegree + 1)];
      for (int j = 0; j < ns; ++j) {
        const int span = p + j;
        const double h = t[span + 1] - t[span];
        ders_basis(t, span, t[span], p, p, ders);
        double f = 1.0;  // h^k / k!
        for (int k = 0; k <= p; ++k) {
          for (int r = 0; r <= p; ++r) T[(static_cast<size_t>(j) * q + k) * q + r] = ders[k * q + r] * f;
          f *= h / (k + 1);
        }
      }
    };
    taylor(ku, nsu, Tu);
    taylor(kv, nsv, Tv);
    for (int jv = 0; jv < nsv; ++jv)
      for (int ju = 0; ju < nsu; ++ju) {
        double* C = coef.data() + (static_cast<size_t>(jv) * nsu + ju) * q * q * dim;
        for (int l = 0; l <= p; ++l)
          for (int k = 0; k <= p; ++k) {
            double* c = C + (l * q + k) * dim;
            for (int j = 0; j <= p; ++j) {
              const double wv = Tv[(static_cast<size_t>(jv) * q + l) * q + j];
              if (wv == 0.0) continue;
              const double* row = s.ctrl + (static_cast<std::ptrdiff_t>(jv + j) * s.nu + ju) * dim;
              for (int i = 0; i <= p; ++i) {
                const double w = wv * Tu[(static_cast<size_t>(ju) * q + k) * q + i];
                if (w == 0.0) continue;
                for (int d = 0; d < dim; ++d) c[d] += w * row[i * dim + d];
              }
            }
          }
      }
  }

  // S(u, v) into out[0..dim) for u, v in [0, 1] (the same spans as find_span).
  template <int DIM>
  inline void eval(double u, double v, double* out) const {
    const int su = find_span(ku, nu, p, u), sv = find_span(kv, nv, p, v);
    const double a = (u - ku[su]) / (ku[su + 1] - ku[su]);
    const double b = (v - kv[sv]) / (kv[sv + 1] - kv[sv]);
    const int q = p + 1;
    const double* C = coef.data() + (static_cast<size_t>(sv - p) * nsu + (su - p)) * q * q * DIM;
    double acc[DIM];
    for (int d = 0; d < DIM; ++d) acc[d] = 0.0;
    for (int l = p; l >= 0; --l) {
      const double* c = C + l * q * DIM;
      double row[DIM];
      for (int d = 0; d < DIM; ++d) row[d] = c[p * DIM + d];
      for (int k = p - 1; k >= 0; --k)
        for (int d = 0; d < DIM; ++d) row[d] = row[d] * a + c[k * DIM + d];
      for (int d = 0; d < DIM; ++d) acc[d] = acc[d] * b + row[d];
    }
    for (int d = 0; d < DIM; ++d) out[d] = acc[d];
  }
};

}  // namespace bspline
}  // namespace raycal
