// The refit's vector stencil against its scalar reference: the same bits for every sample,
// on both instruction-set paths, over random frames, grids, weights and parameters (inside and
// outside the boxes and the grids' node hulls).
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <random>
#include <vector>

#include "blend/stencil.hpp"
#include "random_surfaces.hpp"

namespace specstream::blend {
namespace {

using detail::StencilPath;

bool same_bits(const Eigen::Vector3d a[4], const Eigen::Vector3d b[4]) {
  return std::memcmp(a, b, 4 * sizeof(Eigen::Vector3d)) == 0;
}

TEST(BlendedStencil, VectorPathsGiveTheReferenceBits) {
  std::vector<StencilPath> paths{StencilPath::kBaseline, StencilPath::kAuto};
  if (detail::stencil_avx2_available()) paths.push_back(StencilPath::kAvx2);
  std::mt19937 rng(20261223);
  std::uniform_int_distribution<int> count(0, 6);
  std::uniform_real_distribution<double> param(-1.6, 1.6), step(0.001, 0.3);
  size_t samples = 0, mixed = 0;
  for (int trial = 0; trial < 300; ++trial) {
    const PatchSurface home = random_surface(rng);
    std::vector<PatchSurface> neighbours(count(rng));
    for (auto& n : neighbours) n = random_surface(rng);
    std::vector<const PatchSurface*> others;
    for (const auto& n : neighbours) others.push_back(&n);
    for (int k = 0; k < 200; ++k) {
      const double u = param(rng), v = param(rng), d = step(rng);
      Eigen::Vector3d want[4], got[4];
      detail::blended_stencil_reference(home, others, u, v, d, want);
      for (StencilPath path : paths) {
        detail::blended_stencil(home, others, u, v, d, got, path);
        ASSERT_TRUE(same_bits(want, got))
            << "trial " << trial << " sample " << k << " path " << int(path) << ": ("
            << got[0].transpose() << ") against (" << want[0].transpose() << ")";
      }
      // Count stencils where a neighbour reached some samples but not all (the masked lanes).
      for (const PatchSurface* o : others) {
        int in = 0;
        const double su[4] = {u + d, u - d, u, u}, sv[4] = {v, v, v + d, v - d};
        for (int s = 0; s < 4; ++s) {
          const Eigen::Vector3d q =
              home.frame.to_world(su[s], sv[s], home.height.sample(su[s], sv[s]));
          const Eigen::Vector3d l = o->frame.to_local(q);
          in += o->extended.contains(l.x(), l.y());
        }
        mixed += in > 0 && in < 4;
      }
      ++samples;
    }
  }
  EXPECT_EQ(samples, 60000u);
  // The random parameters must exercise partial coverage, or the masks go untested.
  EXPECT_GT(mixed, 1000u);
}

TEST(BlendedStencil, StaysFiniteAndExactOnFlatOverlappingPatches) {
  // Two coplanar flat patches with constant weights: every blended sample lies on the plane
  // z = 0.1 at the sample's own (u, v), whatever the weights.
  const PatchSurface a = flat_surface(0.1f, 0.5f), b = flat_surface(0.1f, 0.5f);
  const PatchSurface* others[] = {&b};
  Eigen::Vector3d p[4];
  detail::blended_stencil(a, others, 0.25, -0.5, 0.125, p);
  const Eigen::Vector3d want[4] = {
      {0.375, -0.5, 0.1}, {0.125, -0.5, 0.1}, {0.25, -0.375, 0.1}, {0.25, -0.625, 0.1}};
  for (int s = 0; s < 4; ++s) EXPECT_LT((p[s] - want[s]).norm(), 1e-7) << s;
}

TEST(BlendedStencil, OneNodeGridsTakeTheScalarForm) {
  std::mt19937 rng(7);
  PatchSurface home = random_surface(rng), other = random_surface(rng);
  other.height.set_geometry(other.extended, {1, 5});
  for (float& h : other.height.h) h = 0.05f;
  const PatchSurface* others[] = {&other};
  for (int k = 0; k < 100; ++k) {
    Eigen::Vector3d want[4], got[4];
    const double u = 0.01 * k - 0.5, v = 0.3 - 0.005 * k;
    detail::blended_stencil_reference(home, others, u, v, 0.05, want);
    detail::blended_stencil(home, others, u, v, 0.05, got);
    ASSERT_TRUE(same_bits(want, got)) << k;
  }
}

}  // namespace
}  // namespace specstream::blend
