// PatchBlender: blend_point for every point of a patch, the passes turned inside out (patch by
// patch over points instead of point by point over patches). Each pass computes what
// blend_point computes for a point, with the same IEEE operations in the same order (Eigen's
// order written out: a dot product is (x0 y0 + x1 y1) + x2 y2, to_world is
// ((origin + u a_u) + v a_v) + h a_n), and every point's sums take the home patch first, then
// its covering neighbours in ascending order, as blend_point's loop does: the same bits.
#include <algorithm>
#include <cmath>
#include <cstring>

#include "lanes.hpp"
#include "specstream/blend/blend.hpp"
#include "stencil.hpp"

namespace specstream::blend {
namespace {

using detail::sample4;
using detail::V4;

// blend_point keeps the normals and weights of at most this many contributions for its check.
constexpr uint32_t kMaxChecked = 32;

// The per-point arrays of the passes, each `stride` doubles (the point count rounded up to a
// whole vector, so the vector stores of the last points stay inside).
// clang-format off
enum Field {
  kU, kV,           // the point in the home frame
  kQ0, kQ1, kQ2,    // the home surface point
  kH0, kH1, kH2,    // the home surface normal
  kP0, kP1, kP2,    // the weighted sum of positions
  kN0, kN1, kN2,    // the weighted sum of normals
  kWs,              // the sum of weights
  kWh,              // the home weight
  kFields
};
// clang-format on

struct Lanes {
  double* f[kFields];
};

__attribute__((always_inline)) inline void store4(double* to, const V4& v) {
  std::memcpy(to, &v, sizeof v);
}

// (A macro, not a function: a function returning a 32-byte vector would change the baseline
// function's ABI, and GCC warns of writing one through a reference as maybe uninitialised.)
#define SPECSTREAM_GATHER4(from, at)                           \
  V4 {                                                         \
    (from)[at[0]], (from)[at[1]], (from)[at[2]], (from)[at[3]] \
  }

// (This file is compiled with -fno-math-errno: then std::sqrt of a lane is the square root
// instruction alone, and four of them become one vector instruction; errno is never read.)
__attribute__((always_inline)) inline void sqrt4(const V4& z, V4& r) {
  r = V4{std::sqrt(z[0]), std::sqrt(z[1]), std::sqrt(z[2]), std::sqrt(z[3])};
}

// Eigen's normalized(): n / sqrt(squaredNorm) where the squared norm is above zero, else n.
__attribute__((always_inline)) inline void normalize4(V4 n[3]) {
  const V4 zero = {0, 0, 0, 0};
  const V4 z = (n[0] * n[0] + n[1] * n[1]) + n[2] * n[2];
  V4 r;
  sqrt4(z, r);
  const auto positive = z > zero;
  for (int c = 0; c < 3; ++c) n[c] = positive ? n[c] / r : n[c];
}

// The height field's unit normal from its slopes (PatchFrame::normal_to_world).
__attribute__((always_inline)) inline void normal4(const sda::PatchFrame& f, const V4& dhdu,
                                                   const V4& dhdv, V4 n[3]) {
  for (int c = 0; c < 3; ++c) n[c] = ((-dhdu) * f.axis_u[c] - dhdv * f.axis_v[c]) + f.axis_n[c];
  normalize4(n);
}

// The home patch at every point: its surface point, normal and weight (floored at 1e-6), which
// also start the point's sums.
__attribute__((always_inline)) inline void home_pass(const PatchSurface& home,
                                                     std::span<const Eigen::Vector3d> x,
                                                     const Lanes& l) {
  const sda::PatchFrame& f = home.frame;
  const size_t n = x.size();
  for (size_t k = 0; k < n; k += 4) {
    const Eigen::Vector3d* p[4];
    for (size_t s = 0; s < 4; ++s) p[s] = &x[std::min(k + s, n - 1)];
    V4 d[3];
    for (int c = 0; c < 3; ++c)
      d[c] = V4{(*p[0])[c], (*p[1])[c], (*p[2])[c], (*p[3])[c]} - f.origin[c];
    const V4 u = (d[0] * f.axis_u[0] + d[1] * f.axis_u[1]) + d[2] * f.axis_u[2];
    const V4 v = (d[0] * f.axis_v[0] + d[1] * f.axis_v[1]) + d[2] * f.axis_v[2];
    V4 h, dhdu, dhdv;
    sample4(home.height, u, v, h, dhdu, dhdv);
    V4 nrm[3];
    normal4(f, dhdu, dhdv, nrm);
    V4 w;
    sample4(home.weight, u, v, w);
    const V4 floor = V4{0, 0, 0, 0} + 1e-6;
    w = floor < w ? w : floor;  // std::max(1e-6, w)
    store4(l.f[kU] + k, u);
    store4(l.f[kV] + k, v);
    for (int c = 0; c < 3; ++c) {
      const V4 q = ((f.origin[c] + u * f.axis_u[c]) + v * f.axis_v[c]) + h * f.axis_n[c];
      store4(l.f[kQ0 + c] + k, q);
      store4(l.f[kH0 + c] + k, nrm[c]);
      store4(l.f[kP0 + c] + k, w * q);
      store4(l.f[kN0 + c] + k, w * nrm[c]);
    }
    store4(l.f[kWs] + k, w);
    store4(l.f[kWh] + k, w);
  }
}

// One neighbour at the points it covers (`points`, ascending, so no two lanes share a point):
// blend_point's evaluate at the home surface point, the normal turned to the home normal's
// side, added to the point's sums where the weight is above zero. A contribution blend_point
// would keep for its check (the first kMaxChecked of a point, the home's included) goes to
// `kept` as weight and normal; any other gets weight 0 there.
__attribute__((always_inline)) inline void neighbour_pass(const PatchSurface& o,
                                                          std::span<const uint32_t> points,
                                                          const Lanes& l, uint32_t* count,
                                                          double* kept) {
  const sda::PatchFrame& f = o.frame;
  const sda::Rect2& e = o.extended;
  const V4 zero = {0, 0, 0, 0};
  const size_t m = points.size();
  for (size_t i = 0; i < m; i += 4) {
    const int lanes = int(std::min<size_t>(4, m - i));
    uint32_t at[4];
    for (int s = 0; s < 4; ++s) at[s] = points[i + std::min(s, lanes - 1)];
    double* rec = kept + 4 * i;
    for (int s = 0; s < lanes; ++s) rec[4 * s] = 0;
    const V4 dx = SPECSTREAM_GATHER4(l.f[kQ0], at) - f.origin[0];
    const V4 dy = SPECSTREAM_GATHER4(l.f[kQ1], at) - f.origin[1];
    const V4 dz = SPECSTREAM_GATHER4(l.f[kQ2], at) - f.origin[2];
    const V4 u = (dx * f.axis_u[0] + dy * f.axis_u[1]) + dz * f.axis_u[2];
    const V4 v = (dx * f.axis_v[0] + dy * f.axis_v[1]) + dz * f.axis_v[2];
    const auto inside = u >= e.u0 && u <= e.u1 && v >= e.v0 && v <= e.v1;
    if (!(inside[0] | inside[1] | inside[2] | inside[3])) continue;
    V4 w;
    sample4(o.weight, u, v, w);
    w = inside ? (zero < w ? w : zero) : zero;  // std::max(0.0, w) inside the box, else 0
    const auto take = w > zero;
    if (!(take[0] | take[1] | take[2] | take[3])) continue;
    V4 h, dhdu, dhdv;
    sample4(o.height, u, v, h, dhdu, dhdv);
    V4 nrm[3];
    normal4(f, dhdu, dhdv, nrm);
    const V4 hx = SPECSTREAM_GATHER4(l.f[kH0], at), hy = SPECSTREAM_GATHER4(l.f[kH1], at),
             hz = SPECSTREAM_GATHER4(l.f[kH2], at);
    const auto flip = (nrm[0] * hx + nrm[1] * hy) + nrm[2] * hz < zero;
    for (int c = 0; c < 3; ++c) nrm[c] = flip ? -nrm[c] : nrm[c];
    for (int c = 0; c < 3; ++c) {
      const V4 p = ((f.origin[c] + u * f.axis_u[c]) + v * f.axis_v[c]) + h * f.axis_n[c];
      const V4 wp = w * p, wn = w * nrm[c];
      for (int s = 0; s < lanes; ++s)
        if (take[s]) {
          l.f[kP0 + c][at[s]] += wp[s];
          l.f[kN0 + c][at[s]] += wn[s];
        }
    }
    for (int s = 0; s < lanes; ++s)
      if (take[s]) {
        l.f[kWs][at[s]] += w[s];
        if (count[at[s]] < kMaxChecked) {
          ++count[at[s]];
          rec[4 * s] = w[s];
          for (int c = 0; c < 3; ++c) rec[4 * s + 1 + c] = nrm[c][s];
        }
      }
  }
}

__attribute__((always_inline)) inline void load4(const double* from, V4& v) {
  std::memcpy(&v, from, sizeof v);
}

// Every point's blended position and normal, and the first part of blend_point's conservative
// check: the distance from the home surface and the home patch's normal.
__attribute__((always_inline)) inline void finish_pass(const Lanes& l, size_t n, double far,
                                                       double cos_limit, const uint32_t* count,
                                                       std::span<BlendedPoint> out,
                                                       uint8_t* refit) {
  for (size_t k = 0; k < n; k += 4) {
    V4 ws, wh, pos[3], nrm[3], q[3], hn[3];
    load4(l.f[kWs] + k, ws);
    load4(l.f[kWh] + k, wh);
    for (int c = 0; c < 3; ++c) {
      load4(l.f[kP0 + c] + k, pos[c]);
      pos[c] = pos[c] / ws;
      load4(l.f[kN0 + c] + k, nrm[c]);
      load4(l.f[kQ0 + c] + k, q[c]);
      load4(l.f[kH0 + c] + k, hn[c]);
    }
    normalize4(nrm);
    const V4 dx = pos[0] - q[0], dy = pos[1] - q[1], dz = pos[2] - q[2];
    V4 dist;
    sqrt4((dx * dx + dy * dy) + dz * dz, dist);
    const auto home_apart = (hn[0] * nrm[0] + hn[1] * nrm[1]) + hn[2] * nrm[2] < cos_limit;
    const auto check = dist > far || (wh > 0.05 * ws && home_apart);
    const int lanes = int(std::min<size_t>(4, n - k));
    for (int s = 0; s < lanes; ++s) {
      BlendedPoint& b = out[k + s];
      b.position = Eigen::Vector3d(pos[0][s], pos[1][s], pos[2][s]);
      b.normal = Eigen::Vector3d(nrm[0][s], nrm[1][s], nrm[2][s]);
      b.refitted = false;
      b.patches = int(count[k + s]);
      refit[k + s] = check[s] != 0;
    }
  }
}

// What the vector passes read and write.
struct Passes {
  std::span<const Eigen::Vector3d> x;
  const PatchSurface* home;
  std::span<const PatchSurface* const> neighbours;
  const Cover* cover;
  Lanes l;
  uint32_t* count;
  double* kept;
  double far, cos_limit;
  std::span<BlendedPoint> out;
  uint8_t* refit;
};

__attribute__((always_inline)) inline void vector_passes(const Passes& p) {
  home_pass(*p.home, p.x, p.l);
  for (size_t q = 0; q < p.neighbours.size(); ++q)
    neighbour_pass(*p.neighbours[q], p.cover->of(q), p.l, p.count,
                   p.kept + 4 * size_t(p.cover->offsets[q]));
  finish_pass(p.l, p.x.size(), p.far, p.cos_limit, p.count, p.out, p.refit);
}

// AVX2 without FMA: the same operations as the baseline, so the same bits.
__attribute__((target("avx2"))) void vector_passes_avx2(const Passes& p) {
  vector_passes(p);
}

void vector_passes_baseline(const Passes& p) {
  vector_passes(p);
}

#undef SPECSTREAM_GATHER4

}  // namespace

void PatchBlender::blend(std::span<const Eigen::Vector3d> x, const PatchSurface& home,
                         std::span<const PatchSurface* const> neighbours, const Cover& cover,
                         const BlendParams& params, std::span<BlendedPoint> out, Isa isa) {
  const size_t n = x.size();
  if (n == 0) return;
  // The neighbours that cover each point, in ascending order (what blend_point is given).
  auto point_others = [&] {
    others_at_.assign(n + 1, 0);
    for (uint32_t k : cover.points) ++others_at_[k + 1];
    for (size_t k = 0; k < n; ++k) others_at_[k + 1] += others_at_[k];
    others_.resize(cover.points.size());
    count_.assign(others_at_.begin(), others_at_.end() - 1);  // (count_ as fill cursors)
    for (size_t q = 0; q < cover.neighbours(); ++q)
      for (uint32_t k : cover.of(q)) others_[count_[k]++] = neighbours[q];
  };
  auto others_of = [&](size_t k) {
    return std::span<const PatchSurface* const>(others_.data() + others_at_[k],
                                                others_.data() + others_at_[k + 1]);
  };
  bool vector = detail::sampleable(home);
  for (const PatchSurface* o : neighbours) vector = vector && detail::sampleable(*o);
  if (!vector) {
    point_others();
    for (size_t k = 0; k < n; ++k) out[k] = blend_point(x[k], home, others_of(k), params);
    return;
  }

  const size_t stride = (n + 3) / 4 * 4;
  lanes_.resize(kFields * stride);
  Passes p;
  p.x = x;
  p.home = &home;
  p.neighbours = neighbours;
  p.cover = &cover;
  for (int f = 0; f < kFields; ++f) p.l.f[f] = lanes_.data() + size_t(f) * stride;
  count_.assign(n, 1);  // the home patch
  p.count = count_.data();
  contribution_.resize(4 * cover.points.size());
  p.kept = contribution_.data();
  p.far = params.refit_distance * home.spacing;
  p.cos_limit = std::cos(params.refit_angle_degrees * M_PI / 180.0);
  p.out = out;
  refit_.resize(n);
  p.refit = refit_.data();
  if (isa == Isa::kAuto) isa = detail::stencil_avx2_available() ? Isa::kAvx2 : Isa::kBaseline;
  if (isa == Isa::kAvx2)
    vector_passes_avx2(p);
  else
    vector_passes_baseline(p);

  // The rest of the check: the normals of the neighbours' contributions blend_point keeps.
  const double* wsum = p.l.f[kWs];
  for (size_t q = 0; q < cover.neighbours(); ++q) {
    const std::span<const uint32_t> points = cover.of(q);
    const double* rec = contribution_.data() + 4 * size_t(cover.offsets[q]);
    // Without branches (which side a test falls on is close to a coin toss): a point's flag is
    // the OR of its tests, whatever their order, and a contribution not kept (weight 0) never
    // passes the weight test.
    for (size_t i = 0; i < points.size(); ++i, rec += 4) {
      const uint32_t k = points[i];
      const Eigen::Vector3d& b = out[k].normal;
      const double dot = (rec[1] * b[0] + rec[2] * b[1]) + rec[3] * b[2];  // Eigen's order
      refit_[k] |= uint8_t((rec[0] > 0.05 * wsum[k]) & (dot < p.cos_limit));
    }
  }
  bool any_refit = false;
  for (size_t k = 0; k < n; ++k) any_refit |= refit_[k] && out[k].patches > 1;
  if (!any_refit) return;

  // The refit: blend_point's tangent plane of the blended surface, from its stencil (on the
  // instruction set of the passes above, so that a test pinning one path tests it whole).
  point_others();
  const double d = std::max(home.spacing, 1e-12);
  for (size_t k = 0; k < n; ++k) {
    if (!refit_[k] || out[k].patches <= 1) continue;
    Eigen::Vector3d at[4];
    detail::blended_stencil(home, others_of(k), p.l.f[kU][k], p.l.f[kV][k], d, at, isa);
    Eigen::Vector3d nrm = (at[0] - at[1]).cross(at[2] - at[3]);
    if (nrm.squaredNorm() > 0) {
      nrm.normalize();
      if (nrm.dot(out[k].normal) < 0) nrm = -nrm;
      out[k].normal = nrm;
      out[k].refitted = true;
    }
  }
}

}  // namespace specstream::blend
