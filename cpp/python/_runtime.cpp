// raycal.core._runtime: Python bindings of the embeddable runtime headers (ff_tables.hpp,
// rectify.hpp, directions.hpp). Thin wrappers only; all maths lives in the headers.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <cstdint>
#include <stdexcept>

#include "raycal/directions.hpp"
#include "raycal/ff_tables.hpp"
#include "raycal/rectify.hpp"

namespace nb = nanobind;
using namespace raycal;

using FTab = nb::ndarray<const float, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using DPts = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using Spans = nb::ndarray<const int32_t, nb::ndim<2>, nb::c_contig, nb::device::cpu>;

static ff::Tables tables(const FTab& lhx, const FTab& lhy, const FTab& lv, int width, int height, int step) {
  if (step < 1 || width < 1 || height < 1) throw std::invalid_argument("width, height, step must be positive");
  ff::Tables t = ff::make_tables(width, height, step, static_cast<int>(lv.shape(1)), lhx.data(), lhy.data(), lv.data());
  if (static_cast<int>(lhx.shape(0)) != t.ncol || static_cast<int>(lhy.shape(0)) != t.ncol ||
      static_cast<int>(lv.shape(0)) != t.nrow || lhx.shape(1) != lv.shape(1) || lhy.shape(1) != lv.shape(1))
    throw std::invalid_argument("table shapes do not match width, height and step");
  return t;
}

template <class T>
static nb::object rectify_t(nb::ndarray<const T, nb::c_contig, nb::device::cpu> src, const FTab& lhx,
                            const FTab& lhy, const FTab& lv, int width, int height, int step,
                            nb::object spans_obj, int fill, int threads, nb::object out_obj) {
  ff::Tables t = tables(lhx, lhy, lv, width, height, step);
  if (src.ndim() != 2 && src.ndim() != 3) throw std::invalid_argument("image must be (H, W) or (H, W, C)");
  const int C = src.ndim() == 3 ? static_cast<int>(src.shape(2)) : 1;
  ImageView<const T> s;
  s.data = src.data(); s.height = static_cast<int>(src.shape(0)); s.width = static_cast<int>(src.shape(1));
  s.channels = C; s.stride = static_cast<std::ptrdiff_t>(s.width) * C;
  const int32_t* spans = nullptr;
  Spans sp;
  if (!spans_obj.is_none()) {
    sp = nb::cast<Spans>(spans_obj);
    if (static_cast<int>(sp.shape(0)) != height || sp.shape(1) != 2) throw std::invalid_argument("spans must be (height, 2)");
    spans = sp.data();
  }
  size_t total = static_cast<size_t>(width) * height * C;
  // out: a caller's C-contiguous (height, width[, C]) array of the same type, written in place
  // (a video loop reuses one buffer: no allocation and no page faults per frame)
  using Out = nb::ndarray<T, nb::c_contig, nb::device::cpu>;
  Out given;
  T* out;
  nb::capsule owner;
  if (!out_obj.is_none()) {
    given = nb::cast<Out>(out_obj);
    const bool shape_ok = given.ndim() == src.ndim() && static_cast<int>(given.shape(0)) == height &&
                          static_cast<int>(given.shape(1)) == width && (src.ndim() == 2 || static_cast<int>(given.shape(2)) == C);
    if (!shape_ok) throw std::invalid_argument("out must be a C-contiguous array of the output's shape and type");
    out = given.data();
  } else {
    out = new T[total];
    owner = nb::capsule(out, [](void* p) noexcept { delete[] static_cast<T*>(p); });
  }
  ImageView<T> d;
  d.data = out; d.width = width; d.height = height; d.channels = C; d.stride = static_cast<std::ptrdiff_t>(width) * C;
  bool ok;
  {
    nb::gil_scoped_release rel;
    ok = rectify<T>(t, s, d, spans, static_cast<T>(fill), threads);
  }
  if (!ok) throw std::invalid_argument("rectify: image too small or mismatched arguments");
  if (!out_obj.is_none()) return out_obj;
  if (src.ndim() == 2) {
    size_t shape[2] = {static_cast<size_t>(height), static_cast<size_t>(width)};
    return nb::cast(nb::ndarray<nb::numpy, T>(out, 2, shape, owner));
  }
  size_t shape[3] = {static_cast<size_t>(height), static_cast<size_t>(width), static_cast<size_t>(C)};
  return nb::cast(nb::ndarray<nb::numpy, T>(out, 3, shape, owner));
}

