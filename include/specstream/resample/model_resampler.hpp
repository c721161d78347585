// Fourier resampling of a whole in-memory model: runs the per-patch stages of resample.hpp over
// a pipeline::SpectralModel (rates, band limiting, placement, evaluation), finds the global
// error bound that gives a wanted output count, and measures what it did.
//
//   auto model = pipeline::SpectralModel::build(points, params);
//   resample::ModelResampler r(model, points);
//   resample::ResampleOptions o;  o.rate.max_error = 0.0005 * r.diagonal();
//   resample::ResampleStats stats;
//   std::vector<Point> out = r.run(o, stats);
//
// The resampler keeps, per patch, the unfiltered surface (inverse FFT of the stored spectrum),
// a radial energy profile of the spectrum and the ids of the points it sees; runs with other
// bounds reuse all of it, so a search over the bound never redoes the layout, SDA or FFT.
// Output is byte-identical for any thread count (per-patch outputs, concatenated in patch
// order; sums reduced in patch order).
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "specstream/pipeline/spectral_model.hpp"
#include "specstream/resample/resample.hpp"

namespace specstream::resample {

struct ResampleOptions {
  RateParams rate;
  // > 0: search rate.max_error (keep_power and factor ignored) so the output has this many
  // points, within target_tolerance (relative), using at most max_count_passes placements.
  uint64_t target_points = 0;
  double target_tolerance = 0.01;
  int max_count_passes = 14;
  // Measure the distance of every input point to the output surface (one blend per point).
  bool measure = true;
};

struct ResampleTimes {
  double search = 0, filter = 0, placement = 0, evaluation = 0, measurement = 0;
};

struct ResampleStats {
  uint64_t points_in = 0, points_out = 0;
  uint32_t patches = 0;
  double max_error = 0;    // the bound used (model units; after a target search)
  double keep_power = 0;
  double factor = 0;
  // Parseval estimates of the band limiting (model units): largest per-patch RMS, and the RMS
  // over all grid nodes of all patches.
  double estimated_error_max = 0, estimated_error_rms = 0;
  double signal_power_kept = 1;  // non-DC energy kept / non-DC energy, over all patches
  // Distance of every input point to the output surface (the blended band-limited surface
  // the samples lie on), along the output normal there: RMS and max (model units).
  double measured_error_rms = 0, measured_error_max = 0;
  uint64_t refitted_normals = 0;
  uint32_t count_passes = 0;     // placements made by the target search
  uint32_t filtered_patches = 0; // patches whose spectrum was cut
  // Sampling interval over patches, weighted by their input points (model units).
  double interval_min = 0, interval_mean = 0, interval_max = 0;
  ResampleTimes times;
};

class ModelResampler {
 public:
  // `model` must have been built from `points`; both must outlive the resampler.
  ModelResampler(const pipeline::SpectralModel& model, std::span<const Point> points);

  std::vector<PatchRate> rates(const RateParams& params) const;
  // Output count of a run with these rates (placement only; what run() will make exactly).
  uint64_t count(const std::vector<PatchRate>& rates) const;
  // Quick count estimate from the patches' areas (no placement).
  double estimate_count(const std::vector<PatchRate>& rates) const;
  // The max_error bound whose output count is closest to `target` (see ResampleOptions).
  double find_error_bound(const ResampleOptions& options, uint32_t* passes = nullptr,
                          uint64_t* count_out = nullptr) const;

  std::vector<Point> run(const ResampleOptions& options, ResampleStats& stats) const;

  // Blended sampling interval at every input point for these rates (1 / sqrt(density)).
  std::vector<double> local_intervals(const std::vector<PatchRate>& rates) const;

  double diagonal() const { return model_.stats().diagonal; }
  size_t patch_count() const { return geometry_.size(); }
  double surface_spacing(uint32_t patch) const { return surface_spacing_[patch]; }
  const SpectrumProfile& profile(uint32_t patch) const { return profiles_[patch]; }

 private:
  struct Scratch;
  PatchSampling sampling(uint32_t id, const std::vector<PatchRate>& rates,
                         const std::vector<blend::PatchSurface>* filtered, Scratch& s) const;

  const pipeline::SpectralModel& model_;
  std::span<const Point> points_;
  std::vector<blend::PatchSurface> geometry_;  // unfiltered surfaces with blending weights
  std::vector<SpectrumProfile> profiles_;
  std::vector<double> surface_spacing_;        // mean spacing on the surface
  std::vector<double> surface_area_;           // covered surface area of the interior
  // Points each patch sees (interior, then overlap), CSR.
  std::vector<uint64_t> seen_offsets_;
  std::vector<uint32_t> seen_ids_;
  double cos_overlap_ = 0;
};

}  // namespace specstream::resample
