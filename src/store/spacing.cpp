// Point spacing estimate for summaries (`specstream info`): nearest neighbours within one
// chunk through a grid hash. Small and self-contained; not on any hot path.
#include <algorithm>
#include <cmath>
#include <unordered_map>

#include "specstream/store/store.hpp"

namespace specstream::store {

SpacingEstimate estimate_spacing(const StoreReader& reader, size_t max_queries) {
  SpacingEstimate out;
  if (reader.chunk_count() == 0 || max_queries == 0) return out;
  out.chunk = reader.chunk_count() / 2;
  std::vector<Point> pts;
  reader.decode_chunk(out.chunk, pts);
  const size_t n = pts.size();
  if (n < 2) return out;
  Box3 box;
  for (const Point& q : pts) box.add(q.p);
  double e[3] = {box.extent(0), box.extent(1), box.extent(2)};
  std::sort(e, e + 3);
  // A surface sample: area ~ product of the two largest extents. Degenerate (collinear)
  // chunks fall back to the largest extent over n.
  double cell = std::sqrt(e[2] * e[1] / double(n));
  if (!(cell > 0)) cell = e[2] / double(n);
  if (!(cell > 0) || !std::isfinite(e[2])) return out;  // all points coincide
  cell *= 2;  // about four points per occupied cell
  // At most 2^20 cells per axis, so cell coordinates fit the hash key (and an int64).
  cell = std::max(cell, std::ldexp(e[2], -20));
  auto coord = [&](const Point& q, int k) {
    return static_cast<int64_t>(std::floor((q.p[k] - box.lo[k]) / cell));
  };
  auto key = [](int64_t x, int64_t y, int64_t z) {
    return (uint64_t(x) & 0x1fffff) | (uint64_t(y) & 0x1fffff) << 21 |
           (uint64_t(z) & 0x1fffff) << 42;
  };
  std::unordered_map<uint64_t, std::vector<uint32_t>> grid;
  grid.reserve(n);
  for (size_t i = 0; i < n; ++i)
    grid[key(coord(pts[i], 0), coord(pts[i], 1), coord(pts[i], 2))].push_back(uint32_t(i));

  const size_t queries = std::min(max_queries, n);
  double sum = 0;
  for (size_t s = 0; s < queries; ++s) {
    const size_t i = s * n / queries;
    const Point& q = pts[i];
    const int64_t c[3] = {coord(q, 0), coord(q, 1), coord(q, 2)};
    double best = INFINITY;
    // Rings of cells at Chebyshev distance r; a point in ring r+1 is at least r*cell away.
    for (int64_t r = 0; r <= 64; ++r) {
      for (int64_t dx = -r; dx <= r; ++dx)
        for (int64_t dy = -r; dy <= r; ++dy)
          for (int64_t dz = -r; dz <= r; ++dz) {
            if (std::max({std::abs(dx), std::abs(dy), std::abs(dz)}) != r) continue;
            auto it = grid.find(key(c[0] + dx, c[1] + dy, c[2] + dz));
            if (it == grid.end()) continue;
            for (uint32_t j : it->second) {
              if (j == i) continue;
              const double d0 = pts[j].p[0] - q.p[0], d1 = pts[j].p[1] - q.p[1],
                           d2 = pts[j].p[2] - q.p[2];
              best = std::min(best, d0 * d0 + d1 * d1 + d2 * d2);
            }
          }
      if (best <= double(r * r) * cell * cell) break;
    }
    if (std::isfinite(best)) {
      sum += std::sqrt(best);
      ++out.queries;
    }
  }
  out.mean_nn = out.queries ? sum / double(out.queries) : 0;
  return out;
}

}  // namespace specstream::store
