// Exact k-nearest-neighbour queries over a fixed block of points (a static kd-tree).
//
// Normal estimation asks for the k nearest neighbours of every point of a block, so the index
// is built once per block and queried in parallel. Positions are copied in tree order (leaves
// are contiguous, so a query touches few cache lines) and every node keeps its bounding box
// for pruning. Answers are exact and deterministic: neighbours come sorted by distance, ties
// broken by the smaller point index, so the result never depends on the traversal or on
// which thread asked.
#pragma once

#include <cstddef>
#include <cstdint>
#include <span>
#include <vector>

#include "specstream/geom/point.hpp"

namespace specstream::normals {

class KnnIndex {
 public:
  KnnIndex() = default;
  // Indexes pts (positions only; the span need not outlive the index). At most 2^32 - 1 points.
  explicit KnnIndex(std::span<const Point> pts);

  size_t size() const { return perm_.size(); }

  // The up-to-k nearest points to q (q itself included if it is one of the points), nearest
  // first, written to idx[0..) (point indices) and d2[0..) (squared distances); with
  // radius > 0 only points within `radius` count. Returns how many were found.
  size_t query(const double q[3], size_t k, double radius, uint32_t* idx, double* d2) const;

  // Point index of the i-th position in tree order (iterating in this order gives each
  // thread nearby queries, which is how the estimator walks a block).
  uint32_t tree_order(size_t i) const { return perm_[i]; }

 private:
  // Implicit complete tree: node i has children 2i+1 and 2i+2; a node splits its range in
  // two halves by count (median on its widest axis), so the shape depends on the count only
  // and subtrees can be built in parallel into preallocated slots.
  struct Node {
    double lo[3], hi[3];
    uint32_t begin, end;  // range in tree order
  };
  void build(uint32_t node, uint32_t begin, uint32_t end);
  bool leaf(uint32_t node) const { return nodes_[node].end - nodes_[node].begin <= kLeaf; }

  static constexpr uint32_t kLeaf = 12;
  std::vector<double> xyz_;     // positions in tree order, 3 per point
  std::vector<uint32_t> perm_;  // tree order -> point index
  std::vector<Node> nodes_;
};

}  // namespace specstream::normals