NB_MODULE(_runtime, m) {
  m.doc() = "raycal embeddable runtime: free-function tables, rectification, C2W directions";
  m.def("rectify_u8", &rectify_t<uint8_t>, nb::arg("image"), nb::arg("lhx"), nb::arg("lhy"), nb::arg("lv"),
        nb::arg("width"), nb::arg("height"), nb::arg("step"), nb::arg("spans") = nb::none(),
        nb::arg("fill") = 0, nb::arg("threads") = 1, nb::arg("out") = nb::none());
  m.def("rectify_u16", &rectify_t<uint16_t>, nb::arg("image"), nb::arg("lhx"), nb::arg("lhy"), nb::arg("lv"),
        nb::arg("width"), nb::arg("height"), nb::arg("step"), nb::arg("spans") = nb::none(),
        nb::arg("fill") = 0, nb::arg("threads") = 1, nb::arg("out") = nb::none());
  m.def("dense_maps", [](const FTab& lhx, const FTab& lhy, const FTab& lv, int width, int height, int step) {
    ff::Tables t = tables(lhx, lhy, lv, width, height, step);
    size_t N = static_cast<size_t>(width) * height;
    float* mx = new float[N];
    float* my = new float[N];
    nb::capsule ox(mx, [](void* p) noexcept { delete[] static_cast<float*>(p); });
    nb::capsule oy(my, [](void* p) noexcept { delete[] static_cast<float*>(p); });
    { nb::gil_scoped_release rel; dense_maps(t, mx, my); }
    size_t shape[2] = {static_cast<size_t>(height), static_cast<size_t>(width)};
    return nb::make_tuple(nb::ndarray<nb::numpy, float>(mx, 2, shape, ox), nb::ndarray<nb::numpy, float>(my, 2, shape, oy));
  });
  m.def("apply_points", [](const FTab& lhx, const FTab& lhy, const FTab& lv, int width, int height, int step, const DPts& xy) {
    ff::Tables t = tables(lhx, lhy, lv, width, height, step);
    if (xy.shape(1) != 2) throw std::invalid_argument("points must be (N, 2)");
    size_t N = xy.shape(0);
    double* out = new double[2 * N];
    nb::capsule o(out, [](void* p) noexcept { delete[] static_cast<double*>(p); });
    ff::apply_points(t, xy.data(), out, N);
    size_t shape[2] = {N, 2};
    return nb::ndarray<nb::numpy, double>(out, 2, shape, o);
  }, "points + field(points) for (N, 2) float64 points (2n multiply-adds per coordinate)");
  m.def("directions", [](const DPts& xy, double fx, double fy, double cx, double cy, double skew, int kind, double xi) {
    if (xy.shape(1) != 2) throw std::invalid_argument("pixels must be (N, 2)");
    if (kind < 0 || kind > 2) throw std::invalid_argument("kind must be 0 (pinhole), 1 (unified) or 2 (sqrt-free)");
    size_t N = xy.shape(0);
    double* out = new double[3 * N];
    nb::capsule o(out, [](void* p) noexcept { delete[] static_cast<double*>(p); });
    c2w::Intrinsics K; K.fx = fx; K.fy = fy; K.cx = cx; K.cy = cy; K.skew = skew;
    c2w::directions(xy.data(), out, N, K, static_cast<c2w::Kind>(kind), xi, nullptr);
    size_t shape[2] = {N, 3};
    return nb::ndarray<nb::numpy, double>(out, 2, shape, o);
  }, nb::arg("pixels"), nb::arg("fx"), nb::arg("fy"), nb::arg("cx"), nb::arg("cy"), nb::arg("skew") = 0.0,
     nb::arg("kind") = 0, nb::arg("xi") = 0.0,
     "unit direction vectors from pixels: kind 0 pinhole, 1 unified (Eq 3.43), 2 square-root-free (Eq 3.47)");
}
