// The patch blender against blend_point: the same bits for every point (position, normal, the
// refit flag and the patch count), on both instruction-set paths, over random patches, random
// covering sets and point counts that do not fill the last vector.
#include <gtest/gtest.h>

#include <cstring>
#include <random>
#include <vector>

#include "blend/stencil.hpp"
#include "random_surfaces.hpp"
#include "specstream/blend/blend.hpp"

namespace specstream::blend {
namespace {

using Isa = PatchBlender::Isa;

std::vector<Isa> all_paths() {
  std::vector<Isa> paths{Isa::kBaseline, Isa::kAuto};
  if (detail::stencil_avx2_available()) paths.push_back(Isa::kAvx2);
  return paths;
}

bool same_bits(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  return std::memcmp(&a, &b, sizeof a) == 0;
}

struct Case {
  PatchSurface home;
  std::vector<PatchSurface> neighbours;
  std::vector<Eigen::Vector3d> x;
  Cover cover;
};

// Points around the home patch (inside and outside its boxes, off its surface), each neighbour
// covering each point with probability `p_cover`.
Case random_case(std::mt19937& rng, int neighbours, size_t points, double p_cover) {
  Case c;
  c.home = random_surface(rng);
  c.neighbours.resize(neighbours);
  for (auto& n : c.neighbours) n = random_surface(rng);
  std::uniform_real_distribution<double> param(-1.6, 1.6), height(-0.3, 0.3);
  for (size_t k = 0; k < points; ++k)
    c.x.push_back(c.home.frame.to_world(param(rng), param(rng), height(rng)));
  std::bernoulli_distribution covers(p_cover);
  c.cover.clear();
  for (int q = 0; q < neighbours; ++q) {
    for (uint32_t k = 0; k < points; ++k)
      if (covers(rng)) c.cover.points.push_back(k);
    c.cover.end_neighbour();
  }
  return c;
}

struct Tally {
  size_t points = 0, refitted = 0, several = 0, capped = 0;
};

// Every point of the case on every path, against blend_point with the point's covering
// neighbours in ascending order.
void expect_blend_point_bits(const Case& c, const BlendParams& params, Tally& tally) {
  std::vector<const PatchSurface*> all;
  for (const auto& n : c.neighbours) all.push_back(&n);
  std::vector<BlendedPoint> want(c.x.size());
  for (size_t k = 0; k < c.x.size(); ++k) {
    std::vector<const PatchSurface*> others;
    for (size_t q = 0; q < c.neighbours.size(); ++q) {
      const auto of = c.cover.of(q);
      if (std::binary_search(of.begin(), of.end(), uint32_t(k))) others.push_back(all[q]);
    }
    want[k] = blend_point(c.x[k], c.home, others, params);
    ++tally.points;
    tally.refitted += want[k].refitted;
    tally.several += want[k].patches > 1;
    tally.capped += want[k].patches == 32;
  }
  PatchBlender blender;
  for (Isa isa : all_paths()) {
    std::vector<BlendedPoint> got(c.x.size());
    blender.blend(c.x, c.home, all, c.cover, params, got, isa);
    for (size_t k = 0; k < c.x.size(); ++k) {
      ASSERT_TRUE(same_bits(got[k].position, want[k].position))
          << "point " << k << " path " << int(isa) << ": " << got[k].position.transpose()
          << " against " << want[k].position.transpose();
      ASSERT_TRUE(same_bits(got[k].normal, want[k].normal))
          << "point " << k << " path " << int(isa) << ": " << got[k].normal.transpose()
          << " against " << want[k].normal.transpose();
      ASSERT_EQ(got[k].refitted, want[k].refitted) << "point " << k << " path " << int(isa);
      ASSERT_EQ(got[k].patches, want[k].patches) << "point " << k << " path " << int(isa);
    }
  }
}

TEST(PatchBlender, GivesBlendPointsBitsAtEveryPoint) {
  std::mt19937 rng(20261224);
  std::uniform_int_distribution<int> neighbours(0, 8), points(0, 203);
  std::uniform_real_distribution<double> distance(0.1, 3.0), angle(5.0, 60.0);
  Tally tally;
  for (int trial = 0; trial < 200; ++trial) {
    const Case c = random_case(rng, neighbours(rng), size_t(points(rng)), 0.7);
    BlendParams params;
    params.refit_distance = distance(rng);
    params.refit_angle_degrees = angle(rng);
    SCOPED_TRACE(testing::Message() << "trial " << trial);
    expect_blend_point_bits(c, params, tally);
    if (HasFatalFailure()) return;
  }
  // The random cases must reach both sides of the check and the neighbours' contributions.
  EXPECT_GT(tally.points, 15000u);
  EXPECT_GT(tally.refitted, tally.points / 10);
  EXPECT_LT(tally.refitted, tally.points * 9 / 10);
  EXPECT_GT(tally.several, tally.points / 4);
}

TEST(PatchBlender, ChecksOnlyTheContributionsBlendPointKeeps) {
  // Forty neighbours over every point: blend_point keeps 32 contributions for its check (the
  // home's and 31 others), so the later neighbours' normals must not reach the check.
  std::mt19937 rng(31);
  Tally tally;
  for (int trial = 0; trial < 4; ++trial) {
    const Case c = random_case(rng, 40, 97, 1.0);
    SCOPED_TRACE(testing::Message() << "trial " << trial);
    expect_blend_point_bits(c, BlendParams{}, tally);
    if (HasFatalFailure()) return;
  }
  EXPECT_GT(tally.capped, 0u);
}

TEST(PatchBlender, OneNodeGridsTakeTheScalarForm) {
  std::mt19937 rng(7);
  Case c = random_case(rng, 2, 50, 0.8);
  c.neighbours[1].height.set_geometry(c.neighbours[1].extended, {1, 5});
  for (float& h : c.neighbours[1].height.h) h = 0.05f;
  Tally tally;
  expect_blend_point_bits(c, BlendParams{}, tally);
  EXPECT_EQ(tally.points, 50u);
}

TEST(PatchBlender, BlendsFlatCoplanarPatchesOntoTheirPlane) {
  // Two coplanar flat patches with constant weights: every point lands on z = 0.1 above its
  // own (u, v), with the plane's normal and no refit.
  const PatchSurface a = flat_surface(0.1f, 0.5f), b = flat_surface(0.1f, 0.5f);
  const std::vector<Eigen::Vector3d> x = {{0.25, -0.5, 0.3}, {-0.9, 0.7, -0.2}, {0, 0, 0}};
  Cover cover;
  cover.points = {0, 2};
  cover.end_neighbour();
  const PatchSurface* others[] = {&b};
  std::vector<BlendedPoint> out(x.size());
  PatchBlender().blend(x, a, others, cover, BlendParams{}, out);
  for (size_t k = 0; k < x.size(); ++k) {
    EXPECT_NEAR(out[k].position.x(), x[k].x(), 1e-12) << k;
    EXPECT_NEAR(out[k].position.y(), x[k].y(), 1e-12) << k;
    EXPECT_NEAR(out[k].position.z(), 0.1, 1e-7) << k;
    EXPECT_NEAR(out[k].normal.z(), 1.0, 1e-12) << k;
    EXPECT_FALSE(out[k].refitted) << k;
  }
  EXPECT_EQ(out[0].patches, 2);
  EXPECT_EQ(out[1].patches, 1);
  EXPECT_EQ(out[2].patches, 2);
}

}  // namespace
}  // namespace specstream::blend
