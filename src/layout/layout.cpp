// build_layout: clustering, neighbour graph, merging, final patch records.
#include "specstream/layout/layout.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <Eigen/Cholesky>
#include <Eigen/Geometry>
#include <algorithm>
#include <chrono>
#include <mutex>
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
// Group normals the clustering's test made for the nodes it accepted (each becomes a leaf as
// it is): per leaf its first point, its size, its cone, and `count` normals at `offset` in
// `normals`. The normals take the place of the per-chunk arrays the leaves' groups were made
// in before, so the layout holds no more memory than it did.
struct KeptGroups {
  struct Leaf {
    uint32_t first, points, count;
    uint64_t offset;
    geom::NormalCone cone;
  };
  std::mutex mutex;  // the clustering tests nodes in parallel
  std::vector<Leaf> leaves;
  std::vector<Eigen::Vector3d> normals;

  void keep(std::span<const uint32_t> ids, std::span<const Eigen::Vector3d> groups,
            const geom::NormalCone& cone) {
    std::lock_guard<std::mutex> lock(mutex);
    leaves.push_back({ids[0], uint32_t(ids.size()), uint32_t(groups.size()), normals.size(), cone});
    normals.insert(normals.end(), groups.begin(), groups.end());
  }
  // What was kept for the leaf whose points are `ids`, or null. (A leaf is found by its
  // first point, which no other leaf holds; `leaves` must be sorted by it.)
  const Leaf* find(std::span<const uint32_t> ids) const {
    const auto it = std::lower_bound(leaves.begin(), leaves.end(), ids[0],
                                     [](const Leaf& l, uint32_t x) { return l.first < x; });
    if (it == leaves.end() || it->first != ids[0] || it->points != ids.size()) return nullptr;
    return &*it;
  }
  std::span<const Eigen::Vector3d> groups(const Leaf& l) const {
    return std::span<const Eigen::Vector3d>(normals).subspan(l.offset, l.count);
  }
};

