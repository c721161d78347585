// Breadth-first longest-axis median BSP build (see bsp_tree.hpp).
//
// Points are copied once into a compact work array of (position, index) items so that the
// median selection (nth_element) and the box scans run over contiguous memory instead of
// chasing indices into the 48-byte point records. Each level's nodes are split in parallel;
// children are then numbered serially in frontier order, so numbering never depends on how
// the work was scheduled.
#include "specstream/bsp/bsp_tree.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_reduce.h>

#include <algorithm>

namespace specstream::bsp {
namespace {

struct Item {
  double p[3];
  uint32_t idx;
};

Box3 box_of(const Item* b, const Item* e) {
  Box3 box;
  for (const Item* it = b; it != e; ++it) box.add(it->p);
  return box;
}

// Whether [b, e) is split at mid in the (coordinate on `axis`, index) order: every point of
// [b, mid) before every point of [mid, e). left_hi and right_lo are the halves' extremes on
// the axis; only points at a shared extreme need their indices compared.
bool split_at(const Item* b, const Item* mid, const Item* e, int axis, double left_hi,
              double right_lo) {
  if (left_hi < right_lo) return true;
  if (left_hi > right_lo) return false;
  uint32_t left_last = 0, right_first = UINT32_MAX;
  for (const Item* it = b; it != mid; ++it)
    if (it->p[axis] == left_hi) left_last = std::max(left_last, it->idx);
  for (const Item* it = mid; it != e; ++it)
    if (it->p[axis] == right_lo) right_first = std::min(right_first, it->idx);
  return left_last < right_first;
}

// True when [b, e) is certainly not split at mid: one of the first few points of the lower
// half comes after one of the first few of the upper half in the (coordinate, index) order.
bool probe_unsplit(const Item* b, const Item* mid, const Item* e, int axis) {
  const ptrdiff_t k = std::min<ptrdiff_t>({8, mid - b, e - mid});
  auto after = [axis](const Item& x, const Item& y) {
    return x.p[axis] > y.p[axis] || (x.p[axis] == y.p[axis] && x.idx > y.idx);
  };
  const Item* top = b;
  const Item* bottom = mid;
  for (ptrdiff_t i = 1; i < k; ++i) {
    if (after(b[i], *top)) top = b + i;
    if (after(*bottom, mid[i])) bottom = mid + i;
  }
  return after(*top, *bottom);
}

struct SplitResult {
  bool split = false;
  int axis = -1;
  double split_value = 0;
  Box3 left_box, right_box;
};

}  // namespace

BspTree build_bsp(std::span<const Point> points, uint32_t leaf_size) {
  BspParams p;
  p.leaf_size = leaf_size;
  return build_bsp(points, p, {});
}

BspTree build_bsp(std::span<const Point> points, const BspParams& params,
                  const LeafTest& accept_leaf) {
  BspTree tree;
  const size_t n = points.size();
  if (n == 0) return tree;
  const uint32_t leaf_size = std::max<uint32_t>(1, params.leaf_size);

  std::vector<Item> items(n);
  tree.order.resize(n);
  tbb::parallel_for(tbb::blocked_range<size_t>(0, n, 1 << 14), [&](const auto& r) {
    for (size_t i = r.begin(); i != r.end(); ++i) {
      items[i] = Item{{points[i].p[0], points[i].p[1], points[i].p[2]}, uint32_t(i)};
    }
  });
  // Min/max are exact, so the parallel reduction is deterministic.
  const Box3 root_box = tbb::parallel_reduce(
      tbb::blocked_range<size_t>(0, n, 1 << 14), Box3{},
      [&](const auto& r, Box3 b) {
        for (size_t i = r.begin(); i != r.end(); ++i) b.add(items[i].p);
        return b;
      },
      [](Box3 a, const Box3& b) {
        a.add(b);
        return a;
      });

  BspNode root;
  root.box = root_box;
  root.begin = 0;
  root.end = uint32_t(n);
  tree.nodes.push_back(root);

  std::vector<uint32_t> frontier{0}, next_frontier;
  std::vector<SplitResult> results;
  while (!frontier.empty()) {
    results.assign(frontier.size(), SplitResult{});
    tbb::parallel_for(tbb::blocked_range<size_t>(0, frontier.size(), 1), [&](const auto& r) {
      for (size_t f = r.begin(); f != r.end(); ++f) {
        const BspNode& node = tree.nodes[frontier[f]];
        const uint32_t count = node.count();
        if (count <= 1 || node.depth >= params.max_depth) continue;
        if (count <= leaf_size) {
          if (!accept_leaf) continue;
          for (uint32_t i = node.begin; i < node.end; ++i) tree.order[i] = items[i].idx;
          if (accept_leaf(std::span<const uint32_t>(tree.order.data() + node.begin, count),
                          node.box))
            continue;
        }
        // Coincident points have zero extent on every axis; the (coordinate, index) order
        // still splits them in half, so they cannot recurse beyond log2(count) levels.
        const int axis = node.box.longest_axis();
        Item* b = items.data() + node.begin;
        Item* e = items.data() + node.end;
        Item* mid = b + count / 2;
        // One comparator per axis: the coordinate's offset is then a constant (the same
        // comparisons in the same order, so the same arrangement as with a runtime axis).
        auto select = [&]<int A>() {
          std::nth_element(b, mid, e, [](const Item& x, const Item& y) {
            return x.p[A] < y.p[A] || (x.p[A] == y.p[A] && x.idx < y.idx);
          });
        };
        SplitResult& res = results[f];
        res.split = true;
        res.axis = axis;
        // Points that come in the leaf order of a BSP built by this rule (a store's blocks
        // do) are already split at every node above that tree's leaf size: then the two
        // halves are the selection's halves and it is skipped. (The selection would have
        // reordered the points inside each half; skipped, the leaves are the same point sets
        // in another order.) A look at the first few points of each half settles most
        // other inputs before the halves' boxes are made for the full check.
        bool split = !probe_unsplit(b, mid, e, axis);
        if (split) {
          res.left_box = box_of(b, mid);
          res.right_box = box_of(mid, e);
          split = split_at(b, mid, e, axis, res.left_box.hi[axis], res.right_box.lo[axis]);
        }
        if (!split) {
          if (axis == 0)
            select.template operator()<0>();
          else if (axis == 1)
            select.template operator()<1>();
          else
            select.template operator()<2>();
          res.left_box = box_of(b, mid);
          res.right_box = box_of(mid, e);
        }
        res.split_value = 0.5 * (res.left_box.hi[axis] + res.right_box.lo[axis]);
      }
    });
    next_frontier.clear();
    for (size_t f = 0; f < frontier.size(); ++f) {
      const SplitResult& res = results[f];
      if (!res.split) continue;
      const uint32_t id = frontier[f];
      const uint32_t begin = tree.nodes[id].begin, end = tree.nodes[id].end;
      const uint32_t mid = begin + (end - begin) / 2;
      const uint32_t depth = tree.nodes[id].depth + 1;
      BspNode l, r;
      l.box = res.left_box;
      l.begin = begin;
      l.end = mid;
      l.parent = int32_t(id);
      l.depth = depth;
      r.box = res.right_box;
      r.begin = mid;
      r.end = end;
      r.parent = int32_t(id);
      r.depth = depth;
      const auto li = int32_t(tree.nodes.size());
      tree.nodes.push_back(l);
      tree.nodes.push_back(r);
      BspNode& node = tree.nodes[id];
      node.axis = res.axis;
      node.split = res.split_value;
      node.left = li;
      node.right = li + 1;
      next_frontier.push_back(uint32_t(li));
      next_frontier.push_back(uint32_t(li + 1));
      tree.max_depth = std::max(tree.max_depth, depth);
    }
    frontier.swap(next_frontier);
  }

  tbb::parallel_for(tbb::blocked_range<size_t>(0, n, 1 << 14), [&](const auto& r) {
    for (size_t i = r.begin(); i != r.end(); ++i) tree.order[i] = items[i].idx;
  });
  for (uint32_t id = 0; id < tree.nodes.size(); ++id)
    if (tree.nodes[id].is_leaf()) tree.leaves.push_back(id);
  std::sort(tree.leaves.begin(), tree.leaves.end(),
            [&](uint32_t a, uint32_t b) { return tree.nodes[a].begin < tree.nodes[b].begin; });
  return tree;
}

}  // namespace specstream::bsp
