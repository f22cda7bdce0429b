// Per-point sums of the generic initialisation's centre-grid pass (src/raycal/calibrate/init.py
// _fit_at_centres_planar): the stage-1 Gram matrices of the radial constraint, the sign test of
// each pose candidate and the stage-2 normal-equation pieces, per view (a segment of consecutive
// points) of every candidate centre. The NumPy pass builds a dozen (N, ≤ 21) temporaries per
// grid level for these sums; here each segment's terms are formed in a small buffer and summed
// in numpy's order: np.add.reduceat gives a segment's first term plus the pairwise sum of the
// others (numpy's pairwise summation: blocks of 8 partial sums up to 128 terms, halves above),
// and every term is the same IEEE operations in the same order as the NumPy expression, so
// every sum has numpy's bits (tests/test_centre_grid_native.py). The eigen-decompositions, SVDs
// and small solves between the stages stay in NumPy.
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <vector>

namespace raycal {
namespace centre_grid {

// numpy's DOUBLE_pairwise_sum over n terms a[0], a[s], a[2s], ...
inline double pairwise(const double* a, size_t n, size_t s) {
  if (n < 8) {
    double res = -0.0;
    for (size_t i = 0; i < n; ++i) res += a[i * s];
    return res;
  }
  if (n <= 128) {
    double r[8];
    for (int j = 0; j < 8; ++j) r[j] = a[j * s];
    size_t i = 8;
    for (; i < n - (n % 8); i += 8)
      for (size_t j = 0; j < 8; ++j) r[j] += a[(i + j) * s];
    double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    for (; i < n; ++i) res += a[i * s];
    return res;
  }
  size_t n2 = n / 2;
  n2 -= n2 % 8;
  return pairwise(a, n2, s) + pairwise(a + n2 * s, n - n2, s);
}

// np.add.reduceat of one segment of n ≥ 1 terms (column j of a row-major buffer of width w)
inline double segment_sum(const double* buf, size_t n, size_t w, size_t j) {
  if (n == 0) return 0.0;
  if (n == 1) return buf[j];
  return buf[j] + pairwise(buf + w + j, n - 1, w);
}

// Stage 1, per segment k (points starts[k] .. starts[k+1]):
//   M = [v x, v y, −u x, −u y, v, −u],  sc = √Σ M² (0 → 1),  Ms = M / sc,
//   G = Σ Ms_i Ms_j over the lower triangle (np.tril_indices(6) order).
// sc: (S, 6), G: (S, 21).
inline void stage1(const double* u, const double* v, const double* x, const double* y,
                   const int64_t* starts, size_t S, double* sc, double* G) {
  std::vector<double> M, T;
  for (size_t k = 0; k < S; ++k) {
    const size_t s0 = static_cast<size_t>(starts[k]), n = static_cast<size_t>(starts[k + 1]) - s0;
    M.assign(6 * n, 0.0);
    T.assign(21 * std::max<size_t>(n, 1), 0.0);
    for (size_t i = 0; i < n; ++i) {
      const double ui = u[s0 + i], vi = v[s0 + i], xi = x[s0 + i], yi = y[s0 + i];
      double* m = &M[6 * i];
      m[0] = vi * xi;
      m[1] = vi * yi;
      m[2] = (-ui) * xi;
      m[3] = (-ui) * yi;
      m[4] = vi;
      m[5] = -ui;
      for (int j = 0; j < 6; ++j) T[6 * i + j] = m[j] * m[j];
    }
    double* sk = sc + 6 * k;
    for (size_t j = 0; j < 6; ++j) {
      sk[j] = std::sqrt(segment_sum(T.data(), n, 6, j));
      if (sk[j] == 0.0) sk[j] = 1.0;
    }
    for (size_t i = 0; i < n; ++i) {
      double ms[6];
      for (int j = 0; j < 6; ++j) ms[j] = M[6 * i + j] / sk[j];
      int t = 0;
      for (int a = 0; a < 6; ++a)
        for (int b = 0; b <= a; ++b) T[21 * i + t++] = ms[a] * ms[b];
    }
    for (size_t j = 0; j < 21; ++j) G[21 * k + j] = segment_sum(T.data(), n, 21, j);
  }
}

// The sign test of one pose candidate per segment: Σ (A u + B v) with
// A = c1x x + c2x y + tx, B = c1y x + c2y y + ty (cand: (S, 6) = c1x, c2x, tx, c1y, c2y, ty).
inline void flip_sums(const double* cand, const double* x, const double* y, const double* u,
                      const double* v, const int64_t* starts, size_t S, double* out) {
  std::vector<double> T;
  for (size_t k = 0; k < S; ++k) {
    const size_t s0 = static_cast<size_t>(starts[k]), n = static_cast<size_t>(starts[k + 1]) - s0;
    const double* c = cand + 6 * k;
    T.assign(std::max<size_t>(n, 1), 0.0);
    for (size_t i = 0; i < n; ++i) {
      const size_t p = s0 + i;
      const double A = (c[0] * x[p] + c[1] * y[p]) + c[2];
      const double B = (c[3] * x[p] + c[4] * y[p]) + c[5];
      T[i] = A * u[p] + B * v[p];
    }
    out[k] = segment_sum(T.data(), n, 1, 0);
  }
}

// init.py _stage2_basis: per point ρ = |p| (np.linalg.norm) and (1, ρ², ρ³, …, ρ^degree) —
// ρ² as numpy's square (ρ ρ), the higher powers by libm's pow as numpy's power. out: (N, degree).
inline void basis(const double* p, size_t N, size_t degree, double* out) {
  std::vector<double> ex(degree + 1);
  for (size_t j = 0; j <= degree; ++j) ex[j] = static_cast<double>(j);
  for (size_t i = 0; i < N; ++i) {
    const double rho = std::sqrt(p[2 * i] * p[2 * i] + p[2 * i + 1] * p[2 * i + 1]);
    double* o = out + degree * i;
    o[0] = 1.0;
    for (size_t j = 2; j <= degree; ++j) o[j - 1] = j == 2 ? rho * rho : std::pow(rho, ex[j]);
  }
}

// np.einsum("kij,kj->ki", R, X) for one 3 × 3 R (row-major) and point X: numpy's
// sum-of-products order for three terms, (R_i0 X0 + R_i2 X2) + R_i1 X1.
inline void rotate_einsum(const double* R, const double* X, double* Y) {
  for (int i = 0; i < 3; ++i) Y[i] = (R[3 * i] * X[0] + R[3 * i + 2] * X[2]) + R[3 * i + 1] * X[1];
}

// Stage 2 of one pose candidate per segment, from the points in its frame Y (N, 3), its
// (t1, t2) tt (S, 2), the basis (N, 4) = (1, ρ², ρ³, ρ⁴) and pp = u² + v²:
//   A = Y0 + t1, B = Y1 + t2, Z = Y2, AB = A² + B², Ap = A u + B v;
//   MtM = Σ basis_i basis_j AB (np.tril_indices(4) order, (S, 10)), Mm = −Σ basis Ap (S, 4),
//   Mb = Σ basis (Ap Z) (S, 4), mb = −Σ pp Z, bb = Σ pp Z Z.
// Y = R_k Xl (rotate_einsum) with the candidate's rotation R (S, 3, 3) and the points in their
// plane frame Xl (N, 3).
inline void stage2(const double* R, const double* Xl, const double* tt, const double* u,
                   const double* v, const double* basis, const double* pp, const int64_t* starts,
                   size_t S, double* MtM, double* Mm, double* Mb, double* mb, double* bb) {
  constexpr size_t W = 10 + 4 + 4 + 2;
  std::vector<double> T;
  for (size_t k = 0; k < S; ++k) {
    const size_t s0 = static_cast<size_t>(starts[k]), n = static_cast<size_t>(starts[k + 1]) - s0;
    T.assign(W * std::max<size_t>(n, 1), 0.0);
    for (size_t i = 0; i < n; ++i) {
      const size_t p = s0 + i;
      double Y[3];
      rotate_einsum(R + 9 * k, Xl + 3 * p, Y);
      const double A = Y[0] + tt[2 * k], B = Y[1] + tt[2 * k + 1], Z = Y[2];
      const double AB = A * A + B * B;
      const double Ap = A * u[p] + B * v[p];
      const double ApZ = Ap * Z;
      const double* bs = basis + 4 * p;
      double* t = &T[W * i];
      int m = 0;
      for (int a = 0; a < 4; ++a)
        for (int b = 0; b <= a; ++b) t[m++] = (bs[a] * bs[b]) * AB;
      for (int a = 0; a < 4; ++a) t[10 + a] = bs[a] * Ap;
      for (int a = 0; a < 4; ++a) t[14 + a] = bs[a] * ApZ;
      const double pz = pp[p] * Z;
      t[18] = pz;
      t[19] = pz * Z;
    }
    for (size_t j = 0; j < 10; ++j) MtM[10 * k + j] = segment_sum(T.data(), n, W, j);
    for (size_t j = 0; j < 4; ++j) Mm[4 * k + j] = -segment_sum(T.data(), n, W, 10 + j);
    for (size_t j = 0; j < 4; ++j) Mb[4 * k + j] = segment_sum(T.data(), n, W, 14 + j);
    mb[k] = -segment_sum(T.data(), n, W, 18);
    bb[k] = segment_sum(T.data(), n, W, 19);
  }
}

// The angular cost of each centre's fit (init.py _joint_stage2_all): per point of centre c
// (points c K .. (c + 1) K, segment k = its view with pose (Rw_k, tw_k)), p = (q − c_c) / N,
// ρ = |p|, f = a0 + Σ_{j ≥ 2} a_{j−1} ρ^j (ρ^j from bs), d = (p, f) / |·|,
// Y = Rw_k X + tw_k, Y /= |Y|, e = |d × Y|²; cost_c = mean of e over its points (numpy's
// pairwise sum over the K terms, then / K). a: (C, degree), Rw: (S, 3, 3), tw: (S, 3).
// bs: basis(p) of the same points (N, degree), so that no power is computed twice.
inline void joint_cost(const double* q, const double* X, const double* cs, double N,
                       const double* a, size_t degree, const double* Rw, const double* tw,
                       const int64_t* starts, size_t S, size_t C, size_t K, const double* bs,
                       double* cost) {
  std::vector<double> e(std::max<size_t>(K, 1));
  size_t k = 0;
  for (size_t c = 0; c < C; ++c) {
    const double* ac = a + degree * c;
    for (size_t i = 0; i < K; ++i) {
      const size_t pt = c * K + i;
      while (k + 1 < S && static_cast<size_t>(starts[k + 1]) <= pt) ++k;
      const double p0 = (q[2 * pt] - cs[2 * c]) / N, p1 = (q[2 * pt + 1] - cs[2 * c + 1]) / N;
      double f = 0.0;
      for (size_t j = 2; j <= degree; ++j) f = f + ac[j - 1] * bs[degree * pt + j - 1];
      f = ac[0] + f;
      const double nd = std::sqrt((p0 * p0 + p1 * p1) + f * f);
      const double d0 = p0 / nd, d1 = p1 / nd, d2 = f / nd;
      double Y[3];
      rotate_einsum(Rw + 9 * k, X + 3 * pt, Y);
      for (int r = 0; r < 3; ++r) Y[r] = Y[r] + tw[3 * k + r];
      const double ny = std::sqrt((Y[0] * Y[0] + Y[1] * Y[1]) + Y[2] * Y[2]);
      const double y0 = Y[0] / ny, y1 = Y[1] / ny, y2 = Y[2] / ny;
      const double c0 = d1 * y2 - d2 * y1, c1 = d2 * y0 - d0 * y2, c2 = d0 * y1 - d1 * y0;
      e[i] = (c0 * c0 + c1 * c1) + c2 * c2;
    }
    cost[c] = pairwise(e.data(), K, 1) / static_cast<double>(K);
  }
}

}  // namespace centre_grid
}  // namespace raycal
