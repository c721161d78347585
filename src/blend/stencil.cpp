#include "stencil.hpp"

#include "lanes.hpp"

#include <algorithm>
#include <cstdint>

namespace specstream::blend::detail {
namespace {

// One patch's surface point and weight only (no slopes, no normal): what the stencil needs.
// The position is computed exactly as blend.cpp's evaluate computes it.
struct PositionContribution {
  Eigen::Vector3d position;
  double weight;
};

inline PositionContribution evaluate_position(const PatchSurface& s, const Eigen::Vector3d& q) {
  const Eigen::Vector3d uvh = s.frame.to_local(q);
  PositionContribution c;
  c.weight = s.extended.contains(uvh.x(), uvh.y())
                 ? std::max(0.0, s.weight.sample(uvh.x(), uvh.y()))
                 : 0.0;
  if (c.weight > 0)
    c.position = s.frame.to_world(uvh.x(), uvh.y(), s.height.sample(uvh.x(), uvh.y()));
  return c;
}

// The four samples at once. Frame products are written out in Eigen's order: a dot product
// is (x0 y0 + x1 y1) + x2 y2, and to_world is ((origin + u a_u) + v a_v) + h a_n. Inlined into
// one function per instruction set below, each lowering the vectors to its own width.
__attribute__((always_inline)) inline void stencil4(const PatchSurface& home,
                                                    std::span<const PatchSurface* const> others,
                                                    double u, double v, double d,
                                                    double out[4][3]) {
  const V4 zero = {0, 0, 0, 0};
  const V4 su = V4{u + d, u - d, u, u}, sv = V4{v, v, v + d, v - d};
  V4 q[3], sum[3], wsum;
  {
    const sda::PatchFrame& f = home.frame;
    V4 h;
    sample4(home.height, su, sv, h);
    for (int c = 0; c < 3; ++c)
      q[c] = ((f.origin[c] + su * f.axis_u[c]) + sv * f.axis_v[c]) + h * f.axis_n[c];
    V4 w;
    sample4(home.weight, su, sv, w);
    const V4 floor = zero + 1e-6;
    w = floor < w ? w : floor;  // std::max(1e-6, w)
    for (int c = 0; c < 3; ++c) sum[c] = w * q[c];
    wsum = w;
  }
  for (const PatchSurface* o : others) {
    const sda::PatchFrame& f = o->frame;
    const V4 dx = q[0] - f.origin[0], dy = q[1] - f.origin[1], dz = q[2] - f.origin[2];
    const V4 lu = (dx * f.axis_u[0] + dy * f.axis_u[1]) + dz * f.axis_u[2];
    const V4 lv = (dx * f.axis_v[0] + dy * f.axis_v[1]) + dz * f.axis_v[2];
    const sda::Rect2& e = o->extended;
    const auto inside = lu >= e.u0 && lu <= e.u1 && lv >= e.v0 && lv <= e.v1;
    if (!(inside[0] | inside[1] | inside[2] | inside[3])) continue;
    V4 w;
    sample4(o->weight, lu, lv, w);
    w = inside ? (zero < w ? w : zero) : zero;  // std::max(0.0, w) inside the box, else 0
    const auto take = w > zero;
    if (!(take[0] | take[1] | take[2] | take[3])) continue;
    V4 h;
    sample4(o->height, lu, lv, h);
    for (int c = 0; c < 3; ++c) {
      const V4 p = ((f.origin[c] + lu * f.axis_u[c]) + lv * f.axis_v[c]) + h * f.axis_n[c];
      // A blend, not an add of zero: -0 + +0 would give +0.
      sum[c] = take ? sum[c] + w * p : sum[c];
    }
    wsum = take ? wsum + w : wsum;
  }
  for (int s = 0; s < 4; ++s)
    for (int c = 0; c < 3; ++c) out[s][c] = sum[c][s] / wsum[s];
}

// AVX2 without FMA: the same operations as the baseline, so the same bits.
__attribute__((target("avx2"))) void stencil4_avx2(const PatchSurface& home,
                                                   std::span<const PatchSurface* const> others,
                                                   double u, double v, double d, double out[4][3]) {
  stencil4(home, others, u, v, d, out);
}

void stencil4_baseline(const PatchSurface& home, std::span<const PatchSurface* const> others,
                       double u, double v, double d, double out[4][3]) {
  stencil4(home, others, u, v, d, out);
}

}  // namespace

void blended_stencil_reference(const PatchSurface& home,
                               std::span<const PatchSurface* const> others, double u, double v,
                               double d, Eigen::Vector3d out[4]) {
  const double su[4] = {u + d, u - d, u, u};
  const double sv[4] = {v, v, v + d, v - d};
  Eigen::Vector3d q[4], sum[4];
  double wsum[4];
  for (int s = 0; s < 4; ++s) {
    const double h = home.height.sample(su[s], sv[s]);
    q[s] = home.frame.to_world(su[s], sv[s], h);
    const double w_home = std::max(1e-6, home.weight.sample(su[s], sv[s]));
    sum[s] = w_home * q[s];
    wsum[s] = w_home;
  }
  for (const PatchSurface* o : others)
    for (int s = 0; s < 4; ++s) {
      PositionContribution c = evaluate_position(*o, q[s]);
      if (c.weight <= 0) continue;
      sum[s] += c.weight * c.position;
      wsum[s] += c.weight;
    }
  for (int s = 0; s < 4; ++s) out[s] = sum[s] / wsum[s];
}

bool stencil_avx2_available() {
  static const bool available = __builtin_cpu_supports("avx2");
  return available;
}

void blended_stencil(const PatchSurface& home, std::span<const PatchSurface* const> others,
                     double u, double v, double d, Eigen::Vector3d out[4], StencilPath path) {
  // Grids of one node on a side (which sample() allows) take the scalar form.
  bool vector = sampleable(home);
  for (const PatchSurface* o : others) vector = vector && sampleable(*o);
  if (!vector) return blended_stencil_reference(home, others, u, v, d, out);
  if (path == StencilPath::kAuto)
    path = stencil_avx2_available() ? StencilPath::kAvx2 : StencilPath::kBaseline;
  double p[4][3];
  if (path == StencilPath::kAvx2)
    stencil4_avx2(home, others, u, v, d, p);
  else
    stencil4_baseline(home, others, u, v, d, p);
  for (int s = 0; s < 4; ++s) out[s] = Eigen::Vector3d(p[s][0], p[s][1], p[s][2]);
}

}  // namespace specstream::blend::detail
