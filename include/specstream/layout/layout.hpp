// Patch layout for a block of points in memory: clustering into leaf patches, the leaf-patch
// neighbour graph, and merging of neighbouring patches by the quality metric Phi.
//
// 1. Clustering: a longest-axis BSP is built top-down; a node becomes a leaf patch as soon as
//    it has <= leaf_max points and its normals fit in a cone of aperture <= max_aperture
//    (otherwise it is split further, down to single points). Leaf patches are thus the maximal
//    BSP subtrees of <= leaf_max points that satisfy the normal cone condition.
// 2. Neighbours: for every split plane, the leaf patches on either side whose boxes reach the
//    plane are collected and their boxes, projected onto the plane, are tested for overlap
//    (sort and sweep), with a tolerance of `neighbour_tolerance` local point spacings.
// 3. Merging: a priority queue of neighbouring pairs ordered by
//    Phi = Phi_Size * Phi_NC * Phi_B * Phi_Reg (lowest first) merges pairs whose union still
//    satisfies the cone condition and the size / extent caps, until no pair is left. It runs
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
  geom::NormalCone cone;             // exact cone of the points' normals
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
  geom::NormalCone cone;
  Box3 box;
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
  double spacing = 0;            // local point spacing estimate used for the neighbour test
  uint32_t patch = 0;            // final patch id
};

struct LayoutStats {
  uint64_t points = 0;
  uint32_t leaf_patches = 0;
  uint32_t leaves_below_min = 0;   // leaf patches smaller than leaf_min (cone splits, tails)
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
// Leaf-patch neighbour pairs (a < b), sorted, from the clustering tree and leaf boxes.
std::vector<std::pair<uint32_t, uint32_t>> leaf_neighbour_pairs(
    const bsp::BspTree& tree, std::span<const LeafPatch> leaves, double tolerance);

}  // namespace specstream::layout
