// Normal estimation (PCA over kNN) and orientation (viewpoint or spanning-tree propagation).
#include "specstream/normals/normals.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_sort.h>

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>

#include "specstream/core/error.hpp"

namespace specstream::normals {
namespace {

using Clock = std::chrono::steady_clock;
double since(Clock::time_point t) {
  return std::chrono::duration<double>(Clock::now() - t).count();
}

constexpr uint32_t kNone = UINT32_MAX;
constexpr uint32_t kMaxK = 256;

void validate(const NormalParams& p, size_t n) {
  if (p.k < 3 || p.k > kMaxK)
    throw UsageError("normal estimation needs k between 3 and " + std::to_string(kMaxK) +
                     ", got " + std::to_string(p.k));
  if (p.orient_k < 1 || p.orient_k > kMaxK)
    throw UsageError("orient_k must be between 1 and " + std::to_string(kMaxK));
  if (!(p.radius >= 0) || !std::isfinite(p.radius))
    throw UsageError("the neighbour radius must be a finite number >= 0");
  if (p.viewpoint)
    for (double v : *p.viewpoint)
      if (!std::isfinite(v)) throw UsageError("the viewpoint must be finite");
  uint64_t last = 0;
  for (const ViewRange& v : p.views) {
    if (v.begin < last || v.end < v.begin || v.end > n)
      throw UsageError("view ranges must be sorted, disjoint and within the points");
    for (double c : v.position)
      if (!std::isfinite(c)) throw UsageError("a scan position is not finite");
    last = v.end;
  }
}

}  // namespace

bool fit_normal(std::span<const Point> pts, const uint32_t* idx, size_t m, float n[3]) {
  if (m < 3) return false;
  // Relative to the first neighbour, so large coordinates lose no precision.
  const double* o = pts[idx[0]].p;
  double mean[3] = {0, 0, 0};
  for (size_t j = 0; j < m; ++j)
    for (int a = 0; a < 3; ++a) mean[a] += pts[idx[j]].p[a] - o[a];
  for (double& v : mean) v /= double(m);
  Eigen::Matrix3d c = Eigen::Matrix3d::Zero();
  for (size_t j = 0; j < m; ++j) {
    const double* p = pts[idx[j]].p;
    const Eigen::Vector3d d(p[0] - o[0] - mean[0], p[1] - o[1] - mean[1], p[2] - o[2] - mean[2]);
    c.selfadjointView<Eigen::Lower>().rankUpdate(d);
  }
  c.triangularView<Eigen::StrictlyUpper>() = c.transpose();
  const double trace = c.trace();
  if (!(trace > 0) || !std::isfinite(trace)) return false;
  c /= trace;  // scale-free: the closed-form solver works on O(1) entries
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es;
  es.computeDirect(c);
  Eigen::Vector3d v = es.eigenvectors().col(0);
  const double len = v.norm();
  if (!(len > 0) || !std::isfinite(len)) return false;
  v /= len;
  for (int a = 0; a < 3; ++a) n[a] = static_cast<float>(v[a]);
  return true;
}

namespace {

inline double dot(const float* a, const float* b) {
  return double(a[0]) * b[0] + double(a[1]) * b[1] + double(a[2]) * b[2];
}
// How well n_j agrees with n_i, signed. Normally the plain dot product. Where the two
// disagree strongly (|n_i . n_j| < 0.5: a sharp crease such as a roof meeting a wall), n_i is
// first mirrored in the plane bisecting the edge (n_i - 2 (n_i . e) e, e the unit edge
// direction): for a consistent pair across a crease that is near +1, where the plain dot
// product is ~0 and says nothing. It is not used elsewhere because for two near points whose
// offset is mostly noise along the normal, the mirror would flip n_i.
inline double agreement(const Point& a, const Point& b) {
  const double e[3] = {b.p[0] - a.p[0], b.p[1] - a.p[1], b.p[2] - a.p[2]};
  return normal_agreement(a.n, b.n, e);
}

inline void flip(float* n) {
  for (int a = 0; a < 3; ++a) n[a] = -n[a];
}

// Binary min-heap of point ids keyed by (weight, id), with decrease-key.
class IndexedHeap {
 public:
  explicit IndexedHeap(size_t n) : key_(n), pos_(n, kNone) {}
  bool empty() const { return heap_.empty(); }
  bool contains(uint32_t v) const { return pos_[v] != kNone; }
  float key(uint32_t v) const { return key_[v]; }
  void push(uint32_t v, float k) {
    key_[v] = k;
    pos_[v] = static_cast<uint32_t>(heap_.size());
    heap_.push_back(v);
    up(pos_[v]);
  }
  void decrease(uint32_t v, float k) {
    key_[v] = k;
    up(pos_[v]);
  }
  uint32_t pop() {
    const uint32_t v = heap_[0];
    const uint32_t last = heap_.back();
    heap_.pop_back();
    pos_[v] = kNone;
    if (!heap_.empty()) {
      heap_[0] = last;
      pos_[last] = 0;
      down(0);
    }
    return v;
  }

