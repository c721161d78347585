// Patch layout: neighbours against brute force, cone and cap conditions, partition,
// determinism across thread counts, and adaptivity to curvature.
#include <gtest/gtest.h>

#include <tbb/task_arena.h>

#include <Eigen/Dense>
#include <chrono>
#include <cstring>
#include <ctime>
#include <random>
#include <set>

#include "layout/samplers.hpp"
#include "specstream/core/error.hpp"
#include "specstream/layout/layout.hpp"

using namespace specstream;
using namespace specstream::layout;

namespace {

Eigen::Vector3d pos(const Point& q) {
  return {q.p[0], q.p[1], q.p[2]};
}
Eigen::Vector3d nrm(const Point& q) {
  return Eigen::Vector3d(q.n[0], q.n[1], q.n[2]).normalized();
}

// Largest angle (radians) by which a point's own normal lies outside its patch's cone, over the
// last check_layout call: the cone bounds the group normals (means of <= normal_group_points
// adjacent normals) exactly, the raw normals only up to their spread inside a group.
double g_raw_excess = 0;

// Conditions of every layout. `raw_slack`: how far (radians) a raw normal may lie outside the
// cone (exact normals of smooth surfaces: none); below pi/2 the raw normals must also all lie
// within 90 degrees of the axis (a height field). Noisy normals pass pi/2: only the group
// normals are bounded then, and the true surface is checked separately.
void check_layout(const PatchLayout& L, std::span<const Point> pts, const LayoutParams& p,
                  double raw_slack = 1e-6) {
  const size_t n = pts.size();
  ASSERT_EQ(L.home_patch.size(), n);
  std::vector<int> seen(n, 0);
  g_raw_excess = 0;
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
    // The cone holds every group normal of the patch's leaves (checked directly, not through
    // the miniball).
    for (uint32_t l : P.leaves) {
      ASSERT_EQ(L.leaves[l].patch, pid);
      for (uint32_t g = L.leaves[l].group_begin; g < L.leaves[l].group_end; ++g)
        ASSERT_LE(std::acos(std::clamp(P.cone.axis.dot(L.group_normals[g]), -1.0, 1.0)),
                  P.cone.half_angle + 1e-9);
    }
    // Raw normals: within the slack outside the cone, and always on the cone's side of the
    // base plane (the patch is a height field over it).
    for (uint32_t i : P.points) {
      ASSERT_EQ(L.home_patch[i], pid);
      ++seen[i];
      const double a = std::acos(std::clamp(P.cone.axis.dot(nrm(pts[i])), -1.0, 1.0));
      g_raw_excess = std::max(g_raw_excess, a - P.cone.half_angle);
      ASSERT_LE(a, P.cone.half_angle + raw_slack + 1e-9) << "point " << i;
      if (raw_slack < M_PI / 2) {
        ASSERT_LT(a, M_PI / 2) << "point " << i;
      }
    }
    for (uint32_t q : P.neighbours) {
      ASSERT_NE(q, pid);
      ASSERT_TRUE(
          std::binary_search(L.patches[q].neighbours.begin(), L.patches[q].neighbours.end(), pid));
    }
    if (pid > 0) {
      ASSERT_LT(L.patches[pid - 1].leaves.front(), P.leaves.front());
    }
  }
  for (size_t i = 0; i < n; ++i) ASSERT_EQ(seen[i], 1) << "point " << i;
  std::printf("  raw normals at most %.2f degrees outside their patch cone\n",
              g_raw_excess * 180 / M_PI);
}

