// The blending function's row pass taken run by run of covered cells (prefix sums of the
// kernel) against tap by tap: the same bits for every cell, over random interiors with holes,
// overlaps, spacings and grid sizes, including kernels too narrow for the exact sums (which
// must take the tap-by-tap form themselves).
#include <gtest/gtest.h>

#include <cstring>
#include <random>
#include <vector>

#include "specstream/blend/blend.hpp"

namespace specstream::blend {
namespace {

TEST(BlendWeightBuilder, RunSumsGiveTheTapByTapBits) {
  std::mt19937 rng(20261224);
  std::uniform_real_distribution<double> side(0.5, 3.0), frac(0.0, 1.0), overlap(0.05, 0.5);
  std::uniform_int_distribution<int> points(0, 3000), grid(2, 200);
  BlendWeightBuilder by_runs, by_taps;
  by_taps.use_prefix_sums(false);
  size_t cells = 0, differing = 0, partial_rows = 0;
  for (int trial = 0; trial < 300; ++trial) {
    const double w = side(rng), h = side(rng);
    const sda::Rect2 interior{0, 0, w, h};
    const double ov = overlap(rng);
    const sda::Rect2 extended{-ov * w, -ov * h, w + ov * w, h + ov * h};
    // Samples in a few blobs, so that the mask has covered regions, holes and edges.
    std::vector<Eigen::Vector2d> uv;
    const int n = points(rng);
    const double cu = frac(rng) * w, cv = frac(rng) * h, r = 0.2 + frac(rng);
    for (int k = 0; k < n; ++k) {
      Eigen::Vector2d p(frac(rng) * w, frac(rng) * h);
      if ((k % 3 != 0) && (p - Eigen::Vector2d(cu, cv)).norm() > r * std::min(w, h)) continue;
      uv.push_back(p);
    }
    // Spacings from far below to above a cell (narrow and wide kernels both).
    const double spacing = std::pow(10.0, -3.0 + 2.5 * frac(rng)) * std::max(w, h);
    const sda::GridSize min_size{grid(rng), grid(rng)};
    sda::HeightGrid a, b;
    by_runs.build(uv, interior, extended, ov, spacing, min_size, a);
    by_taps.build(uv, interior, extended, ov, spacing, min_size, b);
    ASSERT_EQ(a.nu, b.nu);
    ASSERT_EQ(a.nv, b.nv);
    for (size_t c = 0; c < a.h.size(); ++c) {
      ++cells;
      if (std::memcmp(&a.h[c], &b.h[c], sizeof(float)) != 0) ++differing;
    }
    for (float v : a.h)
      if (v > 0.f && v < 0.99f) {
        ++partial_rows;
        break;
      }
  }
  EXPECT_EQ(differing, 0u) << "of " << cells << " cells";
  EXPECT_GT(cells, 1000000u);
  EXPECT_GT(partial_rows, 200u);  // most trials have cells between covered and empty
}

}  // namespace
}  // namespace specstream::blend
