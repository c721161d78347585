// Four lanes of doubles for the blend's vector kernels (the refit stencil, the patch blender):
// GCC's vector extensions, lowered to the width of the function they are inlined into (AVX2
// or the baseline's SSE2). Each lane makes the same IEEE operations, in the same order, as the
// scalar HeightGrid::sample, so a lane gives the scalar bits (no fused multiply-adds: neither
// target has them).
#pragma once

#include <cstddef>
#include <cstdint>

#include "specstream/blend/blend.hpp"
#include "specstream/sda/sda.hpp"

namespace specstream::blend::detail {

typedef double V4 __attribute__((vector_size(32)));
typedef int32_t V4i __attribute__((vector_size(16)));

// HeightGrid::locate and the four surrounding node values, per lane. Requires nu, nv >= 2
// (then i + 1 and j + 1 are always nodes). (Vectors pass by reference: by value, 32-byte
// vectors would need AVX in the baseline function's ABI.)
struct Cell4 {
  V4 fx, fy, h00, h10, h01, h11;
};

__attribute__((always_inline)) inline void locate4(const sda::HeightGrid& g, const V4& u,
                                                   const V4& v, Cell4& c) {
  const V4 zero = {0, 0, 0, 0};
  V4 x = (u - g.u0) * g.inv_du - 0.5;
  x = x > zero ? x : zero;  // also catches NaN
  const V4 xmax = zero + double(g.nu - 1);
  x = x > xmax ? xmax : x;
  V4 y = (v - g.v0) * g.inv_dv - 0.5;
  y = y > zero ? y : zero;
  const V4 ymax = zero + double(g.nv - 1);
  y = y > ymax ? ymax : y;
  V4i i = __builtin_convertvector(x, V4i), j = __builtin_convertvector(y, V4i);
  const V4i ilim = V4i{0, 0, 0, 0} + (g.nu - 2), jlim = V4i{0, 0, 0, 0} + (g.nv - 2);
  i = i < ilim ? i : ilim;
  j = j < jlim ? j : jlim;
  c.fx = x - __builtin_convertvector(i, V4);
  c.fy = y - __builtin_convertvector(j, V4);
  const float* h = g.h.data();
  for (int s = 0; s < 4; ++s) {
    const float* n = h + size_t(j[s]) * g.nu + i[s];
    c.h00[s] = n[0];
    c.h10[s] = n[1];
    c.h01[s] = n[g.nu];
    c.h11[s] = n[g.nu + 1];
  }
}

// HeightGrid::sample without slopes.
__attribute__((always_inline)) inline void sample4(const sda::HeightGrid& g, const V4& u,
                                                   const V4& v, V4& out) {
  Cell4 c;
  locate4(g, u, v, c);
  const V4 a = c.h00 + c.fx * (c.h10 - c.h00);
  const V4 b = c.h01 + c.fx * (c.h11 - c.h01);
  out = a + c.fy * (b - a);
}

// HeightGrid::sample with slopes.
__attribute__((always_inline)) inline void sample4(const sda::HeightGrid& g, const V4& u,
                                                   const V4& v, V4& out, V4& dhdu, V4& dhdv) {
  Cell4 c;
  locate4(g, u, v, c);
  const V4 a = c.h00 + c.fx * (c.h10 - c.h00);
  const V4 b = c.h01 + c.fx * (c.h11 - c.h01);
  dhdu = ((1 - c.fy) * (c.h10 - c.h00) + c.fy * (c.h11 - c.h01)) * g.inv_du;
  dhdv = (b - a) * g.inv_dv;
  out = a + c.fy * (b - a);
}

// Whether the vector kernels can sample a patch's grids: grids of one node on a side (which
// HeightGrid::sample allows) take the scalar forms.
inline bool sampleable(const PatchSurface& s) {
  return s.height.nu >= 2 && s.height.nv >= 2 && s.weight.nu >= 2 && s.weight.nv >= 2;
}

}  // namespace specstream::blend::detail
