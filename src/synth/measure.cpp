// Distances and normal angles against a surface or a reference cloud (see measure.hpp).
#include "specstream/synth/measure.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <numbers>

namespace specstream::synth {
namespace {

constexpr double kBinDeg = 0.001;
constexpr size_t kBins = static_cast<size_t>(180.0 / kBinDeg) + 1;

// Per-point results of one batch, computed in parallel and then summed in point order.
struct Sample {
  double signed_distance;
  double angle;  // degrees, or < 0 when there is no normal to compare
  bool converged;
};

void add_samples(const std::vector<Sample>& samples, ErrorAccumulator& acc) {
  for (const auto& s : samples) {
    acc.add_distance(s.signed_distance);
    if (s.angle >= 0) acc.add_angle_deg(s.angle);
    if (!s.converged) acc.add_unconverged();
  }
}

// Runs f(i) for i in [0, n) in parallel; each i writes only its own slot.
template <class F>
void for_each_index(size_t n, const F& f) {
  using Range = tbb::blocked_range<size_t>;
  tbb::parallel_for(Range(0, n, 1024), [&](const Range& r) {
    for (size_t i = r.begin(); i != r.end(); ++i) f(i);
  });
}

}  // namespace

ErrorAccumulator::ErrorAccumulator() : histogram_(kBins, 0) {}

void ErrorAccumulator::add_distance(double d) {
  const double a = std::abs(d);
  ++n_;
  sum_ += a;
  sum2_ += a * a;
  sum_signed_ += d;
  max_ = std::max(max_, a);
}

void ErrorAccumulator::add_angle_deg(double deg) {
  ++na_;
  asum_ += deg;
  asum2_ += deg * deg;
  amax_ = std::max(amax_, deg);
  if (deg > 90.0) ++flipped_;
  const size_t bin = std::min(kBins - 1, static_cast<size_t>(std::max(0.0, deg) / kBinDeg));
  ++histogram_[bin];
}

SurfaceError ErrorAccumulator::result() const {
  SurfaceError e;
  e.unconverged = unconverged_;
  e.distance.count = n_;
  if (n_ > 0) {
    e.distance.mean = sum_ / n_;
    e.distance.rms = std::sqrt(sum2_ / n_);
    e.distance.max = max_;
    e.distance.mean_signed = sum_signed_ / n_;
  }
  e.normal.count = na_;
  e.normal.flipped = flipped_;
  if (na_ > 0) {
    e.normal.mean_deg = asum_ / na_;
    e.normal.rms_deg = std::sqrt(asum2_ / na_);
    e.normal.max_deg = amax_;
    // The median is the centre of the bin holding the middle value (within 0.0005 degrees).
    const uint64_t half = (na_ + 1) / 2;
    uint64_t seen = 0;
    for (size_t b = 0; b < kBins; ++b) {
      seen += histogram_[b];
      if (seen >= half) {
        e.normal.median_deg = std::min((b + 0.5) * kBinDeg, amax_);
        break;
      }
    }
  }
  return e;
}

double angle_deg(const double a[3], const double b[3]) {
  const double cx = a[1] * b[2] - a[2] * b[1];
  const double cy = a[2] * b[0] - a[0] * b[2];
  const double cz = a[0] * b[1] - a[1] * b[0];
  const double d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  // atan2(|a x b|, a . b) needs no normalisation and keeps small angles accurate.
  return std::atan2(std::sqrt(cx * cx + cy * cy + cz * cz), d) * (180.0 / std::numbers::pi);
}

void accumulate_against_surface(const Surface& surface, std::span<const Point> points,
                                bool with_normals, ErrorAccumulator& acc) {
  std::vector<Sample> samples(points.size());
  for_each_index(points.size(), [&](size_t i) {
    const Point& q = points[i];
    const ClosestPoint c = surface.closest({q.p[0], q.p[1], q.p[2]});
    double angle = -1;
    if (with_normals && usable_normal(q.n)) {
      const double a[3] = {q.n[0], q.n[1], q.n[2]};
      angle = angle_deg(a, c.normal.data());
    }
    samples[i] = {c.signed_distance, angle, c.converged};
  });
  add_samples(samples, acc);
}

SurfaceError measure_against_surface(const Surface& surface, std::span<const Point> points,
                                     bool with_normals) {
  ErrorAccumulator acc;
  constexpr size_t kChunk = 1 << 16;
  for (size_t i = 0; i < points.size(); i += kChunk)
    accumulate_against_surface(surface, points.subspan(i, std::min(kChunk, points.size() - i)),
                               with_normals, acc);
  return acc.result();
}

ReferenceCloud::ReferenceCloud(std::vector<std::array<double, 3>> positions,
                               std::vector<std::array<float, 3>> normals)
    : tree_(std::move(positions)), normals_(std::move(normals)) {
  if (!normals_.empty() && normals_.size() != tree_.size()) normals_.clear();
}

void accumulate_cloud_to_cloud(const ReferenceCloud& ref, std::span<const Point> points,
                               bool with_normals, ErrorAccumulator& acc) {
  if (ref.size() == 0) return;
  std::vector<Sample> samples(points.size());
  const bool normals = with_normals && ref.has_normals();
  for_each_index(points.size(), [&](size_t i) {
    const Point& q = points[i];
    const auto nb = ref.tree().nearest({q.p[0], q.p[1], q.p[2]});
    double angle = -1;
    if (normals && usable_normal(q.n)) {
      const auto& rn = ref.normal(nb.index);
      const double a[3] = {q.n[0], q.n[1], q.n[2]};
      const double b[3] = {rn[0], rn[1], rn[2]};
      if (usable_normal(rn.data())) angle = angle_deg(a, b);
    }
    samples[i] = {std::sqrt(nb.dist2), angle, true};
  });
  add_samples(samples, acc);
}

}  // namespace specstream::synth
