// Exact nearest-neighbour search over a fixed set of 3-D points (a static kd-tree).
//
// Used by cloud-to-cloud comparison: the reference cloud is held in memory as positions only
// (24 bytes a point, plus 8 for the permutation) and queried once per point of the other
// cloud. The answer is exact and deterministic: among points at the same distance the one with
// the smallest index wins, so results never depend on build or query order.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <vector>

namespace specstream::synth {

class KdTree {
 public:
  struct Neighbor {
    size_t index = SIZE_MAX;  // SIZE_MAX when the tree is empty
    double dist2 = 0;
  };

  KdTree() = default;
  explicit KdTree(std::vector<std::array<double, 3>> points);
  size_t size() const { return points_.size(); }
  const std::array<double, 3>& point(size_t i) const { return points_[i]; }
  Neighbor nearest(const std::array<double, 3>& q) const;

 private:
  struct Node {
    // Inner node: split on `axis` at `split`, children nodes_[a] (below) and nodes_[b];
    // leaf: axis == -1 and order_[a, b) are its points.
    int axis;
    double split;
    uint32_t a, b;  // inner: left, right child; leaf: begin, end
  };
  uint32_t build(uint32_t begin, uint32_t end, int depth);

  std::vector<std::array<double, 3>> points_;
  std::vector<uint32_t> order_;
  std::vector<Node> nodes_;
};

}  // namespace specstream::synth