 private:
  bool less(uint32_t a, uint32_t b) const {
    return key_[a] < key_[b] || (key_[a] == key_[b] && a < b);
  }
  void up(uint32_t i) {
    const uint32_t v = heap_[i];
    while (i > 0) {
      const uint32_t p = (i - 1) / 2;
      if (!less(v, heap_[p])) break;
      heap_[i] = heap_[p];
      pos_[heap_[i]] = i;
      i = p;
    }
    heap_[i] = v;
    pos_[v] = i;
  }
  void down(uint32_t i) {
    const uint32_t v = heap_[i];
    const uint32_t n = static_cast<uint32_t>(heap_.size());
    for (;;) {
      uint32_t c = 2 * i + 1;
      if (c >= n) break;
      if (c + 1 < n && less(heap_[c + 1], heap_[c])) ++c;
      if (!less(heap_[c], v)) break;
      heap_[i] = heap_[c];
      pos_[heap_[i]] = i;
      i = c;
    }
    heap_[i] = v;
    pos_[v] = i;
  }
  std::vector<float> key_;
  std::vector<uint32_t> pos_;
  std::vector<uint32_t> heap_;
};

}  // namespace

double normal_agreement(const float na[3], const float nb[3], const double e[3]) {
  const double d = dot(na, nb);
  if (std::fabs(d) >= 0.5) return d;
  const double l2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
  if (!(l2 > 0)) return d;
  const double ae = na[0] * e[0] + na[1] * e[1] + na[2] * e[2];
  const double be = nb[0] * e[0] + nb[1] * e[1] + nb[2] * e[2];
  const double m = std::clamp(d - 2 * ae * be / l2, -1.0, 1.0);
  return std::fabs(m) > std::fabs(d) ? m : d;
}

void estimate_block(std::span<Point> pts, const KnnIndex& index, size_t begin, size_t end,
                    const NormalParams& params, NormalStats& stats,
                    std::vector<uint32_t>* neighbours) {
  validate(params, pts.size());
  if (index.size() != pts.size()) throw Error("the kNN index does not match the points");
  const uint32_t ok = params.orient_k;
  if (neighbours) neighbours->assign((end - begin) * ok, kNone);
  // One extra candidate so a point's orient_k neighbours exclude itself.
  const size_t kq = std::max<size_t>(params.k, size_t(ok) + 1);
  std::atomic<uint64_t> degenerate{0};
  tbb::parallel_for(tbb::blocked_range<size_t>(0, pts.size(), 1024),
                    [&](const tbb::blocked_range<size_t>& r) {
    std::vector<uint32_t> idx(kq);
    std::vector<double> d2(kq);
    uint64_t bad = 0;
    for (size_t t = r.begin(); t < r.end(); ++t) {
      const uint32_t i = index.tree_order(t);  // tree order: neighbouring queries, warm caches
      if (i < begin || i >= end) continue;
      Point& q = pts[i];
      const size_t m = index.query(q.p, kq, params.radius, idx.data(), d2.data());
      if (!fit_normal(pts, idx.data(), std::min<size_t>(m, params.k), q.n)) {
        q.n[0] = q.n[1] = 0;
        q.n[2] = 1;
        ++bad;
      }
      if (neighbours) {
        uint32_t* out = neighbours->data() + (i - begin) * ok;
        uint32_t c = 0;
        for (size_t j = 0; j < m && c < ok; ++j)
          if (idx[j] != i) out[c++] = idx[j];
      }
    }
    degenerate += bad;
  });
  stats.degenerate += degenerate.load();
}

void orient_towards(std::span<Point> pts, const double viewpoint[3], NormalStats& stats) {
  uint64_t grazing = 0;
  for (Point& q : pts) {
    double v[3], len2 = 0;
    for (int a = 0; a < 3; ++a) {
      v[a] = viewpoint[a] - q.p[a];
      len2 += v[a] * v[a];
    }
    const double d = v[0] * q.n[0] + v[1] * q.n[1] + v[2] * q.n[2];
    if (d < 0) flip(q.n);
    if (std::fabs(d) < 0.05 * std::sqrt(len2)) ++grazing;
  }
  stats.by_viewpoint += pts.size();
  stats.unconfident += grazing;
}

void orient_by_propagation(std::span<Point> pts, std::span<const uint32_t> neighbours,
                           uint32_t orient_k, NormalStats& stats,
                           std::vector<uint32_t>* component) {
  const size_t n = pts.size();
  if (component) component->assign(n, kNone);
  if (n == 0) return;
  if (neighbours.size() != n * orient_k)
    throw Error("orientation graph: expected " + std::to_string(orient_k) +
                " neighbours per point");
  // Reverse edges (CSR), so the graph is symmetric: j in knn(i) links i and j both ways.
  std::vector<uint64_t> roff(n + 1, 0);
  for (uint32_t j : neighbours)
    if (j != kNone) ++roff[j + 1];
  for (size_t i = 0; i < n; ++i) roff[i + 1] += roff[i];
  std::vector<uint32_t> rev(roff[n]);
  {
    std::vector<uint64_t> fill(roff.begin(), roff.end() - 1);
    for (size_t i = 0; i < n; ++i)
      for (uint32_t c = 0; c < orient_k; ++c)
        if (uint32_t j = neighbours[i * orient_k + c]; j != kNone)
          rev[fill[j]++] = static_cast<uint32_t>(i);
  }
  // Component roots in order of decreasing height (ties: smaller index).
  std::vector<uint32_t> order(n);
  for (size_t i = 0; i < n; ++i) order[i] = static_cast<uint32_t>(i);
  tbb::parallel_sort(order.begin(), order.end(), [&](uint32_t a, uint32_t b) {
    return pts[a].p[2] > pts[b].p[2] || (pts[a].p[2] == pts[b].p[2] && a < b);
  });

  std::vector<uint8_t> done(n, 0);
  std::vector<uint32_t> parent(n, kNone);
  IndexedHeap heap(n);
  uint64_t unconfident = 0, components = 0, largest = 0;
  size_t cursor = 0;
  auto relax = [&](uint32_t i, uint32_t j) {
    if (done[j]) return;
    const float w = static_cast<float>(1.0 - std::fabs(agreement(pts[i], pts[j])));
    if (!heap.contains(j)) {
      heap.push(j, w);
      parent[j] = i;
    } else if (w < heap.key(j)) {
      heap.decrease(j, w);
      parent[j] = i;
    }
  };
  for (;;) {
    while (cursor < n && done[order[cursor]]) ++cursor;
    if (cursor == n) break;
    const uint32_t root = order[cursor];
    ++components;
    if (pts[root].n[2] < 0) flip(pts[root].n);
    heap.push(root, 0);
    uint64_t size = 0;
    while (!heap.empty()) {
      const uint32_t i = heap.pop();
      done[i] = 1;
      ++size;
      if (component) (*component)[i] = static_cast<uint32_t>(components - 1);
      if (parent[i] != kNone) {
        const double d = agreement(pts[parent[i]], pts[i]);
        if (d < 0) flip(pts[i].n);
        if (std::fabs(d) < 0.5) ++unconfident;
      }
      for (uint32_t c = 0; c < orient_k; ++c)
        if (uint32_t j = neighbours[size_t(i) * orient_k + c]; j != kNone) relax(i, j);
      for (uint64_t e = roff[i]; e < roff[i + 1]; ++e) relax(i, rev[e]);
    }
    largest = std::max(largest, size);
  }
  stats.by_propagation += n;
  stats.unconfident += unconfident;
  stats.components += components;
  stats.minor_component_points += n - largest;
}

void estimate_normals(std::span<Point> pts, const NormalParams& params, NormalStats& stats) {
  validate(params, pts.size());
  const size_t n = pts.size();
  stats.points += n;
  if (n == 0) return;
  // Which points have a viewpoint?
  uint64_t covered = 0;
  for (const ViewRange& v : params.views) covered += v.end - v.begin;
  const bool all_viewed = params.viewpoint || covered == n;
  const bool propagate = params.orient && !all_viewed;

  auto t0 = Clock::now();
  std::vector<uint32_t> graph;
  {
    const KnnIndex index(pts);
    stats.knn_seconds += since(t0);
    t0 = Clock::now();
    estimate_block(pts, index, 0, n, params, stats, propagate ? &graph : nullptr);
    stats.pca_seconds += since(t0);
  }
  if (!params.orient) return;
  t0 = Clock::now();
  if (propagate) {
    orient_by_propagation(pts, graph, params.orient_k, stats);
    stats.by_propagation -= covered;  // those are re-oriented from their viewpoints below
  }
  size_t at = 0;
  for (const ViewRange& v : params.views) {
    if (params.viewpoint && at < v.begin)
      orient_towards(pts.subspan(at, v.begin - at), params.viewpoint->data(), stats);
    orient_towards(pts.subspan(v.begin, v.end - v.begin), v.position, stats);
    at = v.end;
  }
  if (params.viewpoint && at < n) orient_towards(pts.subspan(at), params.viewpoint->data(), stats);
  stats.orient_seconds += since(t0);
}

}  // namespace specstream::normals
