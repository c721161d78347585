#include "specstream/core/memory.hpp"
#include "specstream/pipeline/spectral_model.hpp"

#include "specstream/pipeline/patch_stages.hpp"

#include <sys/mman.h>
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
  const size_t n = points.size();
  m.patches_.resize(np);
  std::vector<sda::HeightGrid> grids(np);
  std::vector<std::vector<uint64_t>> overlaps(np);  // slots of each patch's overlap points
  tbb::enumerable_thread_specific<PatchScratch> scratch;

  // Points in patch order (counted in the SDA stage: it is the SDA's input gathering).
  auto t0 = Clock::now();
  m.patch_begin_.assign(np + 1, 0);
  for (size_t id = 0; id < np; ++id)
    m.patch_begin_[id + 1] = m.patch_begin_[id] + m.layout_.patches[id].points.size();
  resize_with_huge_pages(m.slot_of_, n);
  std::vector<Point> local;
  resize_with_huge_pages(local, n);
  for_each_patch(np, [&](uint32_t id) {
    const auto& ids = m.layout_.patches[id].points;
    const uint64_t b = m.patch_begin_[id];
    for (size_t k = 0; k < ids.size(); ++k) {
      local[b + k] = points[ids[k]];
      m.slot_of_[ids[k]] = static_cast<uint32_t>(b + k);
    }
  });
  auto interior_of = [&](uint32_t id) {
    return std::span<const Point>(local.data() + m.patch_begin_[id],
                                  m.patch_begin_[id + 1] - m.patch_begin_[id]);
  };

  // SDA: frame, overlap, grid. The candidates are the neighbours' points, in neighbour order.
  for_each_patch(np, [&](uint32_t id) {
    PatchScratch& s = scratch.local();
    thread_local std::vector<std::span<const Point>> ranges;
    thread_local std::vector<uint32_t> picked;
    const layout::Patch& patch = m.layout_.patches[id];
    ranges.clear();
    for (uint32_t nb : patch.neighbours) ranges.push_back(interior_of(nb));
    fit_patch(interior_of(id), patch.cone, ranges, params, s, m.patches_[id], grids[id], picked);
    // Candidate index -> slot: walk the ranges alongside the ascending picks.
    overlaps[id].clear();
    overlaps[id].reserve(picked.size());
    size_t r = 0;
    uint64_t range_first = 0;  // candidate index of ranges[r][0]
    for (uint32_t k : picked) {
      while (k >= range_first + ranges[r].size()) range_first += ranges[r++].size();
      overlaps[id].push_back(m.patch_begin_[patch.neighbours[r]] + (k - range_first));
    }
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
    build_blend_weights(interior_of(id), m.patches_[id], params, {grids[id].nu, grids[id].nv}, s,
                        m.patches_[id].weight);
    sda::HeightGrid().h.swap(grids[id].h);  // the SDA grid lives on as its spectrum
  });
  m.stats_.times.blend_functions = seconds_since(t0);
  std::vector<Point>().swap(local);

  // Which patches' overlaps hold each slot (CSR), filled in patch order: deterministic.
  resize_with_huge_pages(m.cover_offsets_, n + 1);
  for (const auto& ov : overlaps)
    for (uint64_t j : ov) ++m.cover_offsets_[j + 1];
  for (size_t i = 0; i < n; ++i) m.cover_offsets_[i + 1] += m.cover_offsets_[i];
  resize_with_huge_pages(m.cover_ids_, m.cover_offsets_.back());
  {
    std::vector<uint64_t> fill(m.cover_offsets_.begin(), m.cover_offsets_.end() - 1);
    for (uint32_t id = 0; id < np; ++id)
      for (uint64_t j : overlaps[id]) m.cover_ids_[fill[j]++] = id;
  }

  // Statistics.
  Box3 box;
  for (const Point& p : points) box.add(p.p);
  m.stats_.points = n;
  m.stats_.patches = static_cast<uint32_t>(np);
  m.stats_.diagonal = box.diagonal();
  double se = 0;
  for (uint32_t id = 0; id < np; ++id) {
    const PreparedPatch& p = m.patches_[id];
    m.stats_.overlap_points += p.overlap_points;
    m.stats_.grid_cells += uint64_t(p.spectrum.grid_nu) * p.spectrum.grid_nv;
    se += p.sda_rms * p.sda_rms * m.layout_.patches[id].points.size();
  }
  m.stats_.sda_rms = std::sqrt(se / n);
  return m;
}