struct GroupScratch {
  std::vector<uint32_t> ids;
  std::vector<double> dev;
  std::vector<std::pair<uint32_t, uint32_t>> stack;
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
  if (p.normal_group_points < 1) throw UsageError("layout: normal_group_points must be >= 1");
  if (!(p.min_group_resultant > 0) || !(p.min_group_resultant <= 1))
    throw UsageError("layout: min_group_resultant must be in (0, 1]");
  if (!(p.group_coherence > 0)) throw UsageError("layout: group_coherence must be > 0");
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
  const double area = std::sqrt(e0 * e1 * e0 * e1 + e0 * e2 * e0 * e2 + e1 * e2 * e1 * e2);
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

// The groups are the leaves of a small BSP over `ids` built with the clustering's own rule
// (median on the longest axis of the tight box, ties on the coordinate broken by index): first
// down to <= normal_group_points points; each such candidate group is then averaged only if
// its normals scatter like noise (no trend over the position, no scatter concentrated in a
// few normals, no opposed normals; docs/layout.md section 2), and otherwise split in halves
// by the same rule, each a candidate in turn. Groups of fewer than kMinAveraged points give
// their raw normals. The partition is a function of the set of ids alone, groups are emitted
// depth first (left first) and every sum runs in ascending id order, so the result depends
// neither on the order of `ids` (which differs between the clustering's test and the final
// leaf) nor on the thread count.
// Sum of squares explained by the least-squares fit on the first P regressors (fixed sizes:
// no allocation per group). A relative ridge keeps degenerate layouts (collinear points)
// solvable.
template <int P>
double explained_variance(const Eigen::Matrix<double, 5, 5>& ata,
                          const Eigen::Matrix<double, 5, 3>& aty) {
  Eigen::Matrix<double, P, P> a = ata.template topLeftCorner<P, P>();
  const Eigen::Matrix<double, P, 3> y = aty.template topRows<P>();
  const double ridge = 1e-12 * a.trace() / P + 1e-300;
  for (int q = 0; q < P; ++q) a(q, q) += ridge;
  const Eigen::Matrix<double, P, 3> coef = a.ldlt().solve(y);
  return (y.transpose() * coef).trace();
}

// Smallest group that is averaged: below it the F test has too few degrees of freedom to tell
// a crease from noise (a 4-point group across a 60-degree crease passes it).
constexpr uint32_t kMinAveraged = 8;
// Ratio of the mean to the median squared deviation above which a group's scatter counts as
// concentrated in a few normals (noise: ~1.4; heavy-tailed estimated normals: up to ~3).
constexpr double kConcentrated = 6;
// Normals of a group all within this angle of their mean (3 degrees) are kept raw untested.
const double kCosAgree = std::cos(3 * M_PI / 180);

bool group_normals(std::span<const uint32_t> ids, std::span<const Point> points,
                   std::span<const Eigen::Vector3d> unit_normals, const LayoutParams& params,
                   std::vector<Eigen::Vector3d>& out) {
  const size_t base = out.size();
  const uint32_t g = std::max<uint32_t>(1, params.normal_group_points);
  if (g == 1) {
    for (uint32_t i : ids) out.push_back(unit_normals[i]);
    return true;
  }
  thread_local GroupScratch s;
  s.ids.assign(ids.begin(), ids.end());
  s.stack.clear();
  s.stack.emplace_back(0u, uint32_t(s.ids.size()));
  const double min_len = params.min_group_resultant;
  auto split = [&](uint32_t b, uint32_t e) {
    uint32_t* first = s.ids.data() + b;
    uint32_t* last = s.ids.data() + e;
    Box3 box;
    for (const uint32_t* q = first; q != last; ++q) box.add(points[*q].p);
    const int axis = box.longest_axis();
    uint32_t* mid = first + (e - b) / 2;
    std::nth_element(first, mid, last, [&](uint32_t x, uint32_t y) {
      const double px = points[x].p[axis], py = points[y].p[axis];
      return px < py || (px == py && x < y);
    });
    return uint32_t(mid - s.ids.data());
  };
  while (!s.stack.empty()) {
    const auto [b, e] = s.stack.back();
    s.stack.pop_back();
    const uint32_t m = e - b;
    if (m > g) {
      const uint32_t mid = split(b, e);
      s.stack.emplace_back(mid, e);  // right after left
      s.stack.emplace_back(b, mid);
      continue;
    }
    if (m < kMinAveraged) {
      std::sort(s.ids.data() + b, s.ids.data() + e);
      for (uint32_t k = b; k < e; ++k) out.push_back(unit_normals[s.ids[k]]);
      continue;
    }
    // Regression of the normals on the in-plane position (F test): under pure noise the p
    // terms of the fit explain about p of the m - 1 degrees of freedom of the scatter, so
    // F = (explained / p) / (residual / (m - 1 - p)) ~ 1. A larger F means the normals turn
    // coherently across the group (curvature, a crease) and averaging would hide it: the
    // group is split in halves, each tested in turn. The fit is linear in the two in-plane
    // coordinates, plus their quadratic terms from 12 points on (normals of a smooth surface
    // sampled over a quarter of a bump's period are far from linear).
    std::sort(s.ids.data() + b, s.ids.data() + e);
    auto position = [&](uint32_t i) {
      return Eigen::Vector3d(points[i].p[0], points[i].p[1], points[i].p[2]);
    };
    Eigen::Vector3d xc = Eigen::Vector3d::Zero(), sum = Eigen::Vector3d::Zero();
    for (uint32_t k = b; k < e; ++k) {
      xc += position(s.ids[k]);
      sum += unit_normals[s.ids[k]];
    }
    xc /= double(m);
    const Eigen::Vector3d nm = sum / double(m);
    // Normals that agree within kAgree need no averaging and no test: they stay raw (exact).
    // On clean surfaces this is most groups, and it saves the fit.
    {
      const double len = sum.norm();
      double min_dot = 1;
      for (uint32_t k = b; k < e && len > 0; ++k)
        min_dot = std::min(min_dot, unit_normals[s.ids[k]].dot(sum) / len);
      if (len > 0 && min_dot >= kCosAgree) {
        for (uint32_t k = b; k < e; ++k) out.push_back(unit_normals[s.ids[k]]);
        continue;
      }
    }
    // In-plane coordinates: any orthonormal pair across the mean normal (the group's normals
    // agree closely enough for their mean to be the plane's normal, or a test below fails).
    const Eigen::Vector3d axis_w =
        nm.squaredNorm() > 1e-24 ? nm.normalized() : Eigen::Vector3d::UnitZ();
    const Eigen::Vector3d eu = axis_w.unitOrthogonal(), ev = axis_w.cross(eu);
    const int p = m >= 12 ? 5 : 2;
    using Vec5 = Eigen::Matrix<double, 5, 1>;
    Eigen::Matrix<double, 5, 5> ata = Eigen::Matrix<double, 5, 5>::Zero();
    Eigen::Matrix<double, 5, 3> aty = Eigen::Matrix<double, 5, 3>::Zero();
    Vec5 mean_row = Vec5::Zero();
    double total = 0;
    auto row_of = [&](uint32_t i) {
      const Eigen::Vector3d dx = position(i) - xc;
      const double u = dx.dot(eu), v = dx.dot(ev);
      Vec5 r;
      r << u, v, u * u, u * v, v * v;
      return r;
    };
    for (uint32_t k = b; k < e; ++k) mean_row += row_of(s.ids[k]);
    mean_row /= double(m);
    for (uint32_t k = b; k < e; ++k) {
      const Vec5 r = row_of(s.ids[k]) - mean_row;
      const Eigen::Vector3d dn = unit_normals[s.ids[k]] - nm;
      ata += r * r.transpose();
      aty += r * dn.transpose();
      total += dn.squaredNorm();
    }
    const double explained = std::clamp(
        p == 5 ? explained_variance<5>(ata, aty) : explained_variance<2>(ata, aty), 0.0, total);
    if (explained > 0 &&
        explained * double(int(m) - 1 - p) > p * params.group_coherence * (total - explained)) {
      const uint32_t mid = split(b, e);
      s.stack.emplace_back(mid, e);
      s.stack.emplace_back(b, mid);
      continue;
    }
    // Scatter concentrated in a few normals while the others agree (a crease, a thin part, a
    // few opposed normals) is no noise: under noise the mean squared deviation is ~1.4 times
    // the median one (chi-square with 2 degrees of freedom), with a few far normals among
    // agreeing ones it is many times larger. Such a group is split like a trend.
    // Opposed normals (more than 120 degrees from the mean; sign-corrected noise stays within
    // ~100) are two sides of something thin, or wrong signs: never averaged either.
    {
      s.dev.clear();
      const double nm_len2 = nm.squaredNorm();
      bool opposed = false;
      for (uint32_t k = b; k < e; ++k) {
        s.dev.push_back((unit_normals[s.ids[k]] - nm).squaredNorm());
        const double d = unit_normals[s.ids[k]].dot(nm);
        opposed |= d < 0 && d * d > 0.25 * nm_len2;
      }
      std::nth_element(s.dev.begin(), s.dev.begin() + m / 2, s.dev.end());
      const double median = s.dev[m / 2];
      if (opposed || total > kConcentrated * median * double(m)) {
        const uint32_t mid = split(b, e);
        s.stack.emplace_back(mid, e);
        s.stack.emplace_back(b, mid);
        continue;
      }
    }
    const double len = sum.norm();
    if (!(len >= min_len * double(m))) {
      out.resize(base);
      for (uint32_t i : ids) out.push_back(unit_normals[i]);
      return false;
    }
    out.push_back(sum / len);
  }
  return true;
}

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

