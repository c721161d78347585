// Leaf-patch neighbours by split planes.
//
// Two leaves A, B are neighbours when their boxes, grown by their margins m = tolerance *
// spacing, overlap on every axis (gap_k <= m_A + m_B). Any such pair is separated by the split
// plane of its lowest common ancestor, and both boxes then reach within the margins of that
// plane; so testing, for every internal node, the leaves of its left subtree near the plane
// against the leaves of its right subtree near the plane finds every pair exactly once.
// Subtrees whose box (grown by the largest margin inside) cannot reach the plane are pruned.
// The pairs of one plane are found by a sweep along one in-plane axis over the sorted starts.
#include <tbb/blocked_range.h>
#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>

#include <algorithm>

#include "internal.hpp"

namespace specstream::layout {
namespace {

struct Interval {
  double lo, hi;   // along the sweep axis, grown by the margin
  uint32_t leaf;
  bool right;
};

double gap(const Box3& a, const Box3& b, int k) {
  return std::max(0.0, std::max(a.lo[k], b.lo[k]) - std::min(a.hi[k], b.hi[k]));
}

}  // namespace

std::vector<std::pair<uint32_t, uint32_t>> leaf_neighbour_pairs(
    const bsp::BspTree& tree, std::span<const LeafPatch> leaves, double tolerance) {
  using Pair = std::pair<uint32_t, uint32_t>;
  const size_t nn = tree.nodes.size();
  std::vector<int32_t> leaf_of_node(nn, -1);
  std::vector<double> margin(leaves.size());
  for (size_t l = 0; l < leaves.size(); ++l) {
    leaf_of_node[leaves[l].node] = int32_t(l);
    margin[l] = tolerance * leaves[l].spacing;
  }
  // Largest margin inside each subtree; children have larger ids than parents (BFS order).
  std::vector<double> max_margin(nn, 0.0);
  for (size_t v = nn; v-- > 0;) {
    const auto& node = tree.nodes[v];
    if (node.is_leaf()) {
      max_margin[v] = leaf_of_node[v] >= 0 ? margin[leaf_of_node[v]] : 0.0;
    } else {
      max_margin[v] = std::max(max_margin[node.left], max_margin[node.right]);
    }
  }

  tbb::enumerable_thread_specific<std::vector<Pair>> tls_pairs;
  tbb::enumerable_thread_specific<std::vector<Interval>> tls_iv;
  tbb::enumerable_thread_specific<std::vector<int32_t>> tls_stack;
  tbb::parallel_for(tbb::blocked_range<size_t>(0, nn, 64), [&](const auto& r) {
    auto& out = tls_pairs.local();
    auto& iv = tls_iv.local();
    auto& stack = tls_stack.local();
    for (size_t v = r.begin(); v != r.end(); ++v) {
      const auto& node = tree.nodes[v];
      if (node.is_leaf()) continue;
      const int a = node.axis;
      const double s = node.split;
      const double reach_l = max_margin[node.right];  // what the other side can add
      const double reach_r = max_margin[node.left];
      iv.clear();
      // Sweep along the in-plane axis where the node is longest (fewest 1D overlaps).
      const int b = (a + 1) % 3, c = (a + 2) % 3;
      const int sweep = node.box.extent(b) >= node.box.extent(c) ? b : c;
      auto collect = [&](int32_t root, bool right) {
        stack.clear();
        stack.push_back(root);
        while (!stack.empty()) {
          const int32_t u = stack.back();
          stack.pop_back();
          const auto& un = tree.nodes[u];
          const double mm = max_margin[u];
          const bool reaches = right ? (un.box.lo[a] - mm - reach_r <= s)
                                     : (un.box.hi[a] + mm + reach_l >= s);
          if (!reaches) continue;
          if (un.is_leaf()) {
            const int32_t l = leaf_of_node[u];
            if (l < 0) continue;
            const double m = margin[l];
            iv.push_back({leaves[l].box.lo[sweep] - m, leaves[l].box.hi[sweep] + m, uint32_t(l),
                          right});
          } else {
            stack.push_back(un.right);
            stack.push_back(un.left);
          }
        }
      };
      collect(node.left, false);
      collect(node.right, true);
      std::sort(iv.begin(), iv.end(), [](const Interval& x, const Interval& y) {
        return x.lo < y.lo || (x.lo == y.lo && x.leaf < y.leaf);
      });
      for (size_t i = 0; i < iv.size(); ++i) {
        for (size_t j = i + 1; j < iv.size() && iv[j].lo <= iv[i].hi; ++j) {
          if (iv[i].right == iv[j].right) continue;
          const uint32_t la = iv[i].leaf, lb = iv[j].leaf;
          const double m = margin[la] + margin[lb];
          const Box3& ba = leaves[la].box;
          const Box3& bb = leaves[lb].box;
          if (gap(ba, bb, 0) <= m && gap(ba, bb, 1) <= m && gap(ba, bb, 2) <= m)
            out.emplace_back(std::min(la, lb), std::max(la, lb));
        }
      }
    }
  });
  std::vector<Pair> pairs;
  for (auto& v : tls_pairs) pairs.insert(pairs.end(), v.begin(), v.end());
  std::sort(pairs.begin(), pairs.end());
  pairs.erase(std::unique(pairs.begin(), pairs.end()), pairs.end());
  return pairs;
}

}  // namespace specstream::layout
