// Local point spacing (hashed uniform grid, k nearest neighbours) and the splat renderer.
#include <tbb/blocked_range.h>
#include <Eigen/Eigenvalues>
#include <tbb/parallel_for.h>
#include <tbb/parallel_sort.h>

#include <algorithm>
#include <atomic>
#include <bit>
#include <cmath>
#include <cstring>
#include <memory>

#include "specstream/core/error.hpp"
#include "specstream/geom/box.hpp"
#include "specstream/render/render.hpp"

namespace specstream::render {
namespace {

constexpr int kCellBits = 21;
constexpr int64_t kCellMax = (int64_t(1) << kCellBits) - 1;
constexpr int64_t kMaxShell = 8;  // neighbour search gives up beyond 8 cells

// Points sorted by cell, and an open-addressing table from cell key to its range.
class CellGrid {
 public:
  CellGrid(std::span<const Point> points, const Box3& box, double cell) : points_(points) {
    cell_ = cell;
    for (int k = 0; k < 3; ++k) lo_[k] = box.lo[k];
    entries_.reserve(points.size());
    for (uint32_t i = 0; i < points.size(); ++i)
      if (finite_position(points[i])) entries_.push_back({key_of(points[i].p), i});
    tbb::parallel_sort(entries_.begin(), entries_.end(), [](const Entry& a, const Entry& b) {
      return a.key != b.key ? a.key < b.key : a.index < b.index;
    });
    // Positions copied in cell order: a query then reads contiguous memory instead of one
    // cache miss per candidate (input order is often random, e.g. generated scans).
    pos_.resize(entries_.size());
    for (size_t e = 0; e < entries_.size(); ++e)
      for (int k = 0; k < 3; ++k) pos_[e][k] = points[entries_[e].index].p[k];
    size_t cells = 0;
    for (size_t i = 0; i < entries_.size(); ++i)
      if (i == 0 || entries_[i].key != entries_[i - 1].key) ++cells;
    cells_ = cells;
    size_t cap = 16;
    while (cap < 2 * cells + 1) cap <<= 1;
    mask_ = cap - 1;
    slots_.assign(cap, Slot{});
    for (size_t i = 0; i < entries_.size();) {
      size_t j = i + 1;
      while (j < entries_.size() && entries_[j].key == entries_[i].key) ++j;
      size_t s = hash(entries_[i].key) & mask_;
      while (slots_[s].end != 0) s = (s + 1) & mask_;
      slots_[s] = {entries_[i].key, uint32_t(i), uint32_t(j)};
      i = j;
    }
  }

  size_t cells() const { return cells_; }

  void cell_of(const double p[3], int64_t c[3]) const {
    for (int k = 0; k < 3; ++k)
      c[k] = std::clamp<int64_t>(int64_t(std::floor((p[k] - lo_[k]) / cell_)), 0, kCellMax);
  }
  static uint64_t pack(const int64_t c[3]) {
    return (uint64_t(c[0]) << (2 * kCellBits)) | (uint64_t(c[1]) << kCellBits) | uint64_t(c[2]);
  }
  uint64_t key_of(const double p[3]) const {
    int64_t c[3];
    cell_of(p, c);
    return pack(c);
  }

  // Points in cell order: entry e is input point index(e) at position pos(e).
  size_t size() const { return entries_.size(); }
  uint32_t index(size_t e) const { return entries_[e].index; }
  const std::array<double, 3>& pos(size_t e) const { return pos_[e]; }

  // Calls f(index, position) for every point in the cell (none if the cell is empty).
  template <class F>
  void for_cell(uint64_t key, F&& f) const {
    size_t s = hash(key) & mask_;
    while (slots_[s].end != 0) {
      if (slots_[s].key == key) {
        for (uint32_t e = slots_[s].begin; e < slots_[s].end; ++e)
          f(entries_[e].index, pos_[e]);
        return;
      }
      s = (s + 1) & mask_;
    }
  }

 private:
  struct Entry {
    uint64_t key;
    uint32_t index;
  };
  struct Slot {
    uint64_t key = 0;
    uint32_t begin = 0, end = 0;  // end == 0: empty slot
  };
  static uint64_t hash(uint64_t k) {  // full 64-bit finaliser: cell keys are very regular
    k ^= k >> 33;
    k *= 0xff51afd7ed558ccdULL;
    k ^= k >> 33;
    k *= 0xc4ceb9fe1a85ec53ULL;
    k ^= k >> 33;
    return k;
  }