  // 1. Clustering: the BSP stops at the first node of <= leaf_max points whose group normals'
  // cone holds.
  auto t0 = Clock::now();
  const double max_half = 0.5 * params.max_aperture;
  bsp::BspParams bp;
  bp.leaf_size = params.leaf_max;
  // An accepted node becomes a leaf as it is, so the group normals its test made are the
  // leaf's: they are kept instead of being made a second time below.
  // A leaf has at most one group normal per point, so `normals` never grows past n (reserved,
  // not touched: only what is kept is paged in).
  KeptGroups kept;
  kept.normals.reserve(n);
  auto accept = [&](std::span<const uint32_t> ids, const Box3&) {
    ConeScratch& s = cone_scratch();
    s.buf.clear();
    if (!group_normals(ids, points, normals, params, s.buf)) return false;
    const geom::NormalCone cone = s.solver.cone(s.buf);
    if (!(cone.half_angle <= max_half)) return false;
    kept.keep(ids, s.buf, cone);
    return true;
  };
  out.bsp = bsp::build_bsp(points, bp, accept);
  const bsp::BspTree& tree = out.bsp;
  std::sort(kept.leaves.begin(), kept.leaves.end(),
            [](const KeptGroups::Leaf& a, const KeptGroups::Leaf& b) { return a.first < b.first; });

