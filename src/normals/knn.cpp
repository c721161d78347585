// Static kd-tree for exact kNN (see knn.hpp).
#include "specstream/normals/knn.hpp"

#include <tbb/parallel_invoke.h>

#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "specstream/core/error.hpp"

namespace specstream::normals {

KnnIndex::KnnIndex(std::span<const Point> pts) {
  if (pts.size() >= UINT32_MAX) throw Error("a kNN block holds at most 2^32 - 2 points");
  const uint32_t n = static_cast<uint32_t>(pts.size());
  perm_.resize(n);
  for (uint32_t i = 0; i < n; ++i) perm_[i] = i;
  // Depth at which every range has at most kLeaf points.
  uint32_t depth = 0;
  for (uint64_t m = n; m > kLeaf; m = (m + 1) / 2) ++depth;
  nodes_.resize((size_t(2) << depth) - 1);
  xyz_.resize(size_t(n) * 3);
  // Build on a positions copy in point order, then gather into tree order.
  std::vector<double> src(size_t(n) * 3);
  for (uint32_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) src[size_t(i) * 3 + a] = pts[i].p[a];
  xyz_.swap(src);  // build() reads xyz_ by point index
  if (n > 0) build(0, 0, n);
  src.resize(size_t(n) * 3);
  for (uint32_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) src[size_t(i) * 3 + a] = xyz_[size_t(perm_[i]) * 3 + a];
  xyz_.swap(src);
}

void KnnIndex::build(uint32_t node, uint32_t begin, uint32_t end) {
  Node& nd = nodes_[node];
  nd.begin = begin;
  nd.end = end;
  for (int a = 0; a < 3; ++a) {
    nd.lo[a] = HUGE_VAL;
    nd.hi[a] = -HUGE_VAL;
  }
  for (uint32_t i = begin; i < end; ++i) {
    const double* p = &xyz_[size_t(perm_[i]) * 3];
    for (int a = 0; a < 3; ++a) {
      nd.lo[a] = std::min(nd.lo[a], p[a]);
      nd.hi[a] = std::max(nd.hi[a], p[a]);
    }
  }
  if (end - begin <= kLeaf) return;
  int axis = 0;
  for (int a = 1; a < 3; ++a)
    if (nd.hi[a] - nd.lo[a] > nd.hi[axis] - nd.lo[axis]) axis = a;
  const uint32_t mid = begin + (end - begin + 1) / 2;
  // Total order (coordinate, index): the split is a pure function of the input.
  std::nth_element(perm_.begin() + begin, perm_.begin() + mid, perm_.begin() + end,
                   [&](uint32_t x, uint32_t y) {
                     const double a = xyz_[size_t(x) * 3 + axis], b = xyz_[size_t(y) * 3 + axis];
                     return a < b || (a == b && x < y);
                   });
  if (end - begin > 65536)
    tbb::parallel_invoke([&] { build(2 * node + 1, begin, mid); },
                         [&] { build(2 * node + 2, mid, end); });
  else {
    build(2 * node + 1, begin, mid);
    build(2 * node + 2, mid, end);
  }
}

size_t KnnIndex::query(const double q[3], size_t k, double radius, uint32_t* idx,
                       double* d2) const {
  if (k == 0 || perm_.empty()) return 0;
  const double limit = radius > 0 ? radius * radius : HUGE_VAL;
  size_t count = 0;
  auto box_d2 = [&](const Node& nd) {
    double s = 0;
    for (int a = 0; a < 3; ++a) {
      const double t = q[a] < nd.lo[a] ? nd.lo[a] - q[a] : q[a] > nd.hi[a] ? q[a] - nd.hi[a] : 0;
      s += t * t;
    }
    return s;
  };
  struct Item {
    uint32_t node;
    double d2;
  };
  Item stack[128];
  size_t top = 0;
  stack[top++] = {0, box_d2(nodes_[0])};
  while (top > 0) {
    const Item it = stack[--top];
    // A node no nearer than the current k-th is skipped (equal distance may still win a tie).
    if (it.d2 > limit || (count == k && it.d2 > d2[k - 1])) continue;
    const Node& nd = nodes_[it.node];
    if (leaf(it.node)) {
      for (uint32_t i = nd.begin; i < nd.end; ++i) {
        const double* p = &xyz_[size_t(i) * 3];
        const double dx = p[0] - q[0], dy = p[1] - q[1], dz = p[2] - q[2];
        const double d = dx * dx + dy * dy + dz * dz;
        if (d > limit) continue;
        const uint32_t id = perm_[i];
        if (count == k && (d > d2[k - 1] || (d == d2[k - 1] && id > idx[k - 1]))) continue;
        size_t j = count < k ? count++ : k - 1;
        while (j > 0 && (d2[j - 1] > d || (d2[j - 1] == d && idx[j - 1] > id))) {
          d2[j] = d2[j - 1];
          idx[j] = idx[j - 1];
          --j;
        }
        d2[j] = d;
        idx[j] = id;
      }
      continue;
    }
    const uint32_t l = 2 * it.node + 1, r = l + 1;
    const double dl = box_d2(nodes_[l]), dr = box_d2(nodes_[r]);
    if (dl <= dr) {
      stack[top++] = {r, dr};
      stack[top++] = {l, dl};
    } else {
      stack[top++] = {l, dl};
      stack[top++] = {r, dr};
    }
  }
  return count;
}

}  // namespace specstream::normals
