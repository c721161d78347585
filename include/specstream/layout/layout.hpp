// Patch layout for a block of points in memory: clustering into leaf patches, the leaf-patch
// neighbour graph, and merging of neighbouring patches by the quality metric Phi.
//
// 1. Clustering: a longest-axis BSP is built top-down; a node becomes a leaf patch as soon as
//    it has <= leaf_max points and its group normals fit in a cone of aperture <= max_aperture
//    (otherwise it is split further, down to single points). A group normal is the mean of the
//    normals of a few (<= normal_group_points) spatially adjacent points: the cone bounds the
//    orientation of the surface at that small scale, so that per-point noise in estimated
//    normals does not split the surface into fragments. Leaf patches are thus the maximal BSP
//    subtrees of <= leaf_max points that satisfy the normal cone condition.
// 2. Neighbours: for every split plane, the leaf patches on either side whose boxes reach the
//    plane are collected and their boxes, projected onto the plane, are tested for overlap
//    (sort and sweep), with a tolerance of `neighbour_tolerance` local point spacings.
// 3. Merging: a priority queue of neighbouring pairs ordered by
//    Phi = Phi_Size * Phi_NC * Phi_B * Phi_Reg (lowest first) merges pairs whose union still
//    satisfies the cone condition (over the group normals of both) and the size / extent
//    caps, until no pair is left. It runs
//    first inside fixed-size BSP subtrees in parallel, then over everything from their result.
// See docs/layout.md for the terms, the choices made where the definition leaves room, and
// the cost. Everything is deterministic: ties are broken by patch ids; threads only run
// independent work whose results are combined in a fixed order.
#pragma once

#include <Eigen/Core>
#include <cmath>
#include <cstdint>
#include <span>
#include <vector>

#include "specstream/bsp/bsp_tree.hpp"
#include "specstream/geom/box.hpp"
#include "specstream/geom/miniball.hpp"
#include "specstream/geom/point.hpp"

