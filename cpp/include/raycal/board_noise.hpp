// The flat-region noise residuals of raycal.detect.covariance.noise_autocov in one compiled pass:
// the same steps as its NumPy/OpenCV code (Gaussian-blurred gradient magnitude, its 99th
// percentile on the region, the dilation, the box means of the flat pixels, the residuals and
// their lag products), equal to round-off. Dependency-free; the Python reference is
// noise_autocov's NumPy path (tests/test_detect_native.py checks both agree).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

namespace raycal {
namespace boardnoise {

struct FlatNoise {
  std::vector<double> c;   // (2L+1)^2 mean lag products (NaN where no pair)
  int64_t nflat = 0;       // flat pixels (after the box-count test)
  double nbar = 0.0;       // mean number of flat pixels in a flat pixel's box
};

// OpenCV's getGaussianKernel(n, sigma, CV_64F) for n > 7
inline std::vector<double> gaussian_taps(int n, double sigma) {
  std::vector<double> k(n);
  const double s2 = -0.5 / (sigma * sigma);
  double sum = 0;
  for (int i = 0; i < n; ++i) {
    const double x = i - (n - 1) * 0.5;
    k[i] = std::exp(s2 * x * x);
    sum += k[i];
  }
  for (double& v : k) v *= 1.0 / sum;
  return k;
}

// index under OpenCV's BORDER_REFLECT_101 (gfedcb|abcdefgh|gfedcba)
inline int64_t reflect101(int64_t i, int64_t n) {
  if (n == 1) return 0;
  while (i < 0 || i >= n) i = i < 0 ? -i : 2 * (n - 1) - i;
  return i;
}

// numpy.percentile(v, q) (method "linear") of float32 values; v is reordered
inline double percentile_linear(std::vector<float>& v, double q) {
  const size_t n = v.size();
  const double idx = q / 100.0 * (double)(n - 1);
  const size_t lo = (size_t)std::floor(idx);
  const size_t hi = std::min(lo + 1, n - 1);
  std::nth_element(v.begin(), v.begin() + lo, v.end());
  const double a = v[lo];
  const double b = hi == lo ? a : (double)*std::min_element(v.begin() + lo + 1, v.end());
  const double t = idx - (double)lo;
  const double d = b - a;
  return t >= 0.5 ? b - d * (1.0 - t) : a + d * t;     // numpy's _lerp
}

// percentile_linear(v, q) for q near the top (the 99th): the two order statistics it reads
// lie, but for a sample that says otherwise (then the full selection), among the values at or
// above a pivot taken from a strided sample of v, which are selected instead of all of v. The
// same result (order statistics are values); v is not reordered here, sub is a work buffer
inline double percentile_linear_top(const std::vector<float>& v, double q, std::vector<float>& sub) {
  const size_t n = v.size();
  if (n < 4096) { sub.assign(v.begin(), v.end()); return percentile_linear(sub, q); }
  const size_t lo = (size_t)std::floor(q / 100.0 * (double)(n - 1));
  const size_t stride = n / 1024;
  sub.clear();
  for (size_t i = 0; i < n; i += stride) sub.push_back(v[i]);
  // a sample rank ~2.5 % of the sample below the target rank's share (~4 standard deviations
  // of a random sample's rank; a pivot too high falls back to the full selection)
  const double share = (double)lo / (double)n;
  const size_t k = (size_t)std::max(0.0, std::floor((share - 0.025) * (double)sub.size()));
  std::nth_element(sub.begin(), sub.begin() + k, sub.end());
  const float pivot = sub[k];
  size_t below = 0;
  for (size_t i = 0; i < n; ++i) below += v[i] < pivot;     // NaN-free (gradient magnitudes)
  if (below > lo) { sub.assign(v.begin(), v.end()); return percentile_linear(sub, q); }
  sub.resize(n - below + 1);               // + 1: the slot the last value below may take
  size_t m = 0;
  for (size_t i = 0; i < n; ++i) {
    sub[m] = v[i];
    m += !(v[i] < pivot);
  }
  sub.resize(m);
  // ranks lo, lo + 1 of v are ranks lo - below, lo - below + 1 of sub
  const double idx = q / 100.0 * (double)(n - 1);
  const size_t l2 = lo - below;
  std::nth_element(sub.begin(), sub.begin() + l2, sub.end());
  const double a = sub[l2];
  const double bb = (lo + 1 > n - 1) ? a : (double)*std::min_element(sub.begin() + l2 + 1, sub.end());
  const double t = idx - (double)lo;
  const double d = bb - a;
  return t >= 0.5 ? bb - d * (1.0 - t) : a + d * t;      // numpy's _lerp
}

// four doubles (GCC vector: AVX2 or two SSE2 halves, as the clone is compiled), unaligned
typedef double v4du __attribute__((vector_size(32), aligned(8)));

// work buffers kept between calls (a fresh allocation of this size is page-faulted in every call);
// released after a call on a region larger than kKeep pixels
struct Buffers {
  std::vector<double> a, b, c, d;
  std::vector<float> g, gt, gr, sub;
  std::vector<uint8_t> flat;
};
constexpr size_t kKeep = (size_t)4 << 20;

// f: the cropped image (h rows of w, row stride fs), reg: the region mask (row stride rs); lag
// L, box 4L+1 (see noise_autocov); the body of flat_noise, compiled once per instruction set
inline __attribute__((always_inline)) void flat_noise_body(const double* f, int64_t fs,
                                                           const uint8_t* reg, int64_t rstride,
                                                           int64_t h, int64_t w, int64_t lag,
                                                           FlatNoise& out) {
  const int64_t L = 2 * lag + 1, box = 4 * lag + 1, near = lag + 2, bh = box / 2;
  out.c.assign((size_t)(L * L), std::numeric_limits<double>::quiet_NaN());
  const size_t N = (size_t)(h * w);
  static thread_local Buffers buf;
  struct Release {          // large regions: give the memory back when done
    Buffers& b; size_t n;
    ~Release() { if (n > kKeep) b = Buffers(); }
  } release{buf, N};
  std::vector<double>&tmp = buf.a, &bl = buf.b;
  tmp.resize(N);
  bl.resize(N);
  // Steps 1-5 decide "flat" only at region pixels: the dilated gradient is needed on the
  // region's bounding box, the gradient near px around it, the blur one more px around that and
  // its row pass kr rows further (all clipped to the array). Each value is computed by the same
  // expression as over the whole array (reflect-101 at the array's edges), so flat is the same.
  int64_t ry0 = h, ry1 = -1, rx0 = w, rx1 = -1;
  for (int64_t y = 0; y < h; ++y) {
    const uint8_t* rr = reg + y * rstride;
    for (int64_t x = 0; x < w; ++x)
      if (rr[x]) { ry0 = std::min(ry0, y); ry1 = y; rx0 = std::min(rx0, x); rx1 = std::max(rx1, x); }
  }
  if (ry1 < 0) return;
  auto clampr = [&](int64_t v) { return std::min<int64_t>(std::max<int64_t>(v, 0), h - 1); };
  auto clampc = [&](int64_t v) { return std::min<int64_t>(std::max<int64_t>(v, 0), w - 1); };
  const int64_t gy0 = clampr(ry0 - near), gy1 = clampr(ry1 + near);     // gradient rows, columns
  const int64_t gx0 = clampc(rx0 - near), gx1 = clampc(rx1 + near);
  const int64_t by0 = clampr(gy0 - 1), by1 = clampr(gy1 + 1);           // blur rows, columns
  const int64_t bx0 = clampc(gx0 - 1), bx1 = clampc(gx1 + 1);
  // 1. Gaussian blur sigma 1.5 (13 taps, reflect-101 border), rows then columns
  const int nk = 13, kr = 6;
  const std::vector<double> k = gaussian_taps(nk, 1.5);
  // the row pass on the rows the column pass reads (its reflected rows lie inside this range)
  const int64_t ty0 = clampr(by0 - kr), ty1 = clampr(by1 + kr);
  for (int64_t y = ty0; y <= ty1; ++y) {
    const double* row = f + y * fs;
    double* o = tmp.data() + y * w;
    // the interior tap by tap across the row (vectorises; each pixel's sum in tap order)
    const int64_t ia = std::min<int64_t>(kr, w), ib = std::max<int64_t>(w - kr, ia);
    const int64_t xa = std::max(ia, bx0), xb = std::max(std::min(ib, bx1 + 1), xa);
    // four pixels at a time with their 13-tap sums in a register (the sums of a tap-by-tap
    // accumulation across the row: from 0, tap 0 first)
    int64_t x = xa;
    for (; x + 4 <= xb; x += 4) {
      v4du acc = {0.0, 0.0, 0.0, 0.0};
      for (int t = 0; t < nk; ++t) acc += k[t] * *(const v4du*)(row + x + (t - kr));
      *(v4du*)(o + x) = acc;
    }
    for (; x < xb; ++x) {
      double acc = 0.0;
      for (int t = 0; t < nk; ++t) acc += k[t] * row[x + (t - kr)];
      o[x] = acc;
    }
    for (int64_t x = bx0; x <= bx1; ++x) {
      if (x >= ia && x < ib) continue;
      double s = 0;
      for (int t = 0; t < nk; ++t) s += k[t] * row[reflect101(x + t - kr, w)];
      o[x] = s;
    }
  }
  for (int64_t y = by0; y <= by1; ++y) {
    double* out_row = bl.data() + y * w;
    const double* src[nk];
    for (int t = 0; t < nk; ++t) src[t] = tmp.data() + reflect101(y + t - kr, h) * w;
    int64_t x = bx0;                   // four pixels at a time, tap sums in a register (as above)
    for (; x + 4 <= bx1 + 1; x += 4) {
      v4du acc = {0.0, 0.0, 0.0, 0.0};
      for (int t = 0; t < nk; ++t) acc += k[t] * *(const v4du*)(src[t] + x);
      *(v4du*)(out_row + x) = acc;
    }
    for (; x <= bx1; ++x) {
      double acc = 0.0;
      for (int t = 0; t < nk; ++t) acc += k[t] * src[t][x];
      out_row[x] = acc;
    }
  }
  // 2. gradient magnitude (numpy.gradient: central differences, one-sided at the border), float32
  std::vector<float>& g = buf.g;
  g.resize(N);
  const double* b = bl.data();
  for (int64_t y = gy0; y <= gy1; ++y) {
    const double* up = b + (y == 0 ? 0 : y - 1) * w;
    const double* dn = b + (y == h - 1 ? h - 1 : y + 1) * w;
    // numpy's division by the spacing (2 inside, 1 at the border) as the product by its
    // reciprocal, a power of two: the same value, without a division per pixel
    const double ydiv = (y == 0 || y == h - 1) ? 1.0 : 0.5;
    const double* r = b + y * w;
    float* gy_row = g.data() + y * w;
    // sqrt of the sum of squares, not hypot (no overflow here; equal after the float cast
    // but for ties at the last bit); the border columns apart, so that the interior vectorises
    auto mag = [](double gx, double gy) { return (float)std::sqrt(gx * gx + gy * gy); };
    if (gx0 == 0) gy_row[0] = mag(r[1] - r[0], (dn[0] - up[0]) * ydiv);
    const int64_t xe = std::min(gx1, w - 2);
    for (int64_t x = std::max<int64_t>(gx0, 1); x <= xe; ++x)
      gy_row[x] = mag((r[x + 1] - r[x - 1]) * 0.5, (dn[x] - up[x]) * ydiv);
    if (gx1 == w - 1) gy_row[w - 1] = mag(r[w - 1] - r[w - 2], (dn[w - 1] - up[w - 1]) * ydiv);
  }
  // 3. threshold: a tenth of the region's 99th percentile
  std::vector<float>& gr = buf.gr;
  gr.resize((size_t)((ry1 - ry0 + 1) * (rx1 - rx0 + 1)));
  size_t ng = 0;
  for (int64_t y = ry0; y <= ry1; ++y) {       // the region's values in order, without branches
    const uint8_t* rg = reg + y * rstride;
    const float* gg = g.data() + y * w;
    for (int64_t x = rx0; x <= rx1; ++x) {
      gr[ng] = gg[x];
      ng += rg[x] != 0;
    }
  }
  gr.resize(ng);
  if (gr.empty()) return;
  const double thr = 0.1 * (double)(float)percentile_linear_top(gr, 99.0, buf.sub);
  // 4. dilation by a (2 near + 1)^2 square (max over the pixels inside the image), rows then
  //    columns; only its comparison with thr is needed
  std::vector<float>& gt = buf.gt;
  gt.resize(N);
  for (int64_t y = gy0; y <= gy1; ++y) {
    const float* r = g.data() + y * w;
    float* o = gt.data() + y * w;
    std::copy(r + rx0, r + rx1 + 1, o + rx0);
    for (int64_t t = 1; t <= near; ++t) {      // offset by offset across the row (vectorises)
      for (int64_t x = rx0; x <= std::min(rx1, w - 1 - t); ++x) o[x] = std::max(o[x], r[x + t]);
      for (int64_t x = std::max(rx0, t); x <= rx1; ++x) o[x] = std::max(o[x], r[x - t]);
    }
  }
  // 5. flat pixels: in the region, no strong gradient near, at least ``lag`` inside the array
  std::vector<uint8_t>& flat = buf.flat;
  flat.assign(N, 0);
  std::vector<float> mv((size_t)w);            // the column maxima
  float* __restrict m = mv.data();
  for (int64_t y = std::max(lag, ry0); y <= std::min(h - lag - 1, ry1); ++y) {
    const int64_t y1 = std::min(h - 1, y + near), yb = std::max<int64_t>(0, y - near);
    std::copy(gt.data() + yb * w + rx0, gt.data() + yb * w + rx1 + 1, m + rx0);
    for (int64_t yy = yb + 1; yy <= y1; ++yy) {
      const float* __restrict r = gt.data() + yy * w;
      for (int64_t x = rx0; x <= rx1; ++x) m[x] = r[x] > m[x] ? r[x] : m[x];   // no NaN here
    }
    const float thrf = (float)thr;             // m < thr in double <=> m < thrf or m == thrf < thr
    const bool tie_lt = (double)thrf < thr;
    const uint8_t* __restrict rg = reg + y * rstride;
    uint8_t* __restrict fl = flat.data() + y * w;
    for (int64_t x = std::max(lag, rx0); x <= std::min(w - lag - 1, rx1); ++x)
      fl[x] = (uint8_t)((rg[x] != 0) & ((m[x] < thrf) | (tie_lt & (m[x] == thrf))));
  }
  // 6. box counts and sums of the flat pixels (zero outside the array), rows then columns, as
  //    running sums (exact for counts and for integer-valued images)
  std::vector<double>&rc = buf.a, &rs = buf.b, &cnt = buf.c, &sum = buf.d;   // tmp, bl are done
  cnt.resize(N);
  sum.resize(N);
  // Flat pixels lie in the region's box: the running sums start where their state is exactly
  // zero (nothing flat has entered yet: rows ry0 - bh - 1, columns rx0 - bh - 1, or the array's
  // start) and run to the box's end; the rows and columns before add or subtract exact zeros
  // in the full-array recurrence, so every stored value is the same. Only the box's columns are
  // stored.
  const int64_t ra = std::max<int64_t>(ry0 - 2 * bh - 2, 0), rb = std::min<int64_t>(ry1 + bh + 1, h - 1);
  for (int64_t y = ra; y <= rb; ++y) {
    const uint8_t* fl = flat.data() + y * w;
    const double* fr = f + y * fs;
    double a = 0, s = 0;
    int64_t xs = rx0 - bh - 1;
    if (xs <= 0) {
      xs = 0;
      for (int64_t xx = 0; xx <= std::min(w - 1, bh); ++xx)
        if (fl[xx]) { a += 1.0; s += fr[xx]; }
    }
    for (int64_t x = xs; x <= rx1; ++x) {
      rc[y * w + x] = a;
      rs[y * w + x] = s;
      const int64_t in = x + bh + 1, outx = x - bh;
      if (in < w && fl[in]) { a += 1.0; s += fr[in]; }
      if (outx >= 0 && fl[outx]) { a -= 1.0; s -= fr[outx]; }
    }
  }
  {
    const int64_t nx = rx1 - rx0 + 1;
    int64_t ys = ry0 - bh - 1;
    if (ys <= 0) {
      ys = 0;
      double* a = cnt.data() + rx0;
      double* s = sum.data() + rx0;
      std::fill(a, a + nx, 0.0);
      std::fill(s, s + nx, 0.0);
      for (int64_t yy = 0; yy <= std::min(h - 1, bh); ++yy)
        for (int64_t x = 0; x < nx; ++x) { a[x] += rc[yy * w + rx0 + x]; s[x] += rs[yy * w + rx0 + x]; }
    } else {
      std::fill(cnt.begin() + ys * w + rx0, cnt.begin() + ys * w + rx0 + nx, 0.0);
      std::fill(sum.begin() + ys * w + rx0, sum.begin() + ys * w + rx0 + nx, 0.0);
    }
    for (int64_t y = ys + 1; y <= ry1; ++y) {
      const double* pa = cnt.data() + (y - 1) * w + rx0;
      const double* ps = sum.data() + (y - 1) * w + rx0;
      double* na = cnt.data() + y * w + rx0;
      double* ns = sum.data() + y * w + rx0;
      const int64_t in = y + bh, outy = y - bh - 1;
      for (int64_t x = 0; x < nx; ++x) { na[x] = pa[x]; ns[x] = ps[x]; }
      if (in < h)
        for (int64_t x = 0; x < nx; ++x) { na[x] += rc[in * w + rx0 + x]; ns[x] += rs[in * w + rx0 + x]; }
      if (outy >= 0)
        for (int64_t x = 0; x < nx; ++x) { na[x] -= rc[outy * w + rx0 + x]; ns[x] -= rs[outy * w + rx0 + x]; }
    }
  }
  // 7. flat pixels with a quarter of their box flat; residuals from the box mean (in rc); e is
  //    zero elsewhere on the rows the lag products read
  std::vector<double>& e = buf.a;
  int64_t csum = 0;               // box counts are integers: their sum is exact in any order
  {
    const int64_t ea = std::max<int64_t>(ry0 - lag, 0), eb = std::min<int64_t>(ry1 + lag, h - 1);
    for (int64_t y = ea; y <= eb; ++y) {
      double* er = e.data() + y * w;
      if (y < ry0 || y > ry1) { std::fill(er, er + w, 0.0); continue; }
      std::fill(er, er + rx0, 0.0);
      std::fill(er + rx1 + 1, er + w, 0.0);
      // without branches (the same values): keep = flat with a quarter of its box flat
      const double qbox = 0.25 * (double)(box * box);
      const double* __restrict fr = f + y * fs;
      const double* __restrict cr = cnt.data() + y * w;
      const double* __restrict sr = sum.data() + y * w;
      uint8_t* __restrict fl = flat.data() + y * w;
      double* __restrict ee = e.data() + y * w;
      int64_t nf = 0, cs = 0;
      for (int64_t x = rx0; x <= rx1; ++x) {
        const bool keep = fl[x] && cr[x] >= qbox;
        const double v = fr[x] - sr[x] / std::max(cr[x], 1.0);
        ee[x] = keep ? v : 0.0;
        fl[x] = keep;
        nf += keep;
        cs += keep ? (int64_t)cr[x] : 0;
      }
      out.nflat += nf;
      csum += cs;
    }
  }
  if (out.nflat == 0) return;
  out.nbar = (double)csum / (double)out.nflat;
  // 8. mean lag products over the flat pairs, over the rows and, within a row, lag by lag (the
  //    rows a row pairs with stay in the L1 cache; each lag's sum runs over the rows in the same
  //    order as lag by lag over all rows: the same sums); e is zero off the flat pixels, so only
  //    the count needs the mask; lag -d pairs the same pixels as d
  std::vector<double> ps((size_t)(L * L), 0.0), pc((size_t)(L * L), 0.0);
  // each row's span of flat pixels (e and flat are zero outside it: the sums need no more)
  std::vector<int64_t> xs0((size_t)h, 0), xs1((size_t)h, -1);
  for (int64_t y = std::max(lag, ry0); y <= std::min(h - lag - 1, ry1); ++y) {   // flat: in the box
    const uint8_t* fr = flat.data() + y * w;
    int64_t a = rx0, b = rx1;
    while (a <= rx1 && !fr[a]) ++a;
    while (b >= a && !fr[b]) --b;
    xs0[y] = a <= rx1 ? a : w;
    xs1[y] = a <= rx1 ? b : -1;
  }
  for (int64_t y = lag; y < h - lag; ++y) {
    const int64_t xa = xs0[y], xb = xs1[y] + 1;
    if (xb <= xa) continue;
    const double* e0 = e.data() + y * w;
    const uint8_t* f0 = flat.data() + y * w;
    for (int64_t dy = 0; dy <= lag; ++dy)
      for (int64_t dx = -lag; dx <= lag; ++dx) {
        if (dy == 0 && dx < 0) continue;
        const double* e1 = e.data() + (y + dy) * w + dx;
        const uint8_t* f1 = flat.data() + (y + dy) * w + dx;
        // four lanes (lane q: the pixels xa + q + 4 i in order), the rest on lane 0
        v4du acc = {0.0, 0.0, 0.0, 0.0};
        int64_t x = xa;
        for (; x + 4 <= xb; x += 4) acc += *(const v4du*)(e0 + x) * *(const v4du*)(e1 + x);
        double s4[4] = {acc[0], acc[1], acc[2], acc[3]};
        for (; x < xb; ++x) s4[0] += e0[x] * e1[x];
        // the pairs both flat: the flags are 0/1 bytes, so eight at a time the byte sum of their
        // AND is its product with 0x0101.. shifted down (exact counts)
        int64_t c = 0;
        for (x = xa; x + 8 <= xb; x += 8) {
          uint64_t w0, w1;
          __builtin_memcpy(&w0, f0 + x, 8);
          __builtin_memcpy(&w1, f1 + x, 8);
          c += (int64_t)(((w0 & w1) * 0x0101010101010101ULL) >> 56);
        }
        for (; x < xb; ++x) c += f0[x] & f1[x];
        const size_t li = (size_t)((dy + lag) * L + (dx + lag));
        ps[li] += (s4[0] + s4[1]) + (s4[2] + s4[3]);
        pc[li] += (double)c;
      }
  }
  for (int64_t dy = 0; dy <= lag; ++dy)            // lag -d: the same pairs as d
    for (int64_t dx = -lag; dx <= lag; ++dx) {
      if (dy == 0 && dx < 0) continue;
      const size_t li = (size_t)((dy + lag) * L + (dx + lag)), lm = (size_t)((-dy + lag) * L + (-dx + lag));
      ps[lm] = ps[li];
      pc[lm] = pc[li];
    }
  for (size_t i = 0; i < (size_t)(L * L); ++i)
    out.c[i] = pc[i] > 0 ? ps[i] / pc[i] : std::numeric_limits<double>::quiet_NaN();
}

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
__attribute__((target("avx2,fma"))) inline void flat_noise_avx2(const double* f, int64_t fs,
                                                                 const uint8_t* reg, int64_t rs,
                                                                 int64_t h, int64_t w, int64_t lag,
                                                                 FlatNoise& out) {
  flat_noise_body(f, fs, reg, rs, h, w, lag, out);
}
#endif

// the passes four (AVX2) or two pixels at a time, chosen at run time (no -march in the build);
// fs, rs: the row strides of f and reg (elements; a crop of a larger array is read in place)
inline FlatNoise flat_noise(const double* f, const uint8_t* reg, int64_t h, int64_t w, int64_t lag,
                            int64_t fs = -1, int64_t rs = -1) {
  if (fs < 0) fs = w;
  if (rs < 0) rs = w;
  FlatNoise out;
#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) {
    flat_noise_avx2(f, fs, reg, rs, h, w, lag, out);
    return out;
  }
#endif
  flat_noise_body(f, fs, reg, rs, h, w, lag, out);
  return out;
}

}  // namespace boardnoise
}  // namespace raycal
