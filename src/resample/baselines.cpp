#include "specstream/resample/baselines.hpp"

#include <algorithm>
#include <cmath>
#include <numeric>

#include "specstream/core/error.hpp"
#include "specstream/geom/box.hpp"

namespace specstream::resample {

std::vector<Point> voxel_subsample(std::span<const Point> points, double voxel) {
  std::vector<Point> out;
  if (points.empty()) return out;
  if (!(voxel > 0)) throw Error("voxel_subsample: the voxel side must be positive");
  Box3 box;
  for (const Point& p : points) box.add(p.p);
  // Voxel keys, sorted with the point index as tie-break: deterministic grouping.
  std::vector<std::pair<uint64_t, uint32_t>> keys(points.size());
  for (size_t i = 0; i < points.size(); ++i) {
    uint64_t key = 0;
    for (int a = 0; a < 3; ++a) {
      const double c = std::floor((points[i].p[a] - box.lo[a]) / voxel);
      key = (key << 21) | (uint64_t(std::clamp(c, 0.0, double((1 << 21) - 1))) & 0x1FFFFF);
    }
    keys[i] = {key, uint32_t(i)};
  }
  std::sort(keys.begin(), keys.end());
  std::vector<std::pair<uint32_t, Point>> groups;  // (first point index, merged point)
  for (size_t a = 0; a < keys.size();) {
    size_t b = a;
    double p[3] = {0, 0, 0}, n[3] = {0, 0, 0}, inten = 0, rgb[3] = {0, 0, 0};
    const Point& first = points[keys[a].second];
    for (; b < keys.size() && keys[b].first == keys[a].first; ++b) {
      const Point& q = points[keys[b].second];
      double sign = q.n[0] * first.n[0] + q.n[1] * first.n[1] + q.n[2] * first.n[2] < 0 ? -1 : 1;
      for (int c = 0; c < 3; ++c) {
        p[c] += q.p[c];
        n[c] += sign * q.n[c];
        rgb[c] += q.rgb[c];
      }
      inten += q.intensity;
    }
    const double m = double(b - a);
    Point r = first;
    const double nn = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
    for (int c = 0; c < 3; ++c) {
      r.p[c] = p[c] / m;
      if (nn > 0) r.n[c] = float(n[c] / nn);
      r.rgb[c] = uint8_t(std::lround(rgb[c] / m));
    }
    r.intensity = float(inten / m);
    r.flags = 0;
    groups.emplace_back(keys[a].second, r);
    a = b;
  }
  std::sort(groups.begin(), groups.end(),
            [](const auto& x, const auto& y) { return x.first < y.first; });
  out.reserve(groups.size());
  for (auto& g : groups) out.push_back(g.second);
  return out;
}

std::vector<Point> voxel_subsample_to_count(std::span<const Point> points, uint64_t target,
                                            double tolerance, double* voxel_out) {
  if (points.empty() || target == 0) return {};
  Box3 box;
  for (const Point& p : points) box.add(p.p);
  // The count falls as the side grows: bisection on log(side), keeping the closest result.
  double lo = box.diagonal() * 1e-6, hi = box.diagonal();
  std::vector<Point> best;
  double best_side = hi, best_gap = 1e300;
  for (int it = 0; it < 48 && best_gap > tolerance; ++it) {
    const double side = std::sqrt(lo * hi);
    auto out = voxel_subsample(points, side);
    const double gap = std::abs(double(out.size()) - double(target)) / double(target);
    (out.size() > target ? lo : hi) = side;
    if (gap < best_gap) best_gap = gap, best = std::move(out), best_side = side;
  }
  if (voxel_out) *voxel_out = best_side;
  return best;
}

std::vector<Point> random_subsample(std::span<const Point> points, uint64_t count, uint64_t seed) {
  const size_t n = points.size();
  count = std::min<uint64_t>(count, n);
  std::vector<uint32_t> idx(n);
  std::iota(idx.begin(), idx.end(), 0u);
  uint64_t s = seed;
  auto next = [&s] {
    uint64_t z = (s += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
  };
  // Partial Fisher-Yates: the first `count` slots are a uniform sample.
  for (size_t i = 0; i < count; ++i) {
    const size_t j = i + size_t(next() % (n - i));
    std::swap(idx[i], idx[j]);
  }
  idx.resize(count);
  std::sort(idx.begin(), idx.end());
  std::vector<Point> out;
  out.reserve(count);
  for (uint32_t i : idx) out.push_back(points[i]);
  return out;
}

}  // namespace specstream::resample
