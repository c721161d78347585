// The per-patch stages of the spectral pipeline, shared by the in-memory model
// (spectral_model.hpp) and the out-of-core engine (engine.hpp):
//
//   fit_patch            frame, interior/extended boxes, spacing, overlap selection, SDA grid
//   build_blend_weights  the blending function from the interior samples
//   filtered_surface     spectrum -> filter -> inverse FFT -> a blend::PatchSurface
//
// Each is a pure function of one patch's points and its neighbours' candidate points, so any
// driver that feeds them the same points gets the same bytes.
#pragma once

#include <span>
#include <vector>

#include "specstream/blend/blend.hpp"
#include "specstream/geom/miniball.hpp"
#include "specstream/geom/point.hpp"
#include "specstream/pipeline/spectral_model.hpp"
#include "specstream/sda/sda.hpp"
#include "specstream/spectral/spectral.hpp"

namespace specstream::pipeline {

// Per-thread scratch so that the stages allocate nothing once warm.
struct PatchScratch {
  sda::SdaSolver solver;
  blend::BlendWeightBuilder weights;
  std::vector<Eigen::Vector3d> world;
  std::vector<Eigen::Vector3d> uvh;
  std::vector<Eigen::Vector2d> uv;
  std::vector<uint8_t> occupancy;
};

// Fits one patch: fills out.frame/interior/extended/spacing/sda_rms/overlap_points and the SDA
// grid; `overlap` receives the indices into `candidates` of the neighbour points taken as
// overlap samples (inside the extended box, normal within the widened cone), ascending.
void fit_patch(std::span<const Point> interior, const geom::NormalCone& cone,
               std::span<const Point> candidates, const SpectralParams& params, PatchScratch& s,
               PreparedPatch& out, sda::HeightGrid& grid, std::vector<uint32_t>& overlap);
// Same, with the candidates given as contiguous ranges (e.g. each neighbour's points where the
// caller keeps points in patch order); `overlap` indexes their concatenation.
void fit_patch(std::span<const Point> interior, const geom::NormalCone& cone,
               std::span<const std::span<const Point>> candidates, const SpectralParams& params,
               PatchScratch& s, PreparedPatch& out, sda::HeightGrid& grid,
               std::vector<uint32_t>& overlap);

// The blending function of a fitted patch (grid at least as fine as the SDA grid).
void build_blend_weights(std::span<const Point> interior, const PreparedPatch& patch,
                         const SpectralParams& params, sda::GridSize sda_size, PatchScratch& s,
                         sda::HeightGrid& weight);

// Filters a patch's spectrum and returns its surface for blending. `parseval` (optional)
// receives the Parseval estimate of the change ||x - y||_2 over the grid.
void filtered_surface(const PreparedPatch& patch, const spectral::Spectrum& spectrum,
                      const sda::HeightGrid& weight, const spectral::FilterChain& chain,
                      blend::PatchSurface& out, double* parseval = nullptr);

}  // namespace specstream::pipeline
