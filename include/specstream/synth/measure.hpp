// Measuring a point cloud against the truth: distances to an analytic surface, or to the
// nearest point of another cloud, and the angle between normals.
//
// These are what tests across the project assert on ("the denoised cloud is 3x closer to the
// true surface than the noisy one"), and what `specstream compare` prints. Statistics are
// accumulated in a fixed order, so they are deterministic; the median angle comes from a
// histogram of 0.001-degree bins, so accumulation needs constant memory whatever the count.
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "specstream/geom/point.hpp"
#include "specstream/synth/nearest.hpp"
#include "specstream/synth/surface.hpp"

namespace specstream::synth {

struct DistanceStats {
  uint64_t count = 0;
  double rms = 0, mean = 0, max = 0;  // of the unsigned distance
  double mean_signed = 0;             // bias along the reference normal (surfaces only)
};

struct AngleStats {
  uint64_t count = 0;  // points whose normal was compared
  double mean_deg = 0, median_deg = 0, rms_deg = 0, max_deg = 0;
  uint64_t flipped = 0;  // angles over 90 degrees (normals pointing the wrong way)
};

struct SurfaceError {
  DistanceStats distance;
  AngleStats normal;
  uint64_t unconverged = 0;  // closest-point iterations that hit their limit
};

// Streaming accumulator for SurfaceError.
class ErrorAccumulator {
 public:
  ErrorAccumulator();
  void add_distance(double signed_distance);
  void add_angle_deg(double degrees);
  void add_unconverged() { ++unconverged_; }
  SurfaceError result() const;

 private:
  uint64_t n_ = 0, na_ = 0, flipped_ = 0, unconverged_ = 0;
  double sum_ = 0, sum2_ = 0, sum_signed_ = 0, max_ = 0;
  double asum_ = 0, asum2_ = 0, amax_ = 0;
  std::vector<uint64_t> histogram_;
};

// Angle in degrees between two normals (normalised here; accurate for small angles).
double angle_deg(const double a[3], const double b[3]);

// Distances of `points` to `surface` and, if `with_normals`, the angle between each point's
// normal and the exact normal at its closest point. Parallel, deterministic.
SurfaceError measure_against_surface(const Surface& surface, std::span<const Point> points,
                                     bool with_normals = true);
// The same, adding into an accumulator (for streaming over a file in batches).
void accumulate_against_surface(const Surface& surface, std::span<const Point> points,
                                bool with_normals, ErrorAccumulator& acc);

// A reference cloud for cloud-to-cloud distances: positions in a kd-tree, normals beside.
class ReferenceCloud {
 public:
  ReferenceCloud() = default;
  // `normals` may be empty (no normal comparison) or one per point.
  ReferenceCloud(std::vector<std::array<double, 3>> positions,
                 std::vector<std::array<float, 3>> normals);
  size_t size() const { return tree_.size(); }
  bool has_normals() const { return !normals_.empty(); }
  const KdTree& tree() const { return tree_; }
  const std::array<float, 3>& normal(size_t i) const { return normals_[i]; }

 private:
  KdTree tree_;
  std::vector<std::array<float, 3>> normals_;
};

// Distance from each of `points` to its nearest reference point and, if `with_normals` and the
// reference has normals, the angle between their normals. Parallel, deterministic.
void accumulate_cloud_to_cloud(const ReferenceCloud& ref, std::span<const Point> points,
                               bool with_normals, ErrorAccumulator& acc);

}  // namespace specstream::synth
