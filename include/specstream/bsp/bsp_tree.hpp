// Longest-axis binary space partition over a block of points held in memory.
//
// Every node covers a contiguous range [begin, end) of `order`, a permutation of the input
// indices; a node is split at the median of its points along the longest axis of its (tight)
// bounding box, so both children differ in size by at most one and depth is <= ceil(log2 n).
// Ties on the split coordinate are broken by input index, so the tree is a pure function of
// the input (never of the thread count). The structure is plain vectors of PODs with ids, not
// pointers, so it can be written to disk as is.
//
// The build is breadth first: nodes are numbered level by level, left before right; the nodes
// of one level are split in parallel (TBB), which keeps node numbering deterministic.
#pragma once

#include <cstdint>
#include <functional>
#include <span>
#include <vector>

#include "specstream/geom/box.hpp"
#include "specstream/geom/point.hpp"

namespace specstream::bsp {

struct BspNode {
  Box3 box;               // tight box of the node's point positions
  int axis = -1;          // split axis 0..2, -1 for a leaf
  double split = 0;       // split plane coordinate: left points <= split <= right points
  uint32_t begin = 0, end = 0;  // range in BspTree::order
  int32_t left = -1, right = -1, parent = -1;
  uint32_t depth = 0;
  bool is_leaf() const { return left < 0; }
  uint32_t count() const { return end - begin; }
};

struct BspTree {
  std::vector<BspNode> nodes;   // nodes[0] is the root (if any points); BFS numbering
  std::vector<uint32_t> order;  // input indices in leaf order (leaf ranges are contiguous)
  std::vector<uint32_t> leaves; // node ids of the leaves, in leaf order (ascending begin)
  uint32_t max_depth = 0;       // depth of the deepest node (root = 0)
};

struct BspParams {
  uint32_t leaf_size = 64;   // a node with count <= leaf_size is a leaf (unless overridden)
  uint32_t max_depth = 64;   // safety bound; median splits never need more than log2(n)+1
};

// Optional decision per node: called (possibly from several threads at once, so it must be
// thread-safe) for a node with count <= leaf_size, with its point indices; return true to
// make it a leaf, false to split it further (a node of one point is always a leaf).
using LeafTest = std::function<bool(std::span<const uint32_t> ids, const Box3& box)>;

// Build over all points (positions must be finite; the caller filters). O(n log n).
BspTree build_bsp(std::span<const Point> points, uint32_t leaf_size);
BspTree build_bsp(std::span<const Point> points, const BspParams& params,
                  const LeafTest& accept_leaf = {});

}  // namespace specstream::bsp
