// Patch layout: neighbours against brute force, cone and cap conditions, partition,
// determinism across thread counts, and adaptivity to curvature.
#include <gtest/gtest.h>

#include <tbb/task_arena.h>

#include <Eigen/Dense>
#include <chrono>
#include <ctime>
#include <cstring>
#include <set>

#include "layout/samplers.hpp"
#include "specstream/core/error.hpp"
#include "specstream/layout/layout.hpp"

using namespace specstream;
using namespace specstream::layout;

namespace {

Eigen::Vector3d pos(const Point& q) { return {q.p[0], q.p[1], q.p[2]}; }
Eigen::Vector3d nrm(const Point& q) { return Eigen::Vector3d(q.n[0], q.n[1], q.n[2]).normalized(); }

void check_layout(const PatchLayout& L, std::span<const Point> pts, const LayoutParams& p) {
  const size_t n = pts.size();
  ASSERT_EQ(L.home_patch.size(), n);
  std::vector<int> seen(n, 0);
  for (uint32_t pid = 0; pid < L.patches.size(); ++pid) {
    const Patch& P = L.patches[pid];
    ASSERT_FALSE(P.points.empty());
    ASSERT_TRUE(std::is_sorted(P.points.begin(), P.points.end()));
    ASSERT_TRUE(std::is_sorted(P.neighbours.begin(), P.neighbours.end()));
    if (p.max_patch_points) {
      ASSERT_LE(P.points.size(), p.max_patch_points);
    }
    if (p.max_patch_extent > 0) {
      ASSERT_LE(P.box.diagonal(), p.max_patch_extent + 1e-12);
    }
    ASSERT_LE(P.cone.aperture(), p.max_aperture + 1e-9);
    // The cone holds every normal (checked directly, not through the miniball).
    for (uint32_t i : P.points) {
      ASSERT_EQ(L.home_patch[i], pid);
      ++seen[i];
      ASSERT_LE(std::acos(std::clamp(P.cone.axis.dot(nrm(pts[i])), -1.0, 1.0)),
                P.cone.half_angle + 1e-9);
    }
    for (uint32_t q : P.neighbours) {
      ASSERT_NE(q, pid);
      ASSERT_TRUE(std::binary_search(L.patches[q].neighbours.begin(),
                                     L.patches[q].neighbours.end(), pid));
    }
    if (pid > 0) {
      ASSERT_LT(L.patches[pid - 1].leaves.front(), P.leaves.front());
    }
  }
  for (size_t i = 0; i < n; ++i) ASSERT_EQ(seen[i], 1) << "point " << i;
}

bool same_layout(const PatchLayout& a, const PatchLayout& b) {
  if (a.patches.size() != b.patches.size() || a.home_patch != b.home_patch ||
      a.leaf_neighbours != b.leaf_neighbours || a.bsp.order != b.bsp.order)
    return false;
  for (size_t i = 0; i < a.patches.size(); ++i) {
    const Patch &x = a.patches[i], &y = b.patches[i];
    if (x.points != y.points || x.neighbours != y.neighbours || x.leaves != y.leaves ||
        x.cone.half_angle != y.cone.half_angle || x.cone.axis != y.cone.axis ||
        x.centroid != y.centroid)
      return false;
  }
  return true;
}

}  // namespace

TEST(Layout, LeafNeighboursMatchBruteForce) {
  for (int surface = 0; surface < 2; ++surface) {
    const size_t n = 4000;
    const auto pts = surface == 0 ? samplers::sample_sphere(n, 1.0, 21)
                                  : samplers::sample_flat_and_bumpy(n, 22);
    LayoutParams p;
    p.leaf_max = 40;
    const PatchLayout L = build_layout(pts, p);
    const size_t nl = L.leaves.size();
    const double area = surface == 0 ? 4 * M_PI : 2.0;
    const double spacing = std::sqrt(area / double(n));
    // Brute force: closest point distance between every pair of leaves.
    std::vector<uint32_t> leaf_of(n);
    for (uint32_t l = 0; l < nl; ++l)
      for (uint32_t k = L.leaves[l].begin; k < L.leaves[l].end; ++k) leaf_of[L.bsp.order[k]] = l;
    std::vector<double> dmin(nl * nl, std::numeric_limits<double>::infinity());
    for (size_t i = 0; i < n; ++i)
      for (size_t j = i + 1; j < n; ++j) {
        const uint32_t a = leaf_of[i], b = leaf_of[j];
        if (a == b) continue;
        const double d = (pos(pts[i]) - pos(pts[j])).norm();
        double& m = dmin[std::min(a, b) * nl + std::max(a, b)];
        m = std::min(m, d);
      }
    auto is_nb = [&](uint32_t a, uint32_t b) {
      return std::binary_search(L.leaf_neighbours.begin() + L.leaf_neighbour_offsets[a],
                                L.leaf_neighbours.begin() + L.leaf_neighbour_offsets[a + 1], b);
    };
    size_t close = 0, missed = 0, reported = 0;
    double worst_reported = 0;
    for (uint32_t a = 0; a < nl; ++a)
      for (uint32_t b = a + 1; b < nl; ++b) {
        const double d = dmin[a * nl + b];
        if (d <= 2 * spacing) {
          ++close;
          if (!is_nb(a, b)) ++missed;
        }
        if (is_nb(a, b)) {
          ++reported;
          EXPECT_TRUE(is_nb(b, a));
          worst_reported = std::max(worst_reported, d);
        }
      }
    EXPECT_EQ(missed, 0u) << "of " << close << " close pairs, surface " << surface;
    // No far-apart pairs. On the sphere the spacing is exact; on the bumpy surface the samples
    // are uniform in (x, y), so the 3D spacing on the slopes is up to sqrt(5) times larger and
    // the bounds are looser.
    EXPECT_LE(worst_reported, (surface == 0 ? 5 : 8) * spacing) << "surface " << surface;
    EXPECT_LE(reported, close * (surface == 0 ? 3 : 4) / 2 + 10);
    std::printf("surface %d: %zu leaves, %zu close pairs, %zu reported, worst %.2f spacings\n",
                surface, nl, close, reported, worst_reported / spacing);
  }
}

