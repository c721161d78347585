// build_layout: clustering, neighbour graph, merging, final patch records.
#include "specstream/layout/layout.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <chrono>
#include <string>

#include "internal.hpp"
#include "specstream/core/error.hpp"

namespace specstream::layout {
namespace {

using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

struct ConeScratch {
  geom::MiniballSolver solver;
  std::vector<Eigen::Vector3d> buf;
};
ConeScratch& cone_scratch() {
  thread_local ConeScratch s;
  return s;
}

void check_params(const LayoutParams& p) {
  if (p.leaf_max < 1) throw UsageError("layout: leaf_max must be at least 1");
  if (p.leaf_min > p.leaf_max)
    throw UsageError("layout: leaf_min (" + std::to_string(p.leaf_min) +
                     ") must not exceed leaf_max (" + std::to_string(p.leaf_max) + ")");
  if (!(p.max_aperture > 0) || !(p.max_aperture <= M_PI))
    throw UsageError("layout: max_aperture must be in (0, pi] radians");
  if (p.max_patch_points != 0 && p.max_patch_points < p.leaf_max)
    throw UsageError("layout: max_patch_points must be 0 (no limit) or at least leaf_max");
  if (!(p.max_patch_extent >= 0)) throw UsageError("layout: max_patch_extent must be >= 0");
  if (!(p.neighbour_tolerance >= 0)) throw UsageError("layout: neighbour_tolerance must be >= 0");
  if (!(p.nc_epsilon > 0)) throw UsageError("layout: nc_epsilon must be > 0");
}

// Spacing estimate for a leaf: a nearly planar region of k points with area A inside a box of
// extents e0, e1, e2 projects onto the box faces with areas A |n_x|, A |n_y|, A |n_z|, each at
// most the face area; so A <= sqrt((e0 e1)^2 + (e0 e2)^2 + (e1 e2)^2), a tight bound for flat
// regions whatever their orientation, and the spacing is sqrt(A / k). Leaves made tiny by cone
// splits borrow the estimate of their lowest ancestor with at least 8 points.
double spacing_of(const bsp::BspTree& t, uint32_t node) {
  int32_t v = int32_t(node);
  while (t.nodes[v].count() < 8 && t.nodes[v].parent >= 0) v = t.nodes[v].parent;
  const auto& nd = t.nodes[v];
  const double e0 = nd.box.extent(0), e1 = nd.box.extent(1), e2 = nd.box.extent(2);
  const double area =
      std::sqrt(e0 * e1 * e0 * e1 + e0 * e2 * e0 * e2 + e1 * e2 * e1 * e2);
  return std::sqrt(area / double(nd.count()));
}

// First leaf of every merge block but the first: the maximal BSP subtrees of at most
// `block_points` points (a leaf larger than that is a block of its own), in leaf order.
std::vector<uint32_t> merge_block_starts(const bsp::BspTree& t, std::span<const LeafPatch> leaves,
                                         uint32_t block_points) {
  std::vector<uint32_t> starts;
  if (block_points == 0 || t.nodes.empty() || t.nodes[0].count() <= block_points) return starts;
  std::vector<uint32_t> begins;  // point offsets where blocks start
  std::vector<int32_t> stack{0};
  while (!stack.empty()) {
    const int32_t v = stack.back();
    stack.pop_back();
    const bsp::BspNode& nd = t.nodes[v];
    if (nd.count() <= block_points || nd.is_leaf()) {
      begins.push_back(nd.begin);
      continue;
    }
    stack.push_back(nd.right);
    stack.push_back(nd.left);
  }
  std::sort(begins.begin(), begins.end());
  for (uint32_t b : begins) {
    if (b == 0) continue;
    const auto it = std::lower_bound(leaves.begin(), leaves.end(), b,
                                     [](const LeafPatch& lp, uint32_t x) { return lp.begin < x; });
    starts.push_back(uint32_t(it - leaves.begin()));
  }
  return starts;
}

}  // namespace

PatchLayout build_layout(std::span<const Point> points, const LayoutParams& params) {
  check_params(params);
  const auto t_start = Clock::now();
  PatchLayout out;
  const size_t n = points.size();
  out.stats.points = n;
  if (n == 0) return out;
  if (n > size_t(UINT32_MAX) - 1) throw UsageError("layout: block too large for 32-bit ids");

  std::vector<Eigen::Vector3d> normals;
  resize_with_huge_pages(normals, n);
  tbb::parallel_for(tbb::blocked_range<size_t>(0, n, 1 << 14), [&](const auto& r) {
    for (size_t i = r.begin(); i != r.end(); ++i) {
      const Point& q = points[i];
      if (!usable_normal(q.n) || !finite_position(q))
        throw Error("layout: point " + std::to_string(i) +
                    " has a non-finite position or no usable normal");
      normals[i] = Eigen::Vector3d(q.n[0], q.n[1], q.n[2]).normalized();
    }
  });

  // 1. Clustering: the BSP stops at the first node of <= leaf_max points whose cone holds.
  auto t0 = Clock::now();
  const double max_half = 0.5 * params.max_aperture;
  bsp::BspParams bp;
  bp.leaf_size = params.leaf_max;
  auto accept = [&](std::span<const uint32_t> ids, const Box3&) {
    ConeScratch& s = cone_scratch();
    s.buf.resize(ids.size());
    for (size_t k = 0; k < ids.size(); ++k) s.buf[k] = normals[ids[k]];
    return s.solver.cone(s.buf).half_angle <= max_half;
  };
  out.bsp = bsp::build_bsp(points, bp, accept);
  const bsp::BspTree& tree = out.bsp;

  std::vector<Eigen::Vector3d> nrm_ord, pos_ord;
  resize_with_huge_pages(nrm_ord, n);
  resize_with_huge_pages(pos_ord, n);
  tbb::parallel_for(tbb::blocked_range<size_t>(0, n, 1 << 14), [&](const auto& r) {
    for (size_t k = r.begin(); k != r.end(); ++k) {
      const uint32_t i = tree.order[k];
      nrm_ord[k] = normals[i];
      pos_ord[k] = Eigen::Vector3d(points[i].p[0], points[i].p[1], points[i].p[2]);
    }
  });
  const uint32_t nleaves = uint32_t(tree.leaves.size());
  out.leaves.resize(nleaves);
  tbb::parallel_for(tbb::blocked_range<uint32_t>(0, nleaves, 64), [&](const auto& r) {
    ConeScratch& s = cone_scratch();
    for (uint32_t l = r.begin(); l != r.end(); ++l) {
      LeafPatch& lp = out.leaves[l];
      const auto& nd = tree.nodes[tree.leaves[l]];
      lp.node = tree.leaves[l];
      lp.begin = nd.begin;
      lp.end = nd.end;
      lp.box = nd.box;
      Eigen::Vector3d c = Eigen::Vector3d::Zero();
      for (uint32_t k = nd.begin; k < nd.end; ++k) c += pos_ord[k];
      lp.centroid = c / double(nd.count());
      lp.cone = s.solver.cone(std::span<const Eigen::Vector3d>(nrm_ord).subspan(nd.begin,
                                                                                 nd.count()));
      lp.spacing = spacing_of(tree, lp.node);
    }
  });
  out.stats.leaf_patches = nleaves;
  for (const auto& lp : out.leaves)
    if (lp.end - lp.begin < params.leaf_min) ++out.stats.leaves_below_min;
  out.stats.seconds_clustering = seconds_since(t0);

  // 2. Leaf neighbour graph.
  t0 = Clock::now();
  const auto pairs = leaf_neighbour_pairs(tree, out.leaves, params.neighbour_tolerance);
  out.stats.leaf_neighbour_pairs = pairs.size();
  out.leaf_neighbour_offsets.assign(nleaves + 1, 0);
  for (const auto& [a, b] : pairs) {
    ++out.leaf_neighbour_offsets[a + 1];
    ++out.leaf_neighbour_offsets[b + 1];
  }
  for (uint32_t l = 0; l < nleaves; ++l)
    out.leaf_neighbour_offsets[l + 1] += out.leaf_neighbour_offsets[l];
  out.leaf_neighbours.resize(out.leaf_neighbour_offsets[nleaves]);
  {
    std::vector<uint32_t> fill(out.leaf_neighbour_offsets.begin(),
                               out.leaf_neighbour_offsets.end() - 1);
    // Pairs are sorted by (a, b): appending in that order leaves every list ascending only for
    // the "b" entries; sort each list afterwards (short lists).
    for (const auto& [a, b] : pairs) {
      out.leaf_neighbours[fill[a]++] = b;
      out.leaf_neighbours[fill[b]++] = a;
    }
    for (uint32_t l = 0; l < nleaves; ++l)
      std::sort(out.leaf_neighbours.begin() + out.leaf_neighbour_offsets[l],
                out.leaf_neighbours.begin() + out.leaf_neighbour_offsets[l + 1]);
  }
  out.stats.seconds_neighbours = seconds_since(t0);

  // 3. Merging.
  t0 = Clock::now();
  const std::vector<uint32_t> block_starts =
      merge_block_starts(tree, out.leaves, params.merge_block_points);
  detail::MergeInput mi{nrm_ord, pos_ord, out.leaves, out.leaf_neighbour_offsets,
                        out.leaf_neighbours, block_starts};
  detail::MergeStats ms;
  const std::vector<uint32_t> root_of = detail::merge_patches(mi, params, ms);
  out.stats.merges = ms.merges;
  out.stats.rejected_pairs = ms.rejected;

  // Final ids: patches in order of their smallest leaf id (= BSP order of their first leaf).
  std::vector<uint32_t> patch_id(nleaves, UINT32_MAX);
  uint32_t npatches = 0;
  for (uint32_t l = 0; l < nleaves; ++l)
    if (root_of[l] == l) patch_id[l] = npatches++;
  out.patches.resize(npatches);
  for (uint32_t l = 0; l < nleaves; ++l) {
    out.leaves[l].patch = patch_id[root_of[l]];
    out.patches[out.leaves[l].patch].leaves.push_back(l);
  }
  resize_with_huge_pages(out.home_patch, n);
  tbb::parallel_for(tbb::blocked_range<uint32_t>(0, npatches, 8), [&](const auto& r) {
    ConeScratch& s = cone_scratch();
    for (uint32_t pid = r.begin(); pid != r.end(); ++pid) {
      Patch& P = out.patches[pid];
      size_t count = 0;
      for (uint32_t l : P.leaves) count += out.leaves[l].end - out.leaves[l].begin;
      P.points.reserve(count);
      s.buf.clear();
      Eigen::Vector3d c = Eigen::Vector3d::Zero();
      for (uint32_t l : P.leaves) {
        const LeafPatch& lp = out.leaves[l];
        P.box.add(lp.box);
        for (uint32_t k = lp.begin; k < lp.end; ++k) {
          P.points.push_back(tree.order[k]);
          s.buf.push_back(nrm_ord[k]);
          c += pos_ord[k];
        }
        for (uint32_t k = out.leaf_neighbour_offsets[l]; k < out.leaf_neighbour_offsets[l + 1];
             ++k) {
          const uint32_t other = patch_id[root_of[out.leaf_neighbours[k]]];
          if (other != pid) P.neighbours.push_back(other);
        }
      }
      P.centroid = c / double(count);
      P.cone = s.solver.cone(s.buf);
      std::sort(P.points.begin(), P.points.end());
      std::sort(P.neighbours.begin(), P.neighbours.end());
      P.neighbours.erase(std::unique(P.neighbours.begin(), P.neighbours.end()),
                         P.neighbours.end());
      for (uint32_t i : P.points) out.home_patch[i] = pid;
    }
  });
  out.stats.patches = npatches;
  out.stats.seconds_merging = seconds_since(t0);
  out.stats.seconds_total = seconds_since(t_start);
  return out;
}

}  // namespace specstream::layout
