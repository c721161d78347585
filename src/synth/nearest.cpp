// Static kd-tree for exact nearest-neighbour queries (see nearest.hpp).
#include "specstream/synth/nearest.hpp"

#include <algorithm>
#include <limits>
#include <numeric>

#include "specstream/core/error.hpp"

namespace specstream::synth {
namespace {
constexpr uint32_t kLeafSize = 12;
}

KdTree::KdTree(std::vector<std::array<double, 3>> points) : points_(std::move(points)) {
  if (points_.size() >= std::numeric_limits<uint32_t>::max())
    throw Error("reference cloud too large for the nearest-neighbour index (over 4G points)");
  order_.resize(points_.size());
  std::iota(order_.begin(), order_.end(), 0u);
  nodes_.reserve(2 * points_.size() / kLeafSize + 2);
  if (!points_.empty()) build(0, static_cast<uint32_t>(points_.size()), 0);
}

uint32_t KdTree::build(uint32_t begin, uint32_t end, int depth) {
  const uint32_t id = static_cast<uint32_t>(nodes_.size());
  nodes_.push_back({-1, 0, begin, end});
  if (end - begin <= kLeafSize || depth > 60) return id;
  // Split the widest extent at the median; ties in the coordinate are ordered by index so
  // the tree is a pure function of the input.
  double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
  for (uint32_t i = begin; i < end; ++i)
    for (int k = 0; k < 3; ++k) {
      lo[k] = std::min(lo[k], points_[order_[i]][k]);
      hi[k] = std::max(hi[k], points_[order_[i]][k]);
    }
  int axis = 0;
  for (int k = 1; k < 3; ++k)
    if (hi[k] - lo[k] > hi[axis] - lo[axis]) axis = k;
  if (!(hi[axis] > lo[axis])) return id;  // all points equal: keep as one leaf
  const uint32_t mid = begin + (end - begin) / 2;
  std::nth_element(order_.begin() + begin, order_.begin() + mid, order_.begin() + end,
                   [&](uint32_t a, uint32_t b) {
                     const double ca = points_[a][axis], cb = points_[b][axis];
                     return ca < cb || (ca == cb && a < b);
                   });
  const double split = points_[order_[mid]][axis];
  const uint32_t left = build(begin, mid, depth + 1);
  const uint32_t right = build(mid, end, depth + 1);
  nodes_[id] = {axis, split, left, right};
  return id;
}

KdTree::Neighbor KdTree::nearest(const std::array<double, 3>& q) const {
  Neighbor best;
  if (nodes_.empty()) return best;
  best.dist2 = std::numeric_limits<double>::infinity();
  // Explicit stack of (node, lower bound on squared distance to its cell along the split).
  struct Item {
    uint32_t node;
    double bound;
  };
  Item stack[128];
  int top = 0;
  stack[top++] = {0, 0.0};
  while (top > 0) {
    const Item it = stack[--top];
    if (it.bound > best.dist2) continue;
    const Node& nd = nodes_[it.node];
    if (nd.axis < 0) {
      for (uint32_t i = nd.a; i < nd.b; ++i) {
        const uint32_t j = order_[i];
        const auto& p = points_[j];
        const double dx = p[0] - q[0], dy = p[1] - q[1], dz = p[2] - q[2];
        const double d2 = dx * dx + dy * dy + dz * dz;
        if (d2 < best.dist2 || (d2 == best.dist2 && j < best.index)) best = {j, d2};
      }
      continue;
    }
    // Points equal to the split value can lie on either side, so the far side is visited
    // whenever its bound does not exceed the best (ties must be seen to pick the lowest index).
    const double diff = q[nd.axis] - nd.split;
    const uint32_t near_child = diff < 0 ? nd.a : nd.b;
    const uint32_t far_child = diff < 0 ? nd.b : nd.a;
    stack[top++] = {far_child, std::max(it.bound, diff * diff)};
    stack[top++] = {near_child, it.bound};
  }
  return best;
}

}  // namespace specstream::synth
