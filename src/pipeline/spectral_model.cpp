#include "specstream/pipeline/spectral_model.hpp"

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

// Per-thread scratch for preprocessing, so the per-patch work allocates nothing once warm.
struct PrepScratch {
  sda::SdaSolver solver;
  blend::BlendWeightBuilder weights;
  std::vector<Eigen::Vector3d> world;
  std::vector<Eigen::Vector3d> uvh;
  std::vector<Eigen::Vector2d> uv;
  std::vector<uint8_t> occupancy;
};

// Mean point spacing of a patch: sqrt(area / n), with the area the patch's points really
// cover rather than their bounding rectangle (an L-shaped patch fills half of it). The area is
// counted on a grid of cells holding about four samples each, where a covered cell is almost
// surely occupied, so the estimate is the same whatever shape the layout gave the patch.
double mean_spacing(std::span<const Eigen::Vector3d> uvh, const sda::Rect2& box,
                    std::vector<uint8_t>& occupancy) {
  const size_t n = uvh.size();
  const double area = box.width() * box.height();
  if (n == 0) return 1e-9;
  if (!(area > 0)) return std::max(1e-9, std::max(box.width(), box.height()) / n);
  const double cell = std::sqrt(4.0 * area / n);
  // At most ~n/4 counting cells, whatever the box's aspect ratio.
  const double max_cells = std::max(1.0, n / 4.0);
  int cu = std::max(1, int(std::min(max_cells, std::ceil(box.width() / cell))));
  int cv = std::max(1, int(std::min(max_cells, std::ceil(box.height() / cell))));
  while (double(cu) * cv > max_cells && (cu > 1 || cv > 1)) (cu >= cv ? cu : cv) = ((cu >= cv ? cu : cv) + 1) / 2;
  const double cw = box.width() / cu, ch = box.height() / cv;
  occupancy.assign(size_t(cu) * cv, 0);
  size_t occupied = 0;
  for (const auto& p : uvh) {
    const int i = std::clamp(int((p.x() - box.u0) / cw), 0, cu - 1);
    const int j = std::clamp(int((p.y() - box.v0) / ch), 0, cv - 1);
    uint8_t& o = occupancy[size_t(j) * cu + i];
    occupied += !o;
    o = 1;
  }
  return std::sqrt(std::min(area, occupied * cw * ch) / n);
}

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
  tbb::enumerable_thread_specific<PrepScratch> scratch;
  const double overlap_limit = 0.5 * params.layout.max_aperture + params.overlap_cone_widen;
  const double cos_overlap = std::cos(std::min(overlap_limit, M_PI));

  // SDA: frame, overlap, grid.
  auto t0 = Clock::now();
  for_each_patch(np, [&](uint32_t id) {
    PrepScratch& s = scratch.local();
    const layout::Patch& patch = m.layout_.patches[id];
    PreparedPatch& out = m.patches_[id];
    s.world.clear();
    for (uint32_t i : patch.points) s.world.push_back(pos(points[i]));
    out.frame = sda::make_patch_frame(patch.cone.axis, s.world, out.interior);
    // A patch whose points are (nearly) collinear, e.g. one scan line, has a degenerate box;
    // give its short side at least the spacing along the long side so grids stay sane.
    {
      const double w = out.interior.width(), h = out.interior.height();
      const double min_side = std::max(1e-9 * std::max(1.0, std::max(w, h)),
                                       std::max(w, h) / std::max<size_t>(1, patch.points.size()));
      if (w < min_side) out.interior.u0 -= 0.5 * (min_side - w), out.interior.u1 = out.interior.u0 + min_side;
      if (h < min_side) out.interior.v0 -= 0.5 * (min_side - h), out.interior.v1 = out.interior.v0 + min_side;
    }
    out.extended = sda::grow_box(out.interior, params.overlap);
    s.uvh.clear();
    for (const auto& w : s.world) s.uvh.push_back(out.frame.to_local(w));
    out.spacing = mean_spacing(s.uvh, out.interior, s.occupancy);
    const size_t n_interior = s.uvh.size();
    // Overlap: neighbours' points inside the extended box whose normals pass the widened cone.
    std::vector<uint32_t>& ov = overlaps[id];
    for (uint32_t nb : patch.neighbours) {
      for (uint32_t j : m.layout_.patches[nb].points) {
        const Eigen::Vector3d local = out.frame.to_local(pos(points[j]));
        if (!out.extended.contains(local.x(), local.y())) continue;
        if (nrm(points[j]).dot(out.frame.axis_n) < cos_overlap) continue;
        ov.push_back(j);
        s.uvh.push_back(local);
      }
    }
    out.overlap_points = static_cast<uint32_t>(ov.size());
    sda::HeightGrid& grid = grids[id];
    grid.set_geometry(out.extended, sda::grid_size(out.extended.width(), out.extended.height(),
                                                   s.uvh.size(), params.kappa));
    s.solver.fit(s.uvh, grid);
    double se = 0;
    for (size_t k = 0; k < n_interior; ++k) {
      const double d = grid.sample(s.uvh[k].x(), s.uvh[k].y()) - s.uvh[k].z();
      se += d * d;
    }
    out.sda_rms = std::sqrt(se / std::max<size_t>(1, n_interior));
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
    PrepScratch& s = scratch.local();
    PreparedPatch& out = m.patches_[id];
    s.uv.clear();
    for (uint32_t i : m.layout_.patches[id].points) {
      const Eigen::Vector3d l = out.frame.to_local(pos(points[i]));
      s.uv.emplace_back(l.x(), l.y());
    }
    out.weight.h.clear();
    s.weights.build(s.uv, out.interior, out.extended, params.overlap, out.spacing,
                    {grids[id].nu, grids[id].nv}, out.weight);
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

  auto t0 = Clock::now();
  for_each_patch(np, [&](uint32_t id) {
    const PreparedPatch& p = patches_[id];
    filtered[id] = p.spectrum;
    chain.apply(filtered[id], p.spectrum.du, p.spectrum.dv, p.spacing);
    patch_error[id] = spectral::parseval_error(p.spectrum, filtered[id]);
  });
  stats.times.spectral = seconds_since(t0);

  t0 = Clock::now();
  for_each_patch(np, [&](uint32_t id) {
    const PreparedPatch& p = patches_[id];
    blend::PatchSurface& s = surfaces[id];
    spectral::FftEngine::instance().inverse(filtered[id], s.height);
    spectral::Spectrum().c.swap(filtered[id].c);
    s.frame = p.frame;
    s.interior = p.interior;
    s.extended = p.extended;
    s.weight = p.weight;
    s.spacing = p.spacing;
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