// sample_flat_and_bumpy has a crease of up to 63 degrees along x = 0 and bumps of curvature up
// to 50, sampled at 1-1.4 spacings of 0.01-0.014: groups of 16-32 points next to the crease
// can pass the trend test and be averaged (see docs/layout.md, "Limits"). Measured: 56-61
// degrees outside the cone at 20k points, 15 at 40k; the height-field bound (< 90) holds.
constexpr double kBumpySlack = 65 * M_PI / 180;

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
    const auto pts =
        surface == 0 ? samplers::sample_sphere(n, 1.0, 21) : samplers::sample_flat_and_bumpy(n, 22);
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
  check_layout(L, pts, p, kBumpySlack);
  LayoutParams q;
  q.max_patch_extent = 0.3;
  L = build_layout(pts, q);
  check_layout(L, pts, q, kBumpySlack);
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
  std::printf(
      "blockwise: %u blocks, %zu patches (%zu across block borders); one serial merge: "
      "%zu patches\n",
      nblocks, a.patches.size(), crossing, c.patches.size());
  EXPECT_GE(nblocks, 8u);
  EXPECT_GT(crossing, 0u);
  EXPECT_LE(double(a.patches.size()), 1.15 * double(c.patches.size()));
  EXPECT_GE(double(a.patches.size()), 0.85 * double(c.patches.size()));
}

TEST(Layout, FlatRegionsGetLargerPatches) {
  const auto pts = samplers::sample_flat_and_bumpy(40000, 10);
  LayoutParams p;
  const PatchLayout L = build_layout(pts, p);
  check_layout(L, pts, p, kBumpySlack);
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
  p = LayoutParams{};
  p.normal_group_points = 0;
  EXPECT_THROW(build_layout(pts, p), UsageError);
  p = LayoutParams{};
  p.min_group_resultant = 0;
  EXPECT_THROW(build_layout(pts, p), UsageError);
  p = LayoutParams{};
  p.group_coherence = 0;
  EXPECT_THROW(build_layout(pts, p), UsageError);
  auto bad = pts;
  bad[17].n[0] = bad[17].n[1] = bad[17].n[2] = 0;
  EXPECT_THROW(build_layout(bad, LayoutParams{}), Error);
  EXPECT_TRUE(build_layout(std::span<const Point>(), LayoutParams{}).patches.empty());
  const PatchLayout one = build_layout(std::span<const Point>(pts.data(), 1), LayoutParams{});
  ASSERT_EQ(one.patches.size(), 1u);
  EXPECT_EQ(one.home_patch[0], 0u);
}

namespace {

// Normals turned by a seeded random angle (Rayleigh, RMS `rms` radians, below 90 degrees like
// estimated normals whose signs were fixed) in a uniformly random direction.
std::vector<Point> perturb_normals(std::vector<Point> pts, double rms, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> g(0.0, rms / std::sqrt(2.0));
  for (Point& q : pts) {
    const Eigen::Vector3d n = nrm(q);
    const Eigen::Vector3d t1 = n.unitOrthogonal(), t2 = n.cross(t1);
    Eigen::Vector3d d;
    double a;
    do {
      d = g(rng) * t1 + g(rng) * t2;
      a = d.norm();
    } while (!(a < M_PI / 2 - 1e-3));
    const Eigen::Vector3d m = a > 0 ? Eigen::Vector3d(std::cos(a) * n + std::sin(a) * d / a) : n;
    for (int c = 0; c < 3; ++c) q.n[c] = float(m[c]);
  }
  return pts;
}

// Largest angle between a patch's axis and the exact normals of its points, minus the
// patch's half-angle (how far the true surface leaves the cone), and the largest angle itself.
std::pair<double, double> true_normal_excess(const PatchLayout& L, std::span<const Point> exact) {
  double excess = 0, worst = 0;
  for (const Patch& P : L.patches)
    for (uint32_t i : P.points) {
      const double a = std::acos(std::clamp(P.cone.axis.dot(nrm(exact[i])), -1.0, 1.0));
      excess = std::max(excess, a - P.cone.half_angle);
      worst = std::max(worst, a);
    }
  return {excess, worst};
}

}  // namespace