TEST(Layout, SphereConditionsAndPartition) {
  const auto pts = samplers::sample_sphere(30000, 1.0, 5);
  LayoutParams p;
  const PatchLayout L = build_layout(pts, p);
  check_layout(L, pts, p);
  EXPECT_EQ(L.stats.patches, L.patches.size());
  EXPECT_EQ(L.stats.merges + L.patches.size(), L.leaves.size());
  // A sphere needs at least 6 patches of aperture <= 90 degrees... and merging must have done
  // real work: far fewer patches than leaves.
  EXPECT_GE(L.patches.size(), 6u);
  EXPECT_LT(L.patches.size() * 10, L.leaves.size());
  // Leaf sizes from median splits of <= 100 points.
  for (const auto& lp : L.leaves) EXPECT_LE(lp.end - lp.begin, p.leaf_max);
  std::printf("sphere 30k: %u leaves, %zu patches, %u merges\n", L.stats.leaf_patches,
              L.patches.size(), L.stats.merges);
}

TEST(Layout, CapsAreRespected) {
  const auto pts = samplers::sample_flat_and_bumpy(20000, 6);
  LayoutParams p;
  p.max_patch_points = 600;
  p.max_aperture = M_PI / 3;
  PatchLayout L = build_layout(pts, p);
  check_layout(L, pts, p);
  LayoutParams q;
  q.max_patch_extent = 0.3;
  L = build_layout(pts, q);
  check_layout(L, pts, q);
}

TEST(Layout, HighCurvatureSplitsLeavesBelowLeafMax) {
  // A tiny sphere of 3000 points with leaf_max 3000: clustering must split by the cone alone.
  const auto pts = samplers::sample_sphere(3000, 1.0, 8);
  LayoutParams p;
  p.leaf_max = 3000;
  p.max_patch_points = 3000;
  const PatchLayout L = build_layout(pts, p);
  check_layout(L, pts, p);
  EXPECT_GT(L.leaves.size(), 2u);
  for (const auto& lp : L.leaves) EXPECT_LE(lp.cone.aperture(), p.max_aperture + 1e-9);
}

TEST(Layout, DeterministicAcrossRunsAndThreadCounts) {
  const auto pts = samplers::sample_torus(40000, 1.0, 0.3, 9);
  LayoutParams p;
  PatchLayout a, b;
  tbb::task_arena(1).execute([&] { a = build_layout(pts, p); });
  tbb::task_arena(2).execute([&] { b = build_layout(pts, p); });
  EXPECT_TRUE(same_layout(a, b));
  EXPECT_TRUE(same_layout(a, build_layout(pts, p)));
  check_layout(a, pts, p);
}

