// Fourier resampling of a laid-out job directory, out of core: the twin of ModelResampler for
// data that does not fit in memory. It reuses the job's persisted layout (points.store and
// patches.rec, made by `specstream layout` or `specstream run`) and never lays out again.
//
//   resample::JobResampleOptions o;  o.rate.keep_power = 0.98;
//   resample::JobResampleStats st = resample::resample_job("scan.job", "small.ply", o);
//
// Two streamed passes over the patches, each a flow graph with a bounded number of patches
// in flight: (1) per patch, the forward FFT of its record's grid gives its radial energy
// profile, and its claimed surface area (its smoothed surface against its neighbours', with
// the points it sees) gives its surface spacing; together they fix its rate. Only the rates
// (a few words per patch) are kept, and with a count target the profiles too, for the search
// (whose every trial count is one more streamed placement pass). (2) per patch, the
// band-limited surfaces of it and its neighbours (from a bounded LRU cache, or recomputed),
// placement, evaluation on the blended surface and the measurement of its interior points; an
// ordered writer appends the samples in patch order.
// Every value is a function of one patch and its neighbours, never of what a cache held, so
// the output is byte-identical for any thread count and any memory budget.
#pragma once

#include <cstdint>
#include <string>

#include "specstream/resample/model_resampler.hpp"

namespace specstream::resample {

struct JobResampleOptions {
  // max_error / keep_power / factor and the interval clamps, as for ModelResampler.
  RateParams rate;
  // > 0: search rate.max_error (keep_power and factor ignored) so the output has this many
  // points, within target_tolerance, as ModelResampler does: the estimate from the patches'
  // areas is solved in memory, and each real count is one more streamed placement pass.
  uint64_t target_points = 0;
  double target_tolerance = 0.01;
  int max_count_passes = 14;
  uint64_t memory = 1ull << 30;  // budget for caches and patches in flight (bytes)
  bool measure = true;           // distance of every input point to the output surface
  bool ascii = false;            // ASCII PLY
};

struct JobResampleStats : ResampleStats {
  uint64_t surfaces_computed = 0;  // band-limited surfaces made in pass 2 (>= patches)
  uint64_t peak_private = 0;       // largest RssAnon seen while it ran (bytes)
  double seconds = 0;              // whole run
  double seconds_rates = 0;        // pass 1
  double seconds_output = 0;       // pass 2 (with writing)
};

// Diagonal of the bounding box of the job's points (the unit of relative error bounds).
// Throws Error if `job_dir` holds no laid-out job.
double job_diagonal(const std::string& job_dir);
// Number of points of the job (its points.store).
uint64_t job_point_count(const std::string& job_dir);

// Resamples the job into `output` (.ply / .xyz / any io::create_point_writer path), written
// under a temporary name and renamed into place on success. Throws Error with a clear message
// if the directory has no patch records, UsageError for options it cannot honour.
JobResampleStats resample_job(const std::string& job_dir, const std::string& output,
                              const JobResampleOptions& options);

}  // namespace specstream::resample
