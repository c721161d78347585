// BSP invariants, degenerate inputs and determinism across thread counts.
#include <gtest/gtest.h>

#include <tbb/global_control.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <random>
#include <set>

#include "layout/samplers.hpp"
#include "specstream/bsp/bsp_tree.hpp"

using namespace specstream;
using namespace specstream::bsp;

namespace {

void check_invariants(const BspTree& t, std::span<const Point> pts, uint32_t leaf_size) {
  const size_t n = pts.size();
  ASSERT_EQ(t.order.size(), n);
  std::vector<int> seen(n, 0);
  for (uint32_t i : t.order) {
    ASSERT_LT(i, n);
    ++seen[i];
  }
  for (size_t i = 0; i < n; ++i) ASSERT_EQ(seen[i], 1) << "point " << i;
  // Leaves partition [0, n) in leaf order and respect the size bound.
  uint32_t expect_begin = 0;
  for (uint32_t id : t.leaves) {
    const BspNode& nd = t.nodes[id];
    ASSERT_TRUE(nd.is_leaf());
    ASSERT_EQ(nd.begin, expect_begin);
    ASSERT_LE(nd.count(), leaf_size);
    ASSERT_GE(nd.count(), 1u);
    expect_begin = nd.end;
  }
  ASSERT_EQ(expect_begin, n);
  for (size_t v = 0; v < t.nodes.size(); ++v) {
    const BspNode& nd = t.nodes[v];
    // Tight box of its points.
    Box3 box;
    for (uint32_t k = nd.begin; k < nd.end; ++k) box.add(pts[t.order[k]].p);
    for (int a = 0; a < 3; ++a) {
      ASSERT_EQ(box.lo[a], nd.box.lo[a]);
      ASSERT_EQ(box.hi[a], nd.box.hi[a]);
    }
    if (nd.is_leaf()) continue;
    const BspNode& l = t.nodes[nd.left];
    const BspNode& r = t.nodes[nd.right];
    ASSERT_EQ(l.parent, int32_t(v));
    ASSERT_EQ(r.parent, int32_t(v));
    ASSERT_EQ(l.begin, nd.begin);
    ASSERT_EQ(l.end, r.begin);
    ASSERT_EQ(r.end, nd.end);
    ASSERT_LE(r.count() - l.count(), 1u);  // median split
    ASSERT_EQ(nd.axis, nd.box.longest_axis());
    for (uint32_t k = l.begin; k < l.end; ++k) ASSERT_LE(pts[t.order[k]].p[nd.axis], nd.split);
    for (uint32_t k = r.begin; k < r.end; ++k) ASSERT_GE(pts[t.order[k]].p[nd.axis], nd.split);
  }
}

bool same_tree(const BspTree& a, const BspTree& b) {
  if (a.nodes.size() != b.nodes.size() || a.order != b.order || a.leaves != b.leaves) return false;
  for (size_t i = 0; i < a.nodes.size(); ++i) {
    const BspNode &x = a.nodes[i], &y = b.nodes[i];
    if (std::memcmp(&x.box, &y.box, sizeof(Box3)) != 0 || x.axis != y.axis || x.split != y.split ||
        x.begin != y.begin || x.end != y.end || x.left != y.left || x.right != y.right ||
        x.parent != y.parent)
      return false;
  }
  return true;
}

}  // namespace

TEST(Bsp, InvariantsOnSphereAndTorus) {
  for (uint32_t leaf : {1u, 7u, 64u}) {
    const auto s = samplers::sample_sphere(5000, 2.0, 1);
    const BspTree t = build_bsp(s, leaf);
    check_invariants(t, s, leaf);
    EXPECT_LE(t.max_depth, uint32_t(std::ceil(std::log2(5000.0))));
  }
  const auto tor = samplers::sample_torus(20000, 1.0, 0.3, 2);
  const BspTree t = build_bsp(tor, 50);
  check_invariants(t, tor, 50);
  // Median splits of 20000 down to <= 50: leaves hold 40..50 points (20000 / 2^9 = 39.06).
  for (uint32_t id : t.leaves) EXPECT_GE(t.nodes[id].count(), 39u);
}