std::vector<Point> SpectralModel::filter(std::span<const Point> points,
                                         const spectral::FilterChain& chain,
                                         FilterRunStats& stats) const {
  if (points.size() != layout_.home_patch.size())
    throw Error("filter: the points are not the ones the model was built from");
  const size_t np = patches_.size();
  const size_t n = points.size();
  std::vector<spectral::Spectrum> filtered(np);
  std::vector<blend::PatchSurface> surfaces(np);
  std::vector<double> patch_error(np, 0.0);

  // Spectral filtering and the inverse transform run as one stage per patch here; their
  // times are split by timing the filter alone in a first pass over the patches.
  // With regions the change is measured on the grids (not by Parseval), so it comes out of
  // the reconstruction and the two stages are timed as one.
  const bool regional = chain.has_regions();
  auto t0 = Clock::now();
  if (!regional) {
    for_each_patch(np, [&](uint32_t id) {
      const PreparedPatch& p = patches_[id];
      filtered[id] = p.spectrum;
      chain.apply(filtered[id], p.spectrum.du, p.spectrum.dv, p.spacing);
      patch_error[id] = spectral::parseval_error(p.spectrum, filtered[id]);
      spectral::Spectrum().c.swap(filtered[id].c);
    });
  }
  stats.times.spectral = seconds_since(t0);

  t0 = Clock::now();
  for_each_patch(np, [&](uint32_t id) {
    const PreparedPatch& p = patches_[id];
    filtered_surface(p, p.spectrum, p.weight, chain, surfaces[id],
                     regional ? &patch_error[id] : nullptr);
  });
  stats.times.inverse_dft = seconds_since(t0);

  // Reconstruction in patch order: positions are gathered into slots, blended there
  // (sequential reads of the positions and the cover lists), and scattered back at the end.
  t0 = Clock::now();
  struct Result {
    Eigen::Vector3d position;
    float normal[3];
    uint8_t refit, multi;
  };
  std::vector<Result> res;
  resize_with_huge_pages(res, n);
  for_each_patch(np, [&](uint32_t id) {
    const auto& ids = layout_.patches[id].points;
    const uint64_t b = patch_begin_[id];
    for (size_t k = 0; k < ids.size(); ++k) {
      const Point& q = points[ids[k]];
      res[b + k].position = pos(q);
      for (int a = 0; a < 3; ++a) res[b + k].normal[a] = q.n[a];  // input normal, for now
    }
  });
  for_each_patch(np, [&](uint32_t id) {
    const blend::PatchSurface& home = surfaces[id];
    const blend::PatchSurface* others[64];
    for (uint64_t slot = patch_begin_[id]; slot < patch_begin_[id + 1]; ++slot) {
      size_t k = 0;
      for (uint32_t c : covering_slot(slot))
        if (k < 64) others[k++] = &surfaces[c];
      Result& r = res[slot];
      const blend::BlendedPoint b = blend::blend_point(
          r.position, home, std::span<const blend::PatchSurface* const>(others, k),
          params_.blend);
      // Keep the input's orientation convention.
      const bool flip = b.normal.dot(Eigen::Vector3d(r.normal[0], r.normal[1], r.normal[2])) < 0;
      r.position = b.position;
      for (int a = 0; a < 3; ++a) {
        r.normal[a] = static_cast<float>(b.normal[a]);
        if (flip) r.normal[a] = -r.normal[a];
      }
      r.refit = b.refitted;
      r.multi = b.patches > 1;
    }
  });
  std::vector<Point> out;
  reserve_with_huge_pages(out, n);
  out.assign(points.begin(), points.end());
  for_each_patch(np, [&](uint32_t id) {
    const auto& ids = layout_.patches[id].points;
    const uint64_t b = patch_begin_[id];
    for (size_t k = 0; k < ids.size(); ++k) {
      const Result& r = res[b + k];
      Point& q = out[ids[k]];
      for (int a = 0; a < 3; ++a) {
        q.p[a] = r.position[a];
        q.n[a] = r.normal[a];
      }
    }
  });
  stats.times.reconstruction = seconds_since(t0);

  stats.points = n;
  stats.refitted_normals = 0;
  stats.blended_points = 0;
  for (const Result& r : res) {
    stats.refitted_normals += r.refit;
    stats.blended_points += r.multi;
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
