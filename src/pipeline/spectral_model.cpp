#include "specstream/pipeline/spectral_model.hpp"

#include "specstream/pipeline/patch_stages.hpp"

#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <chrono>
#include <cmath>

#include "specstream/core/error.hpp"

namespace specstream::pipeline {
namespace {

using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

inline Eigen::Vector3d pos(const Point& p) { return {p.p[0], p.p[1], p.p[2]}; }
inline Eigen::Vector3d nrm(const Point& p) { return {p.n[0], p.n[1], p.n[2]}; }


// Runs body(patch_id) over all patches in parallel, one patch per task.
template <class Body>
void for_each_patch(size_t count, Body&& body) {
  tbb::parallel_for(tbb::blocked_range<size_t>(0, count, 1), [&](const tbb::blocked_range<size_t>& r) {
    for (size_t p = r.begin(); p != r.end(); ++p) body(static_cast<uint32_t>(p));
  });
}

}  // namespace

SpectralModel SpectralModel::build(std::span<const Point> points, const SpectralParams& params) {
  if (points.empty()) throw Error("cannot process an empty point set");
  SpectralModel m;
  m.params_ = params;
  m.layout_ = layout::build_layout(points, params.layout);
  const auto& lstats = m.layout_.stats;
  m.stats_.times.clustering = lstats.seconds_clustering;
  m.stats_.times.merging = lstats.seconds_neighbours + lstats.seconds_merging;
  const size_t np = m.layout_.patches.size();
  m.patches_.resize(np);
  std::vector<sda::HeightGrid> grids(np);
  std::vector<std::vector<uint32_t>> overlaps(np);
  tbb::enumerable_thread_specific<PatchScratch> scratch;

  // SDA: frame, overlap, grid.
  auto t0 = Clock::now();
  for_each_patch(np, [&](uint32_t id) {
    PatchScratch& s = scratch.local();
    const layout::Patch& patch = m.layout_.patches[id];
    std::vector<Point> interior, candidates;
    std::vector<uint32_t> candidate_ids;
    interior.reserve(patch.points.size());
    for (uint32_t i : patch.points) interior.push_back(points[i]);
    for (uint32_t nb : patch.neighbours)
      for (uint32_t j : m.layout_.patches[nb].points) {
        candidates.push_back(points[j]);
        candidate_ids.push_back(j);
      }
    std::vector<uint32_t> picked;
    fit_patch(interior, patch.cone, candidates, params, s, m.patches_[id], grids[id], picked);
    overlaps[id].clear();
    for (uint32_t k : picked) overlaps[id].push_back(candidate_ids[k]);
  });
  m.stats_.times.sda = seconds_since(t0);

  // Forward DFT.
  t0 = Clock::now();
  for_each_patch(np, [&](uint32_t id) {
    spectral::FftEngine::instance().forward(grids[id], m.patches_[id].spectrum, params.boundary);
  });
  m.stats_.times.dft = seconds_since(t0);

  // Blending functions from the interior samples.
  t0 = Clock::now();
  for_each_patch(np, [&](uint32_t id) {
    PatchScratch& s = scratch.local();
    std::vector<Point> interior;
    for (uint32_t i : m.layout_.patches[id].points) interior.push_back(points[i]);
    build_blend_weights(interior, m.patches_[id], params, {grids[id].nu, grids[id].nv}, s,
                        m.patches_[id].weight);
    sda::HeightGrid().h.swap(grids[id].h);  // the SDA grid lives on as its spectrum
  });
  m.stats_.times.blend_functions = seconds_since(t0);

  // Which patches' overlaps hold each point (CSR), filled in patch order: deterministic.
  m.cover_offsets_.assign(points.size() + 1, 0);
  for (const auto& ov : overlaps)
    for (uint32_t j : ov) ++m.cover_offsets_[j + 1];
  for (size_t i = 0; i < points.size(); ++i) m.cover_offsets_[i + 1] += m.cover_offsets_[i];
  m.cover_ids_.resize(m.cover_offsets_.back());
  std::vector<uint64_t> fill(m.cover_offsets_.begin(), m.cover_offsets_.end() - 1);
  for (uint32_t id = 0; id < np; ++id)
    for (uint32_t j : overlaps[id]) m.cover_ids_[fill[j]++] = id;

  // Statistics.
  Box3 box;
  for (const Point& p : points) box.add(p.p);
  m.stats_.points = points.size();
  m.stats_.patches = static_cast<uint32_t>(np);
  m.stats_.diagonal = box.diagonal();
  double se = 0;
  for (uint32_t id = 0; id < np; ++id) {
    const PreparedPatch& p = m.patches_[id];
    m.stats_.overlap_points += p.overlap_points;
    m.stats_.grid_cells += uint64_t(p.spectrum.grid_nu) * p.spectrum.grid_nv;
    se += p.sda_rms * p.sda_rms * m.layout_.patches[id].points.size();
  }
  m.stats_.sda_rms = std::sqrt(se / points.size());
  return m;
}

std::vector<Point> SpectralModel::filter(std::span<const Point> points,
                                         const spectral::FilterChain& chain,
                                         FilterRunStats& stats) const {
  if (points.size() != layout_.home_patch.size())
    throw Error("filter: the points are not the ones the model was built from");
  const size_t np = patches_.size();
  std::vector<spectral::Spectrum> filtered(np);
  std::vector<blend::PatchSurface> surfaces(np);
  std::vector<double> patch_error(np, 0.0);

  // Spectral filtering and the inverse transform run as one stage per patch here; their
  // times are split by timing the filter alone in a first pass over the patches.
  auto t0 = Clock::now();
  for_each_patch(np, [&](uint32_t id) {
    const PreparedPatch& p = patches_[id];
    filtered[id] = p.spectrum;
    chain.apply(filtered[id], p.spectrum.du, p.spectrum.dv, p.spacing);
    patch_error[id] = spectral::parseval_error(p.spectrum, filtered[id]);
    spectral::Spectrum().c.swap(filtered[id].c);
  });
  stats.times.spectral = seconds_since(t0);

  t0 = Clock::now();
  for_each_patch(np, [&](uint32_t id) {
    const PreparedPatch& p = patches_[id];
    filtered_surface(p, p.spectrum, p.weight, chain, surfaces[id]);
  });
  stats.times.inverse_dft = seconds_since(t0);

  t0 = Clock::now();
  std::vector<Point> out(points.begin(), points.end());
  std::vector<uint8_t> refit(points.size(), 0), multi(points.size(), 0);
  for_each_patch(np, [&](uint32_t id) {
    const blend::PatchSurface& home = surfaces[id];
    const blend::PatchSurface* others[64];
    for (uint32_t i : layout_.patches[id].points) {
      auto cover = covering(i);
      size_t k = 0;
      for (uint32_t c : cover)
        if (k < 64) others[k++] = &surfaces[c];
      const Eigen::Vector3d x = pos(points[i]);
      blend::BlendedPoint b =
          blend::blend_point(x, home, std::span<const blend::PatchSurface* const>(others, k),
                             params_.blend);
      Point& q = out[i];
      for (int a = 0; a < 3; ++a) {
        q.p[a] = b.position[a];
        q.n[a] = static_cast<float>(b.normal[a]);
      }
      // Keep the input's orientation convention.
      if (b.normal.dot(nrm(points[i])) < 0)
        for (int a = 0; a < 3; ++a) q.n[a] = -q.n[a];
      refit[i] = b.refitted;
      multi[i] = b.patches > 1;
    }
  });
  stats.times.reconstruction = seconds_since(t0);

  stats.points = points.size();
  stats.refitted_normals = 0;
  stats.blended_points = 0;
  for (size_t i = 0; i < points.size(); ++i) {
    stats.refitted_normals += refit[i];
    stats.blended_points += multi[i];
  }
  double se = 0, cells = 0;
  stats.max_parseval_error = 0;
  for (uint32_t id = 0; id < np; ++id) {
    stats.max_parseval_error = std::max(stats.max_parseval_error, patch_error[id]);
    se += patch_error[id] * patch_error[id];
    cells += double(patches_[id].spectrum.grid_nu) * patches_[id].spectrum.grid_nv;
  }
  stats.rms_parseval_error = cells > 0 ? std::sqrt(se / cells) : 0;
  return out;
}

}  // namespace specstream::pipeline