TEST(Bsp, DuplicatePointsTerminate) {
  std::vector<Point> pts(10000, samplers::make_point(1, 2, 3, 0, 0, 1));
  for (size_t i = 5000; i < 5100; ++i) pts[i].p[0] = 4;  // a second cluster of duplicates
  const BspTree t = build_bsp(pts, 8);
  check_invariants(t, pts, 8);
  EXPECT_LE(t.max_depth, 14u);
  // Coincident points are split by input index: a leaf of one cluster is a run of
  // consecutive indices.
  for (uint32_t id : t.leaves) {
    const BspNode& nd = t.nodes[id];
    if (nd.box.extent(0) != 0) continue;
    uint32_t lo = UINT32_MAX, hi = 0;
    for (uint32_t k = nd.begin; k < nd.end; ++k) {
      lo = std::min(lo, t.order[k]);
      hi = std::max(hi, t.order[k]);
    }
    EXPECT_EQ(hi - lo + 1, nd.count());
  }
}

TEST(Bsp, TinyInputs) {
  EXPECT_TRUE(build_bsp(std::span<const Point>(), 4).nodes.empty());
  const std::vector<Point> one{samplers::make_point(0, 0, 0, 0, 0, 1)};
  const BspTree t = build_bsp(one, 4);
  ASSERT_EQ(t.nodes.size(), 1u);
  EXPECT_EQ(t.leaves.size(), 1u);
  const std::vector<Point> two{samplers::make_point(0, 0, 0, 0, 0, 1),
                               samplers::make_point(1, 0, 0, 0, 0, 1)};
  const BspTree t2 = build_bsp(two, 1);
  check_invariants(t2, two, 1);
  EXPECT_EQ(t2.nodes[0].split, 0.5);
}

TEST(Bsp, LeafTestSplitsFurther) {
  const auto s = samplers::sample_sphere(4000, 1.0, 3);
  BspParams p;
  p.leaf_size = 100;
  // Accept only leaves of points with z >= 0 or tiny ones: the southern half splits to <= 10.
  const BspTree t = build_bsp(s, p, [&](std::span<const uint32_t> ids, const Box3& box) {
    return ids.size() <= 10 || box.lo[2] >= 0;
  });
  check_invariants(t, s, 100);
  for (uint32_t id : t.leaves) {
    const BspNode& nd = t.nodes[id];
    if (nd.box.lo[2] < 0) {
      EXPECT_LE(nd.count(), 10u);
    }
  }
}

TEST(Bsp, DeterministicAcrossThreadCounts) {
  const auto s = samplers::sample_torus(60000, 1.0, 0.25, 4);
  BspTree one, two;
  tbb::task_arena(1).execute([&] { one = build_bsp(s, 30); });
  tbb::task_arena(2).execute([&] { two = build_bsp(s, 30); });
  EXPECT_TRUE(same_tree(one, two));
  EXPECT_TRUE(same_tree(one, build_bsp(s, 30)));
}

// The leaves of a tree, each as the set of its points (given as ids into the same array).
std::vector<std::set<uint32_t>> leaf_sets(const BspTree& t, std::span<const uint32_t> id_of) {
  std::vector<std::set<uint32_t>> sets;
  for (uint32_t id : t.leaves) {
    std::set<uint32_t>& s = sets.emplace_back();
    for (uint32_t k = t.nodes[id].begin; k < t.nodes[id].end; ++k) s.insert(id_of[t.order[k]]);
  }
  return sets;
}

bool same_nodes(const BspTree& a, const BspTree& b) {
  if (a.nodes.size() != b.nodes.size() || a.leaves != b.leaves) return false;
  for (size_t i = 0; i < a.nodes.size(); ++i) {
    const BspNode &x = a.nodes[i], &y = b.nodes[i];
    if (std::memcmp(&x.box, &y.box, sizeof(Box3)) != 0 || x.axis != y.axis || x.split != y.split ||
        x.begin != y.begin || x.end != y.end || x.left != y.left || x.right != y.right)
      return false;
  }
  return true;
}