  std::vector<Eigen::Vector3d> pos_ord;
  resize_with_huge_pages(pos_ord, n);
  tbb::parallel_for(tbb::blocked_range<size_t>(0, n, 1 << 14), [&](const auto& r) {
    for (size_t k = r.begin(); k != r.end(); ++k) {
      const uint32_t i = tree.order[k];
      pos_ord[k] = Eigen::Vector3d(points[i].p[0], points[i].p[1], points[i].p[2]);
    }
  });
  const uint32_t nleaves = uint32_t(tree.leaves.size());
  out.leaves.resize(nleaves);
  // Group normals of the leaves, in leaf order. Most leaves have theirs from the clustering's
  // test; the others (accepted without the test: one point, or the depth guard; they may fall
  // back to raw normals) make theirs in fixed chunks of leaves (never derived from the thread
  // count), into chunk-local arrays. Counts first, then every leaf's normals are copied to
  // their place.
  auto leaf_ids = [&](uint32_t l) {
    const auto& nd = tree.nodes[tree.leaves[l]];
    return std::span<const uint32_t>(tree.order).subspan(nd.begin, nd.count());
  };
  std::vector<const KeptGroups::Leaf*> kept_of(nleaves);
  {
    constexpr uint32_t kChunk = 512;
    const uint32_t nchunks = (nleaves + kChunk - 1) / kChunk;
    std::vector<std::vector<Eigen::Vector3d>> chunk_groups(nchunks);
    std::vector<uint64_t> chunk_offset(nchunks + 1, 0);
    tbb::parallel_for(tbb::blocked_range<uint32_t>(0, nchunks, 1), [&](const auto& r) {
      for (uint32_t c = r.begin(); c != r.end(); ++c) {
        std::vector<Eigen::Vector3d>& buf = chunk_groups[c];
        uint64_t count = 0;
        for (uint32_t l = c * kChunk; l < std::min(nleaves, (c + 1) * kChunk); ++l) {
          const std::span<const uint32_t> ids = leaf_ids(l);
          kept_of[l] = kept.find(ids);
          if (kept_of[l]) {
            count += kept_of[l]->count;
            continue;
          }
          out.leaves[l].group_begin = uint32_t(buf.size());  // in buf, for now
          group_normals(ids, points, normals, params, buf);
          out.leaves[l].group_end = uint32_t(buf.size());
          count += out.leaves[l].group_end - out.leaves[l].group_begin;
        }
        chunk_offset[c + 1] = count;
      }
    });
    for (uint32_t c = 0; c < nchunks; ++c) chunk_offset[c + 1] += chunk_offset[c];
    if (chunk_offset[nchunks] > UINT32_MAX)
      throw UsageError("layout: block too large for 32-bit ids");
    resize_with_huge_pages(out.group_normals, chunk_offset[nchunks]);
    tbb::parallel_for(tbb::blocked_range<uint32_t>(0, nchunks, 1), [&](const auto& r) {
      for (uint32_t c = r.begin(); c != r.end(); ++c) {
        uint64_t at = chunk_offset[c];
        for (uint32_t l = c * kChunk; l < std::min(nleaves, (c + 1) * kChunk); ++l) {
          LeafPatch& lp = out.leaves[l];
          const auto from = kept_of[l]
                                ? kept.groups(*kept_of[l])
                                : std::span<const Eigen::Vector3d>(chunk_groups[c])
                                      .subspan(lp.group_begin, lp.group_end - lp.group_begin);
          std::copy(from.begin(), from.end(), out.group_normals.begin() + std::ptrdiff_t(at));
          lp.group_begin = uint32_t(at);
          at += from.size();
          lp.group_end = uint32_t(at);
        }
        std::vector<Eigen::Vector3d>().swap(chunk_groups[c]);
      }
    });
    out.stats.normal_groups = chunk_offset[nchunks];
  }
  std::vector<Eigen::Vector3d>().swap(kept.normals);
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
      lp.cone = kept_of[l]
                    ? kept_of[l]->cone
                    : s.solver.cone(std::span<const Eigen::Vector3d>(out.group_normals)
                                        .subspan(lp.group_begin, lp.group_end - lp.group_begin));
      lp.spacing = spacing_of(tree, lp.node);
    }
  });
  std::vector<Eigen::Vector3d>().swap(normals);  // only group normals are used from here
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
  detail::MergeInput mi{out.group_normals,   pos_ord,     out.leaves, out.leaf_neighbour_offsets,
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
          c += pos_ord[k];
        }
        s.buf.insert(s.buf.end(), out.group_normals.begin() + lp.group_begin,
                     out.group_normals.begin() + lp.group_end);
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
      P.neighbours.erase(std::unique(P.neighbours.begin(), P.neighbours.end()), P.neighbours.end());
      for (uint32_t i : P.points) out.home_patch[i] = pid;
    }
  });
  out.stats.patches = npatches;
  out.stats.seconds_merging = seconds_since(t0);
  out.stats.seconds_total = seconds_since(t_start);
  return out;
}

}  // namespace specstream::layout
