// The spectral pipeline for a block of points in memory: preprocessing (patch layout, SDA,
// forward FFT, blending functions) into a SpectralModel, then any number of filter runs on it
// (spectral filter, inverse FFT, resampling at the original points, blending).
//
//   SpectralModel model = SpectralModel::build(points, SpectralParams{});
//   FilterRunStats stats;
//   std::vector<Point> out = model.filter(points, spectral::FilterChain(specs), stats);
//
// Each stage is a function of one patch plus its neighbours (prepare_patch, filter_patch,
// reconstruct_patch), so the out-of-core engine drives the same code patch by patch. Output
// point i is input point i filtered: same order, colour and intensity carried over. Results are
// byte-identical for any thread count (patches write disjoint outputs; no reductions in
// floating point across threads).
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "specstream/blend/blend.hpp"
#include "specstream/geom/point.hpp"
#include "specstream/layout/layout.hpp"
#include "specstream/sda/sda.hpp"
#include "specstream/spectral/spectral.hpp"

namespace specstream::pipeline {

struct SpectralParams {
  layout::LayoutParams layout;
  double overlap = 0.1;                   // extended box = interior grown by this fraction
  double overlap_cone_widen = M_PI / 8;   // overlap points may exceed the cone by this much
  double kappa = 1.0;                     // SDA oversampling factor
  spectral::Boundary boundary = spectral::kDefaultBoundary;
  blend::BlendParams blend;
};

// A patch after preprocessing: everything a filter run needs, nothing it can recompute.
struct PreparedPatch {
  sda::PatchFrame frame;
  sda::Rect2 interior, extended;
  spectral::Spectrum spectrum;  // of the SDA grid over `extended`
  sda::HeightGrid weight;       // blending function
  double spacing = 0;           // mean point spacing of the interior
  uint32_t overlap_points = 0;  // samples taken from neighbours
  double sda_rms = 0;           // RMS of SDA surface - samples over the interior (model units)
};

// Wall-clock seconds per stage, named as the rows of the paper's Table 1.
struct StageTimes {
  double clustering = 0, merging = 0, sda = 0, dft = 0, blend_functions = 0;  // preprocessing
  double spectral = 0, inverse_dft = 0, reconstruction = 0;                   // processing
};

struct ModelStats {
  uint64_t points = 0;
  uint32_t patches = 0;
  uint64_t overlap_points = 0;
  uint64_t grid_cells = 0;
  double sda_rms = 0;   // over all interior samples (model units)
  double diagonal = 0;  // of the input bounding box
  StageTimes times;
};

struct FilterRunStats {
  StageTimes times;
  uint64_t points = 0;
  uint64_t refitted_normals = 0;
  uint64_t blended_points = 0;  // points that more than one patch contributed to
  double max_parseval_error = 0;   // largest per-patch Parseval estimate ||x - y||_2
  double rms_parseval_error = 0;   // sqrt(sum of squared per-patch estimates / cells)
};

class SpectralModel {
 public:
  // Points need finite positions and unit normals. Throws Error on an empty input.
  static SpectralModel build(std::span<const Point> points, const SpectralParams& params);

  // Applies `chain` to every patch and reconstructs every input point.
  std::vector<Point> filter(std::span<const Point> points, const spectral::FilterChain& chain,
                            FilterRunStats& stats) const;

  const layout::PatchLayout& layout() const { return layout_; }
  const std::vector<PreparedPatch>& patches() const { return patches_; }
  const ModelStats& stats() const { return stats_; }
  const SpectralParams& params() const { return params_; }
  // Patches (other than its home) whose overlap holds point i, ascending.
  std::span<const uint32_t> covering(uint32_t i) const { return covering_slot(slot_of_[i]); }

 private:
  // Internally points are handled in patch order (patch 0's points, then patch 1's, each
  // ascending by input index): a patch and its neighbours are then a few contiguous ranges,
  // so the per-patch stages read memory in order instead of gathering every point at random.
  // slot_of_[i] is the position of input point i in that order; patch p holds the slots
  // [patch_begin_[p], patch_begin_[p + 1]).
  std::span<const uint32_t> covering_slot(uint64_t slot) const {
    return {cover_ids_.data() + cover_offsets_[slot], cover_ids_.data() + cover_offsets_[slot + 1]};
  }

  SpectralParams params_;
  layout::PatchLayout layout_;
  std::vector<PreparedPatch> patches_;
  std::vector<uint64_t> patch_begin_;
  std::vector<uint32_t> slot_of_;
  std::vector<uint64_t> cover_offsets_;  // by slot
  std::vector<uint32_t> cover_ids_;
  ModelStats stats_;
};

}  // namespace specstream::pipeline