// The brief's property: with normals 30 degrees RMS off, the layout keeps about the patch count
// of exact normals (raw-normal cones fragment it), every patch stays a height field of the
// true surface, and the layout still does not depend on the thread count.
TEST(Layout, NoisyNormalsKeepThePatchCountAndHeightFields) {
  const auto exact = samplers::sample_torus(120000, 1.0, 0.35, 41);
  const auto noisy = perturb_normals(exact, 30 * M_PI / 180, 42);
  LayoutParams p;
  const PatchLayout E = build_layout(exact, p);
  PatchLayout N, N2;
  tbb::task_arena(1).execute([&] { N = build_layout(noisy, p); });
  tbb::task_arena(2).execute([&] { N2 = build_layout(noisy, p); });
  EXPECT_TRUE(same_layout(N, N2));
  LayoutParams raw = p;
  raw.normal_group_points = 1;  // the cone of every raw normal
  const PatchLayout R = build_layout(noisy, raw);
  check_layout(E, exact, p);
  check_layout(N, noisy, p, M_PI / 2);  // raw noisy normals: only the cone of the groups holds
  const auto [excess, worst] = true_normal_excess(N, exact);
  std::printf(
      "torus 120k: exact normals %zu patches; 30 deg noise: %zu patches (%llu groups "
      "for 120000 points), raw-normal cones %zu patches; true normals at most %.1f deg "
      "from the axis, %.1f outside the cone\n",
      E.patches.size(), N.patches.size(), (unsigned long long)N.stats.normal_groups,
      R.patches.size(), worst * 180 / M_PI, excess * 180 / M_PI);
  EXPECT_LE(double(N.patches.size()), 1.5 * double(E.patches.size()));
  EXPECT_GE(double(R.patches.size()), 5.0 * double(E.patches.size()));
  EXPECT_LT(worst, M_PI / 2 - 10 * M_PI / 180);  // a height field with margin
  EXPECT_LT(excess, 20 * M_PI / 180);
}

// On clean smooth surfaces the trend test splits every group: the group normals are the raw
// normals and the cone is exactly the old one (check_layout's default slack is 1e-6 rad).
TEST(Layout, ExactNormalsOfSmoothSurfacesAreNotAveraged) {
  for (int surface = 0; surface < 2; ++surface) {
    const auto pts = surface == 0 ? samplers::sample_sphere(30000, 1.0, 51)
                                  : samplers::sample_torus(60000, 1.0, 0.3, 52);
    const PatchLayout L = build_layout(pts, LayoutParams{});
    check_layout(L, pts, LayoutParams{});
    EXPECT_EQ(L.stats.normal_groups, pts.size()) << "surface " << surface;
    LayoutParams raw;
    raw.normal_group_points = 1;
    EXPECT_EQ(build_layout(pts, raw).patches.size(), L.patches.size()) << "surface " << surface;
  }
}

// Two sheets 0.2 spacings apart with opposite normals (a thin plate): a group holding both has
// a mean of almost zero length, which is no orientation; the resultant guard keeps them apart.
TEST(Layout, OpposedSheetsAreNeverAveraged) {
  auto f = [](double, double) { return 0.0; };
  auto top = samplers::sample_height(3000, 0, 1, 0, 1, f, f, f, 61);
  const auto bottom = samplers::sample_height(3000, 0, 1, 0, 1, f, f, f, 62);
  const double gap = 0.2 / std::sqrt(6000.0);
  for (Point q : bottom) {
    q.p[2] = -gap;
    q.n[2] = -1;
    top.push_back(q);
  }
  const PatchLayout L = build_layout(top, LayoutParams{});
  check_layout(L, top, LayoutParams{});
  for (const Patch& P : L.patches) {
    size_t up = 0;
    for (uint32_t i : P.points) up += top[i].n[2] > 0;
    EXPECT_TRUE(up == 0 || up == P.points.size());
  }
  std::printf("two sheets of 3000: %zu patches\n", L.patches.size());
}

