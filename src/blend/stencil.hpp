// The refit's stencil: the blended surface at four parameters around a point of the home patch,
// (u + d, v), (u - d, v), (u, v + d), (u, v - d), positions only.
//
// blended_stencil computes the four samples at once in vector registers (AVX2 where the CPU has
// it, else the baseline's SSE2); blended_stencil_reference is the plain scalar form, one sample
// at a time.
// Both make the same IEEE operations in the same order for every sample, and neither may use
// fused multiply-adds, so they give the same bits on every machine: the tests hold them to it.
#pragma once

#include <Eigen/Core>
#include <span>

#include "specstream/blend/blend.hpp"

namespace specstream::blend::detail {

// (The patch blender's choice of instruction set, which it hands on to its refits.)
using StencilPath = PatchBlender::Isa;
bool stencil_avx2_available();

// (kAvx2 requires stencil_avx2_available().)
void blended_stencil(const PatchSurface& home, std::span<const PatchSurface* const> others,
                     double u, double v, double d, Eigen::Vector3d out[4],
                     StencilPath path = StencilPath::kAuto);

void blended_stencil_reference(const PatchSurface& home,
                               std::span<const PatchSurface* const> others, double u, double v,
                               double d, Eigen::Vector3d out[4]);

}  // namespace specstream::blend::detail