  std::span<const Point> points_;
  double cell_ = 1, lo_[3] = {0, 0, 0};
  std::vector<Entry> entries_;
  std::vector<std::array<double, 3>> pos_;
  std::vector<Slot> slots_;
  size_t mask_ = 0, cells_ = 0;
};

}  // namespace

LocalGeometry local_geometry(std::span<const Point> points, int k, bool normals) {
  k = std::clamp(k, 1, 32);
  LocalGeometry out;
  out.spacing.assign(points.size(), 0.0f);
  if (normals) out.normals.assign(points.size(), {0.0f, 0.0f, 0.0f});
  Box3 box;
  size_t finite = 0;
  for (const Point& q : points)
    if (finite_position(q)) box.add(q.p), ++finite;
  if (finite < 2) {
    const double s = finite == 0 ? 1.0 : std::max(box.diagonal(), 1e-9);
    std::fill(out.spacing.begin(), out.spacing.end(), float(s));
    out.global = s;
    return out;
  }
  const double diag = std::max(box.diagonal(), 1e-12);
  const double span = std::max({box.extent(0), box.extent(1), box.extent(2)});
  // Global spacing from the occupied area: a surface crosses about 1.5 A / c^2 cells of size c
  // (the mean of |nx| + |ny| + |nz| over directions). Start coarse-ish and grow the cell while
  // most cells hold a single point (then occupancy no longer measures area).
  double c0 = 2 * diag / std::sqrt(double(finite));
  double s0 = c0;
  for (int attempt = 0; attempt < 6; ++attempt) {
    c0 = std::max(c0, span / double(kCellMax));
    CellGrid coarse(points, box, c0);
    const double area = double(coarse.cells()) * c0 * c0 / 1.5;
    s0 = std::sqrt(area / double(finite));
    if (coarse.cells() * 2 < finite) break;
    c0 *= 2;
  }
  // Cells a little larger than r_k ~ sqrt(k / pi) spacings, so the k nearest neighbours of a
  // point are nearly always found within the 3x3x3 block around it, yet the block holds few
  // candidates (~50 for k = 8).
  const double cell =
      std::max(1.5 * s0 * std::sqrt(double(k) / M_PI), span / double(kCellMax));
  CellGrid grid(points, box, cell);
  const double to_spacing = std::sqrt(M_PI / double(k));
  for (size_t i = 0; i < points.size(); ++i)
    if (!finite_position(points[i])) out.spacing[i] = std::numeric_limits<float>::quiet_NaN();
  // Queries in cell order, so consecutive queries search the same cells (cache-friendly).
  tbb::parallel_for(tbb::blocked_range<size_t>(0, grid.size(), 4096), [&](const auto& r) {
    double best[32];
    uint32_t best_id[32];
    for (size_t e = r.begin(); e != r.end(); ++e) {
      const uint32_t i = grid.index(e);
      const Point& q = points[i];
      int found = 0;
      int64_t c[3];
      grid.cell_of(q.p, c);
      auto visit = [&](uint32_t j, const std::array<double, 3>& pj) {
        if (j == i) return;
        const double ex = pj[0] - q.p[0], ey = pj[1] - q.p[1], ez = pj[2] - q.p[2];
        const double d2 = ex * ex + ey * ey + ez * ez;
        int m;
        if (found < k) {
          m = found++;
        } else if (d2 < best[k - 1] || (d2 == best[k - 1] && j < best_id[k - 1])) {
          m = k - 1;
        } else {
          return;
        }
        // Insertion keeps (distance, index) order, so ties never depend on visit order.
        while (m > 0 && (best[m - 1] > d2 || (best[m - 1] == d2 && best_id[m - 1] > j))) {
          best[m] = best[m - 1], best_id[m] = best_id[m - 1], --m;
        }
        best[m] = d2, best_id[m] = j;
      };
      // Shells of cells at Chebyshev distance R = 0, 1, 2, ...: every point not yet visited is
      // at least R cells away, so once the k-th distance is <= R * cell the answer is exact.
      // Sparse regions (far below the median density) just search further out.
      for (int64_t R = 0; R <= kMaxShell; ++R) {
        for (int64_t dz = -R; dz <= R; ++dz)
          for (int64_t dy = -R; dy <= R; ++dy)
            for (int64_t dx = -R; dx <= R; ++dx) {
              if (std::max({std::abs(dx), std::abs(dy), std::abs(dz)}) != R) continue;
              const int64_t n[3] = {c[0] + dx, c[1] + dy, c[2] + dz};
              if (n[0] < 0 || n[1] < 0 || n[2] < 0 || n[0] > kCellMax || n[1] > kCellMax ||
                  n[2] > kCellMax)
                continue;
              grid.for_cell(CellGrid::pack(n), visit);
            }
        if (found >= k && best[k - 1] <= double(R * R) * cell * cell) break;
      }
      // Duplicate points (distance 0) would claim infinite density; floor at a tiny length.
      out.spacing[i] = found < k ? std::numeric_limits<float>::quiet_NaN()
                                 : float(std::max(std::sqrt(best[k - 1]) * to_spacing, 1e-9 * diag));
      if (normals && found >= 2) {
        // Plane fit to the point and its neighbours: the normal is the covariance's smallest
        // eigenvector (positions relative to the point, so large coordinates lose nothing).
        Eigen::Vector3d mean = Eigen::Vector3d::Zero();
        Eigen::Vector3d d[33];
        d[0].setZero();
        for (int m = 0; m < found; ++m) {
          const Point& p = points[best_id[m]];
          d[m + 1] = Eigen::Vector3d(p.p[0] - q.p[0], p.p[1] - q.p[1], p.p[2] - q.p[2]);
          mean += d[m + 1];
        }
        mean /= double(found + 1);
        Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
        for (int m = 0; m <= found; ++m) cov += (d[m] - mean) * (d[m] - mean).transpose();
        Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig;
        eig.computeDirect(cov);
        const Eigen::Vector3d nv = eig.eigenvectors().col(0);
        if (nv.allFinite()) out.normals[i] = {float(nv[0]), float(nv[1]), float(nv[2])};
      }
    }
  });
  double median = quantile(out.spacing, 0.5);
  if (!(median > 0)) median = s0;
  for (float& s : out.spacing)
    if (!std::isfinite(s)) s = float(median);
  out.global = median;
  return out;
}

std::vector<float> local_spacing(std::span<const Point> points, int k, double* global) {
  LocalGeometry g = local_geometry(points, k, false);
  if (global) *global = g.global;
  return std::move(g.spacing);
}

void render_points(std::span<const Point> points, std::span<const Rgb> colors,
                   std::span<const float> spacing, const Camera& camera,
                   const RenderParams& params, Image& img, Progress* progress) {
  if (img.width != camera.width || img.height != camera.height)
    throw Error("render_points: image size differs from the camera's");
  if (!colors.empty() && colors.size() != points.size())
    throw Error("render_points: one colour per point expected");
  if (spacing.size() != points.size()) throw Error("render_points: one spacing per point expected");
  if (points.size() >= UINT32_MAX) throw Error("render_points: too many points for one image");
  const int w = img.width, h = img.height;
  const size_t pixels = size_t(w) * h;
  // Key per pixel: depth bits (positive floats order like unsigned ints) over point index.
  std::unique_ptr<std::atomic<uint64_t>[]> zbuf(new std::atomic<uint64_t>[pixels]);
  for (size_t i = 0; i < pixels; ++i) zbuf[i].store(UINT64_MAX, std::memory_order_relaxed);

  tbb::parallel_for(tbb::blocked_range<size_t>(0, points.size(), 16384), [&](const auto& r) {
    for (size_t i = r.begin(); i != r.end(); ++i) {
      const Point& q = points[i];
      if (!finite_position(q)) continue;
      double x, y, depth;
      if (!camera.project(q.p, x, y, depth)) continue;
      const float fd = float(std::max(depth, 1e-30));
      const uint64_t key = (uint64_t(std::bit_cast<uint32_t>(fd)) << 32) | uint64_t(i);
      const double radius =
          std::clamp(params.splat_scale * double(spacing[i]) * camera.pixels_per_unit(depth),
                     params.min_radius_px, params.max_radius_px);
      const double r2 = radius * radius;
      const int x0 = std::max(0, int(std::floor(x - radius))),
                x1 = std::min(w - 1, int(std::floor(x + radius)));
      const int y0 = std::max(0, int(std::floor(y - radius))),
                y1 = std::min(h - 1, int(std::floor(y + radius)));
      for (int py = y0; py <= y1; ++py) {
        const double ey = py + 0.5 - y;
        for (int px = x0; px <= x1; ++px) {
          const double ex = px + 0.5 - x;
          if (ex * ex + ey * ey > r2) continue;
          std::atomic<uint64_t>& slot = zbuf[size_t(py) * w + px];
          uint64_t cur = slot.load(std::memory_order_relaxed);
          while (key < cur && !slot.compare_exchange_weak(cur, key, std::memory_order_relaxed)) {
          }
        }
      }
    }
    if (progress) progress->advance(r.size());
  });

  // Light fixed to the camera: from the upper left, in front.
  const Eigen::Vector3d light =
      (-0.45 * camera.right + 0.55 * camera.up - 0.7 * camera.forward).normalized();
  const Rgb grey{205, 205, 205};
  tbb::parallel_for(tbb::blocked_range<int>(0, h, 16), [&](const auto& r) {
    for (int py = r.begin(); py != r.end(); ++py)
      for (int px = 0; px < w; ++px) {
        const uint64_t key = zbuf[size_t(py) * w + px].load(std::memory_order_relaxed);
        if (key == UINT64_MAX) continue;
        const uint32_t i = uint32_t(key & 0xffffffffu);
        const Point& q = points[i];
        Rgb c = colors.empty() ? grey : colors[i];
        if (params.shade && usable_normal(q.n)) {
          Eigen::Vector3d n(q.n[0], q.n[1], q.n[2]);
          n.normalize();
          const Eigen::Vector3d to_eye =
              camera.perspective
                  ? Eigen::Vector3d(camera.eye - Eigen::Vector3d(q.p[0], q.p[1], q.p[2]))
                  : Eigen::Vector3d(-camera.forward);
          if (n.dot(to_eye) < 0) n = -n;
          const double lambert = std::max(0.0, n.dot(light));
          const double f = params.ambient + (1 - params.ambient) * lambert;
          c = {uint8_t(std::lround(c.r * f)), uint8_t(std::lround(c.g * f)),
               uint8_t(std::lround(c.b * f))};
        }
        img.set(px, py, c);
      }
  });
}

}  // namespace specstream::render