// group_normals depends on the set of ids, not their order, and g = 1 gives the raw normals.
TEST(Layout, GroupNormalsIgnoreIdOrder) {
  const auto pts = perturb_normals(samplers::sample_torus(2000, 1.0, 0.35, 71), 0.5, 72);
  std::vector<Eigen::Vector3d> n(pts.size());
  for (size_t i = 0; i < pts.size(); ++i) n[i] = nrm(pts[i]);
  std::vector<uint32_t> ids(pts.size());
  for (uint32_t i = 0; i < ids.size(); ++i) ids[i] = i;
  // A compact subset (a slab), once in order and once shuffled.
  std::vector<uint32_t> slab;
  for (uint32_t i : ids)
    if (pts[i].p[0] > 0.9) slab.push_back(i);
  ASSERT_GT(slab.size(), 64u);
  std::vector<Eigen::Vector3d> a, b, c;
  LayoutParams p;
  group_normals(slab, pts, n, p, a);
  std::mt19937_64 rng(73);
  std::shuffle(slab.begin(), slab.end(), rng);
  group_normals(slab, pts, n, p, b);
  ASSERT_EQ(a.size(), b.size());
  EXPECT_LT(a.size(), slab.size());  // noisy: some groups averaged
  for (size_t k = 0; k < a.size(); ++k) EXPECT_EQ(std::memcmp(&a[k], &b[k], sizeof(a[k])), 0);
  p.normal_group_points = 1;
  group_normals(slab, pts, n, p, c);
  ASSERT_EQ(c.size(), slab.size());
  for (size_t k = 0; k < c.size(); ++k) EXPECT_EQ(c[k], n[slab[k]]);
}

// The group normals a layout gives each leaf are those group_normals makes from the leaf's
// points, and its cone theirs (the clustering keeps what its test made for the nodes it
// accepted), including the leaves whose groups fell back to raw normals and those accepted
// without a test.
TEST(Layout, LeafGroupNormalsAreTheLeavesOwn) {
  const auto pts = perturb_normals(samplers::sample_torus(20000, 1.0, 0.35, 81), 0.4, 82);
  std::vector<Eigen::Vector3d> n(pts.size());
  for (size_t i = 0; i < pts.size(); ++i) n[i] = nrm(pts[i]);
  LayoutParams p;
  p.leaf_max = 60;
  const PatchLayout L = build_layout(pts, p);
  size_t averaged = 0;
  std::vector<Eigen::Vector3d> own;
  for (const LeafPatch& lp : L.leaves) {
    const auto ids = std::span<const uint32_t>(L.bsp.order).subspan(lp.begin, lp.end - lp.begin);
    own.clear();
    group_normals(ids, pts, n, p, own);
    ASSERT_EQ(own.size(), lp.group_end - lp.group_begin);
    averaged += ids.size() - own.size();
    for (size_t k = 0; k < own.size(); ++k)
      ASSERT_EQ(std::memcmp(&own[k], &L.group_normals[lp.group_begin + k], sizeof(own[k])), 0);
    // And the leaf's cone is the one of those normals.
    const geom::NormalCone cone = geom::normal_cone(own);
    ASSERT_EQ(cone.half_angle, lp.cone.half_angle);
    ASSERT_EQ(cone.axis, lp.cone.axis);
  }
  EXPECT_GT(averaged, pts.size() / 4);  // noisy normals: many groups were averaged
}

// Timing on large inputs: run with --gtest_also_run_disabled_tests.
TEST(Layout, DISABLED_Timing) {
  for (size_t n : {size_t(460800), size_t(1000000)}) {
    const auto pts = samplers::sample_torus(n, 1.0, 0.35, 77);
    const std::clock_t c0 = std::clock();
    const PatchLayout L = build_layout(pts, LayoutParams{});
    const double cpu = double(std::clock() - c0) / CLOCKS_PER_SEC;
    const auto& s = L.stats;
    std::printf(
        "%zu points: %u leaves, %llu leaf pairs, %u patches; clustering %.3f s, "
        "neighbours %.3f s, merging %.3f s, total %.3f s (process CPU %.3f s)\n",
        n, s.leaf_patches, (unsigned long long)s.leaf_neighbour_pairs, s.patches,
        s.seconds_clustering, s.seconds_neighbours, s.seconds_merging, s.seconds_total, cpu);
  }
}