// Points handed over in the leaf order of a tree built by the same rule (as a store's blocks
// are) give that tree again, though its splits are then found without selections: the same
// nodes, and leaves holding the same points. With coordinates on a coarse lattice many points
// tie at the medians. (In leaf order the tied points of a split are always in index order, so
// this does not test the tie check itself; TiesAtTheMedianFollowTheIndexOrder does.)
TEST(Bsp, PointsInLeafOrderGiveTheSameTree) {
  for (const bool lattice : {false, true}) {
    auto pts = samplers::sample_torus(30000, 1.0, 0.3, 12);
    if (lattice)
      for (Point& q : pts)
        for (double& c : q.p) c = std::round(c * 40) / 40 + 0.0;  // no -0: boxes compare as bytes
    std::mt19937_64 rng(13);
    std::shuffle(pts.begin(), pts.end(), rng);
    std::vector<uint32_t> same(pts.size());
    for (uint32_t i = 0; i < same.size(); ++i) same[i] = i;
    for (const uint32_t leaf : {1u, 7u, 128u}) {
      const BspTree first = build_bsp(pts, leaf);
      std::vector<Point> ordered(pts.size());
      for (size_t k = 0; k < pts.size(); ++k) ordered[k] = pts[first.order[k]];
      const BspTree again = build_bsp(ordered, leaf);
      check_invariants(again, ordered, leaf);
      EXPECT_TRUE(same_nodes(first, again)) << "leaf size " << leaf << ", lattice " << lattice;
      // again's ids are positions in first's order.
      EXPECT_EQ(leaf_sets(first, same), leaf_sets(again, first.order))
          << "leaf size " << leaf << ", lattice " << lattice;
      if (leaf == 1) {
        // Every split was already made: the order is unchanged.
        EXPECT_EQ(again.order, same);
      }
    }
  }
  // Below the given order's leaf size the splits are selected as from any order: on points
  // without ties, a finer tree over the leaf-ordered points is the finer tree of the shuffle.
  const auto pts = samplers::sample_torus(30000, 1.0, 0.3, 14);
  const BspTree coarse = build_bsp(pts, 128);
  std::vector<Point> ordered(pts.size());
  for (size_t k = 0; k < pts.size(); ++k) ordered[k] = pts[coarse.order[k]];
  std::vector<uint32_t> same(pts.size());
  for (uint32_t i = 0; i < same.size(); ++i) same[i] = i;
  const BspTree fine = build_bsp(pts, 10);
  const BspTree fine_again = build_bsp(ordered, 10);
  EXPECT_TRUE(same_nodes(fine, fine_again));
  EXPECT_EQ(leaf_sets(fine, same), leaf_sets(fine_again, coarse.order));
}

// The leaf sets of the rule itself, by sorting: median split on the longest axis of the tight
// box in the (coordinate, index) order, down to leaf_size.
void reference_leaves(std::span<const Point> pts, std::vector<uint32_t> ids, uint32_t leaf_size,
                      std::vector<std::set<uint32_t>>& out) {
  if (ids.size() <= std::max<uint32_t>(1, leaf_size)) {
    out.emplace_back(ids.begin(), ids.end());
    return;
  }
  Box3 box;
  for (uint32_t i : ids) box.add(pts[i].p);
  const int a = box.longest_axis();
  std::sort(ids.begin(), ids.end(), [&](uint32_t x, uint32_t y) {
    return pts[x].p[a] < pts[y].p[a] || (pts[x].p[a] == pts[y].p[a] && x < y);
  });
  const auto mid = ids.begin() + std::ptrdiff_t(ids.size() / 2);
  reference_leaves(pts, std::vector<uint32_t>(ids.begin(), mid), leaf_size, out);
  reference_leaves(pts, std::vector<uint32_t>(mid, ids.end()), leaf_size, out);
}

// Many small clouds on a lattice of three values per axis (nearly every split has ties at its
// median), in random order and in the leaf order of a coarser tree: the build's leaves are
// the rule's, whichever selections it could skip.
TEST(Bsp, TiesAtTheMedianFollowTheIndexOrder) {
  std::mt19937_64 rng(15);
  std::uniform_int_distribution<int> coord(0, 2);
  std::uniform_int_distribution<uint32_t> count(8, 300);
  for (int trial = 0; trial < 400; ++trial) {
    std::vector<Point> pts(count(rng));
    for (Point& q : pts)
      for (int a = 0; a < 3; ++a) q.p[a] = coord(rng) * (a == 0 ? 1.0 : a == 1 ? 0.9 : 0.8);
    std::vector<uint32_t> same(pts.size());
    for (uint32_t i = 0; i < same.size(); ++i) same[i] = i;
    const BspTree coarse = build_bsp(pts, 16);
    std::vector<Point> ordered(pts.size());
    for (size_t k = 0; k < pts.size(); ++k) ordered[k] = pts[coarse.order[k]];
    for (const uint32_t leaf : {1u, 3u, 16u}) {
      std::vector<std::set<uint32_t>> expect, expect_ordered;
      reference_leaves(pts, same, leaf, expect);
      reference_leaves(ordered, same, leaf, expect_ordered);
      ASSERT_EQ(leaf_sets(build_bsp(pts, leaf), same), expect) << trial << " " << leaf;
      ASSERT_EQ(leaf_sets(build_bsp(ordered, leaf), same), expect_ordered) << trial << " " << leaf;
    }
  }
}