namespace specstream::layout {

struct LayoutParams {
  uint32_t leaf_min = 25, leaf_max = 100;  // clustering target size (leaf patches)
  double max_aperture = M_PI / 2;          // normal cone aperture bound (2 * half-angle), rad
  // The cone condition is tested on group normals: the points of a node are split by the same
  // longest-axis median rule into groups of at most this many points, and a group whose
  // normals scatter like noise contributes the normalised mean of its unit normals (averaging
  // g independent errors cuts them by ~sqrt(g)). A group whose normals follow a trend over
  // the position (curvature), concentrate their scatter in a few normals (a crease) or hold
  // opposed normals is split in halves, each tested again, down to raw normals: on clean
  // surfaces the cone is the exact cone of all normals. 1 = raw normals only, no test.
  // See docs/layout.md section 2.
  uint32_t normal_group_points = 32;
  // A group whose mean has length (resultant |sum n| / count) below this holds normals too
  // opposed for its mean to be an orientation; the node fails the cone test and is split
  // further. In (0, 1].
  double min_group_resultant = 0.5;
  // Trend test: a group is averaged only if a least-squares fit of its normals over the
  // in-plane position (linear, plus quadratic terms from 12 points) explains at most this F
  // ratio (explained / p over residual / (m - 1 - p); ~1 for pure noise). Higher averages
  // more (robuster to correlated noise in estimated normals), lower keeps more curvature.
  double group_coherence = 10;
  uint32_t max_patch_points = 4000;        // merging cap on points per patch (0 = no limit)
  double max_patch_extent = 0;             // cap on patch box diagonal, model units (0 = none)
  // Two leaf patches are neighbours when their boxes, each grown by this many local point
  // spacings, touch. 1.0 finds every pair whose points come within ~2 spacings.
  double neighbour_tolerance = 1.0;
  // Floor added to Phi_NC (radians) so pairs whose union does not widen the cone are still
  // ordered by the other three terms instead of all tying at Phi = 0.
  double nc_epsilon = 1e-3;
  // Merging first runs inside BSP subtrees of at most this many points, in parallel, then once
  // over the whole block from those patches (so patches still cross subtree borders). A fixed
  // size, never derived from the thread count, keeps the layout independent of it.
  // 0 = one serial merge over everything.
  uint32_t merge_block_points = 1u << 17;
};

struct Patch {
  std::vector<uint32_t> points;      // interior point indices into the input block, ascending
  geom::NormalCone cone;             // exact cone of the patch's group normals
  Box3 box;                          // box of the point positions
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
  std::vector<uint32_t> neighbours;  // patch ids, ascending
  std::vector<uint32_t> leaves;      // leaf-patch ids it is made of, ascending
};

// A leaf patch: a leaf of the clustering BSP. Leaf ids are positions in bsp.leaves (BSP leaf
// order), so the points of leaf l are bsp.order[begin, end).
struct LeafPatch {
  uint32_t node = 0;             // BSP node id
  uint32_t begin = 0, end = 0;   // range in bsp.order
  uint32_t group_begin = 0, group_end = 0;  // range in PatchLayout::group_normals
  geom::NormalCone cone;         // exact cone of its group normals
  Box3 box;
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
  double spacing = 0;            // local point spacing estimate used for the neighbour test
  uint32_t patch = 0;            // final patch id
};

struct LayoutStats {
  uint64_t points = 0;
  uint32_t leaf_patches = 0;
  uint32_t leaves_below_min = 0;   // leaf patches smaller than leaf_min (cone splits, tails)
  uint64_t normal_groups = 0;      // group normals of all leaf patches
  uint64_t leaf_neighbour_pairs = 0;
  uint32_t merges = 0;
  uint32_t rejected_pairs = 0;     // pairs dropped because the union broke a condition
  uint32_t patches = 0;
  double seconds_clustering = 0;   // BSP build with the cone test
  double seconds_neighbours = 0;
  double seconds_merging = 0;
  double seconds_total = 0;
};

struct PatchLayout {
  std::vector<Patch> patches;        // id = index; sorted by their first (lowest) leaf id
  std::vector<uint32_t> home_patch;  // per input point: its patch id
  bsp::BspTree bsp;                  // the clustering tree; its leaves are the leaf patches
  std::vector<LeafPatch> leaves;     // in BSP leaf order
  // Group normals of all leaves, leaf after leaf (leaf l: [group_begin, group_end)); unit.
  std::vector<Eigen::Vector3d> group_normals;
  // Leaf-patch neighbour graph, CSR: neighbours of leaf l are
  // leaf_neighbours[leaf_neighbour_offsets[l] .. leaf_neighbour_offsets[l + 1]), ascending.
  std::vector<uint32_t> leaf_neighbour_offsets;
  std::vector<uint32_t> leaf_neighbours;
  LayoutStats stats;
};

// Points must have finite positions and unit normals (the caller filters / normalises).
// Throws specstream::UsageError on inconsistent parameters.
PatchLayout build_layout(std::span<const Point> points, const LayoutParams& params);

// Parts, exposed for tests and for the out-of-core driver.
// Group normals of the points `ids` (see LayoutParams::normal_group_points), appended to
// `out` in a fixed order that depends only on the set of ids, the positions and the normals
// (not on the order of `ids`). Returns false, with `out` holding the raw normals of `ids`
// instead, when a group's resultant is below min_group_resultant.
bool group_normals(std::span<const uint32_t> ids, std::span<const Point> points,
                   std::span<const Eigen::Vector3d> unit_normals, const LayoutParams& params,
                   std::vector<Eigen::Vector3d>& out);

// Leaf-patch neighbour pairs (a < b), sorted, from the clustering tree and leaf boxes.
std::vector<std::pair<uint32_t, uint32_t>> leaf_neighbour_pairs(
    const bsp::BspTree& tree, std::span<const LeafPatch> leaves, double tolerance);

}  // namespace specstream::layout
