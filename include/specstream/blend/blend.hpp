// Reconstruction: blending overlapping filtered patches back into one surface.
//
// Every point has one home patch. Its output position is the convex combination of the
// filtered surfaces of the home patch and of every neighbour whose extended domain (overlap)
// covers the point, weighted by each patch's blending function (the gather form: a patch's
// output depends only on its own and its neighbours' surfaces, so patches run in parallel and
// write disjoint outputs).
//
// The blending function of a patch is made once per layout from its interior samples: they are
// splatted onto a grid aligned with the patch's SDA grid, the splat is convolved with a Gaussian
// whose width matches the overlap, and a taper takes it exactly to zero at the rim of the
// extended domain. Normals are blended like positions; where a conservative check says the
// blend bent the surface (the blended point moved far from the home surface, or the patches'
// normals disagree), the normal is refitted as the tangent plane of the blended surface itself.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <span>
#include <vector>

#include "specstream/sda/sda.hpp"

namespace specstream::blend {

// What reconstruction needs from one patch.
struct PatchSurface {
  sda::PatchFrame frame;
  sda::Rect2 interior;      // box of the interior samples in (u, v)
  sda::Rect2 extended;      // interior grown by the overlap; the height and weight grids cover it
  sda::HeightGrid height;   // the (filtered) height field
  sda::HeightGrid weight;   // the blending function, zero on the rim of `extended`
  double spacing = 0;       // mean point spacing of the patch (model units)
};

// Blending function of a patch. `interior_uv` are its interior samples in its frame;
// `overlap` the fraction the extended box was grown by; `spacing` the mean point spacing.
// The weight grid has at least `min_size` cells per side and enough cells that the overlap
// spans four of them. Scratch is reused across calls.
class BlendWeightBuilder {
 public:
  void build(std::span<const Eigen::Vector2d> interior_uv, const sda::Rect2& interior,
             const sda::Rect2& extended, double overlap, double spacing, sda::GridSize min_size,
             sda::HeightGrid& weight);

 private:
  std::vector<float> mask_, tmp_;
  std::vector<double> acc_;
  std::vector<uint32_t> ones_;    // per mask row: prefix counts of covered cells
  std::vector<uint8_t> partial_;  // per cell of a row: its window is neither all 0 nor all 1
  std::vector<float> kernel_u_, kernel_v_;
};

struct BlendParams {
  // Refit the normal when the blended point lies farther than this many spacings from the
  // home patch's own surface ...
  double refit_distance = 0.5;
  // ... or when a contributing patch's normal differs from the blended one by more than this.
  double refit_angle_degrees = 25;
};

struct BlendedPoint {
  Eigen::Vector3d position;
  Eigen::Vector3d normal;
  bool refitted = false;
  int patches = 1;  // how many patches contributed
};

// Blends a point whose original position is `x` (world) and whose home patch is `home` with
// the patches in `others` that cover it. Normals are oriented like `home`'s base-plane normal.
BlendedPoint blend_point(const Eigen::Vector3d& x, const PatchSurface& home,
                         std::span<const PatchSurface* const> others, const BlendParams& params);

}  // namespace specstream::blend
