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
#include <utility>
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
  // The row pass takes a cell's sum run by run of covered cells where the sums are exact (the
  // same bits); off, tap by tap everywhere (the tests compare the two).
  void use_prefix_sums(bool on) { prefix_sums_ = on; }

 private:
  bool prefix_sums_ = true;
  std::vector<float> mask_, tmp_;
  std::vector<double> acc_;
  std::vector<uint32_t> ones_;    // per mask row: prefix counts of covered cells
  std::vector<uint8_t> partial_;  // per cell of a row: its window is neither all 0 nor all 1
  std::vector<double> cumulative_;         // the row kernel's prefix sums (exact)
  std::vector<std::pair<int, int>> runs_;  // a mask row's runs of covered cells [a, b)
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

// Which neighbours of a patch cover which of its points: for neighbour q, the ascending
// indices of the points its extended domain holds, points[offsets[q]] .. points[offsets[q + 1]].
struct Cover {
  std::vector<uint32_t> offsets{0};
  std::vector<uint32_t> points;

  void clear() {
    offsets.assign(1, 0);
    points.clear();
  }
  // Closes the list of the next neighbour (its points were appended to `points`).
  void end_neighbour() { offsets.push_back(uint32_t(points.size())); }
  size_t neighbours() const { return offsets.size() - 1; }
  std::span<const uint32_t> of(size_t q) const {
    return {points.data() + offsets[q], points.data() + offsets[q + 1]};
  }
};

// Blends every point of one home patch at once: for each point, bit for bit what blend_point
// gives with the neighbours that cover it, in ascending order. The home surface is evaluated
// over all the points, then each neighbour's surface over all the points it covers, four
// points to a vector (one patch's frame and grids stay at hand across its points, and the
// dependent chains of four points run side by side). Scratch is reused across calls.
class PatchBlender {
 public:
  // The instruction set of the vector passes (kAuto: AVX2 where the CPU has it, else SSE2);
  // every choice gives the same bits, and the tests pin each to show it.
  enum class Isa { kAuto, kBaseline, kAvx2 };

  // x[k]: the k-th point's original position; cover: the points of x each of `neighbours`
  // covers; out[k]: the k-th point blended (out.size() == x.size()).
  void blend(std::span<const Eigen::Vector3d> x, const PatchSurface& home,
             std::span<const PatchSurface* const> neighbours, const Cover& cover,
             const BlendParams& params, std::span<BlendedPoint> out, Isa isa = Isa::kAuto);

 private:
  std::vector<double> lanes_;                // per point: the fields of the passes, one array each
  std::vector<double> contribution_;         // per covered point of a neighbour: weight and normal
  std::vector<uint32_t> count_;              // per point: contributions blend_point would keep
  std::vector<uint8_t> refit_;               // per point: the conservative check asks for a refit
  std::vector<uint32_t> others_at_;          // per point: offsets into others_
  std::vector<const PatchSurface*> others_;  // per point: the neighbours that cover it
};

}  // namespace specstream::blend
