// Reference subsampling methods the Fourier resampling is measured against: a uniform voxel
// grid (one point per occupied voxel, at the centroid of its points, with their mean normal) and
// uniform random selection. Both are deterministic (the random one from its seed) and keep the
// input order, so benchmark figures are reproducible.
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "specstream/geom/point.hpp"

namespace specstream::resample {

// One point per occupied voxel of side `voxel`: centroid position, normalised mean normal
// (oriented like the first point's), mean intensity and colour. Output in order of each voxel's
// first point.
std::vector<Point> voxel_subsample(std::span<const Point> points, double voxel);

// The voxel grid whose output count is closest to `target` (bisection on the voxel side; within
// `tolerance` relative when the count allows). Writes the side chosen.
std::vector<Point> voxel_subsample_to_count(std::span<const Point> points, uint64_t target,
                                            double tolerance = 0.005, double* voxel_out = nullptr);

// Exactly min(count, n) input points chosen uniformly without replacement, in input order.
std::vector<Point> random_subsample(std::span<const Point> points, uint64_t count,
                                    uint64_t seed = 1);

}  // namespace specstream::resample