// Merging inside fixed-size BSP subtrees (in parallel) and then once more over everything:
// every condition still holds, the layout does not depend on the thread count, the second
// phase really merges across subtree borders, and the patch count stays close to that of one
// serial merge over the whole block.
TEST(Layout, BlockwiseMergingKeepsConditionsAndCrossesBlocks) {
  const auto pts = samplers::sample_torus(80000, 1.0, 0.3, 31);
  LayoutParams p;
  p.merge_block_points = 16000;  // 8 blocks of 10000 points, 2.5 times the patch cap
  PatchLayout a, b;
  tbb::task_arena(1).execute([&] { a = build_layout(pts, p); });
  tbb::task_arena(2).execute([&] { b = build_layout(pts, p); });
  EXPECT_TRUE(same_layout(a, b));
  check_layout(a, pts, p);
  EXPECT_EQ(a.stats.merges + a.patches.size(), a.leaves.size());
  // The merge blocks: maximal BSP subtrees of <= 16000 points (as build_layout makes them).
  std::vector<uint32_t> block_of_point(a.bsp.order.size());
  uint32_t nblocks = 0;
  std::vector<int32_t> stack{0};
  while (!stack.empty()) {
    const auto& nd = a.bsp.nodes[stack.back()];
    stack.pop_back();
    if (nd.count() <= p.merge_block_points || nd.is_leaf()) {
      for (uint32_t k = nd.begin; k < nd.end; ++k) block_of_point[k] = nblocks;
      ++nblocks;
    } else {
      stack.push_back(nd.left);
      stack.push_back(nd.right);
    }
  }
  size_t crossing = 0;
  for (const Patch& P : a.patches) {
    std::set<uint32_t> blocks;
    for (uint32_t l : P.leaves) blocks.insert(block_of_point[a.leaves[l].begin]);
    crossing += blocks.size() > 1;
  }
  LayoutParams serial = p;
  serial.merge_block_points = 0;
  const PatchLayout c = build_layout(pts, serial);
  check_layout(c, pts, serial);
  std::printf("blockwise: %u blocks, %zu patches (%zu across block borders); one serial merge: "
              "%zu patches\n", nblocks, a.patches.size(), crossing, c.patches.size());
  EXPECT_GE(nblocks, 8u);
  EXPECT_GT(crossing, 0u);
  EXPECT_LE(double(a.patches.size()), 1.15 * double(c.patches.size()));
  EXPECT_GE(double(a.patches.size()), 0.85 * double(c.patches.size()));
}

TEST(Layout, FlatRegionsGetLargerPatches) {
  const auto pts = samplers::sample_flat_and_bumpy(40000, 10);
  LayoutParams p;
  const PatchLayout L = build_layout(pts, p);
  check_layout(L, pts, p);
  // Assign each patch to the region holding the majority of its points.
  double flat_pts = 0, flat_n = 0, bump_pts = 0, bump_n = 0;
  for (const Patch& P : L.patches) {
    size_t left = 0;
    for (uint32_t i : P.points) left += pts[i].p[0] < 0;
    if (2 * left >= P.points.size()) {
      flat_pts += double(P.points.size());
      flat_n += 1;
    } else {
      bump_pts += double(P.points.size());
      bump_n += 1;
    }
  }
  ASSERT_GT(flat_n, 0);
  ASSERT_GT(bump_n, 0);
  const double flat_mean = flat_pts / flat_n, bump_mean = bump_pts / bump_n;
  std::printf("flat: %.0f patches, mean %.0f points; bumpy: %.0f patches, mean %.0f points\n",
              flat_n, flat_mean, bump_n, bump_mean);
  EXPECT_GE(flat_mean, 3 * bump_mean);
}

TEST(Layout, PlaneOnlyIsLimitedBySizeCap) {
  auto f = [](double, double) { return 0.0; };
  const auto pts = samplers::sample_height(20000, 0, 2, 0, 1, f, f, f, 12);
  LayoutParams p;
  p.max_patch_points = 2500;
  const PatchLayout L = build_layout(pts, p);
  check_layout(L, pts, p);
  // 20000 points under a cap of 2500 need >= 8 patches; a sensible merge order stays close.
  EXPECT_GE(L.patches.size(), 8u);
  EXPECT_LE(L.patches.size(), 20u);
}

TEST(Layout, BadParametersAndInputs) {
  const auto pts = samplers::sample_sphere(100, 1.0, 1);
  LayoutParams p;
  p.leaf_min = 200;
  EXPECT_THROW(build_layout(pts, p), UsageError);
  p = LayoutParams{};
  p.max_aperture = 4;
  EXPECT_THROW(build_layout(pts, p), UsageError);
  p = LayoutParams{};
  p.max_patch_points = 10;
  EXPECT_THROW(build_layout(pts, p), UsageError);
  auto bad = pts;
  bad[17].n[0] = bad[17].n[1] = bad[17].n[2] = 0;
  EXPECT_THROW(build_layout(bad, LayoutParams{}), Error);
  EXPECT_TRUE(build_layout(std::span<const Point>(), LayoutParams{}).patches.empty());
  const PatchLayout one = build_layout(std::span<const Point>(pts.data(), 1), LayoutParams{});
  ASSERT_EQ(one.patches.size(), 1u);
  EXPECT_EQ(one.home_patch[0], 0u);
}

// Timing on large inputs: run with --gtest_also_run_disabled_tests.
TEST(Layout, DISABLED_Timing) {
  for (size_t n : {size_t(460800), size_t(1000000)}) {
    const auto pts = samplers::sample_torus(n, 1.0, 0.35, 77);
    const std::clock_t c0 = std::clock();
    const PatchLayout L = build_layout(pts, LayoutParams{});
    const double cpu = double(std::clock() - c0) / CLOCKS_PER_SEC;
    const auto& s = L.stats;
    std::printf("%zu points: %u leaves, %llu leaf pairs, %u patches; clustering %.3f s, "
                "neighbours %.3f s, merging %.3f s, total %.3f s (process CPU %.3f s)\n",
                n, s.leaf_patches, (unsigned long long)s.leaf_neighbour_pairs, s.patches,
                s.seconds_clustering, s.seconds_neighbours, s.seconds_merging, s.seconds_total, cpu);
  }
}
