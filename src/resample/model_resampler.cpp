#include "specstream/resample/model_resampler.hpp"

#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <chrono>
#include <cmath>

#include "specstream/core/error.hpp"

namespace specstream::resample {
namespace {

using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

inline Eigen::Vector3d pos(const Point& p) { return {p.p[0], p.p[1], p.p[2]}; }

// The smoothing of the geometry surface (see the constructor).
constexpr const char* kGeometryFilter = "gaussian:wavelength=4s";

// How far beyond its own normal cone a patch still claims samples (radians).
constexpr double kClaimMargin = 10 * M_PI / 180;

template <class Body>
void for_each_patch(size_t count, Body&& body) {
  tbb::parallel_for(tbb::blocked_range<size_t>(0, count, 1),
                    [&](const tbb::blocked_range<size_t>& r) {
                      for (size_t p = r.begin(); p != r.end(); ++p)
                        body(static_cast<uint32_t>(p));
                    });
}

}  // namespace

struct ModelResampler::Scratch {
  std::vector<Eigen::Vector3d> uvh, normals;
  PointBuckets buckets;
  std::vector<NeighbourRate> neighbours;
  std::vector<Site> sites;
};

ModelResampler::ModelResampler(const pipeline::SpectralModel& model, std::span<const Point> points)
    : model_(model), points_(points) {
  const auto& layout = model.layout();
  if (points.size() != layout.home_patch.size())
    throw Error("resample: the points are not the ones the model was built from");
  const auto& patches = model.patches();
  const size_t np = patches.size();
  const auto& params = model.params();
  cos_overlap_ = std::cos(std::min(0.5 * params.layout.max_aperture + params.overlap_cone_widen, M_PI));

  // Points each patch sees: its interior, then the overlap points (the inverse of covering()).
  seen_offsets_.assign(np + 1, 0);
  for (uint32_t p = 0; p < np; ++p) seen_offsets_[p + 1] = layout.patches[p].points.size();
  for (uint32_t i = 0; i < points.size(); ++i)
    for (uint32_t c : model.covering(i)) ++seen_offsets_[c + 1];
  for (size_t p = 0; p < np; ++p) seen_offsets_[p + 1] += seen_offsets_[p];
  seen_ids_.resize(seen_offsets_.back());
  std::vector<uint64_t> fill(seen_offsets_.begin(), seen_offsets_.end() - 1);
  for (uint32_t p = 0; p < np; ++p)
    for (uint32_t i : layout.patches[p].points) seen_ids_[fill[p]++] = i;
  for (uint32_t i = 0; i < points.size(); ++i)
    for (uint32_t c : model.covering(i)) seen_ids_[fill[c]++] = i;

  geometry_.resize(np);
  profiles_.resize(np);
  const spectral::FilterChain geometry_chain(
      std::vector<spectral::FilterSpec>{spectral::parse_filter(kGeometryFilter)});
  tbb::enumerable_thread_specific<spectral::Spectrum> spectra;
  surface_spacing_.assign(np, 0);
  surface_area_.assign(np, 0);
  for_each_patch(np, [&](uint32_t id) {
    const pipeline::PreparedPatch& p = patches[id];
    blend::PatchSurface& g = geometry_[id];
    // The geometry that claims, areas and validity are decided on: the surface smoothed at a
    // few spacings, so that on a noisy scan (noise larger than the spacing) the slopes of the
    // noise do not pass for the shape. Positions never come from it.
    spectral::Spectrum& smooth = spectra.local();
    smooth = p.spectrum;
    geometry_chain.apply(smooth, smooth.du, smooth.dv, p.spacing);
    spectral::FftEngine::instance().inverse(smooth, g.height);
    g.frame = p.frame;
    g.interior = p.interior;
    g.extended = p.extended;
    g.weight = p.weight;
    g.spacing = p.spacing;
    profiles_[id] = profile_spectrum(p.spectrum);
  });

  // The surface area each patch owns: its claim (the same test placement uses) integrated over
  // a lattice of one point spacing. Claims depend on the surfaces and weights only, never on
  // the rates, so this is measured once; spacing = sqrt(area / points) then makes a factor-F
  // run give F times the points, and the count estimate of the bound search nearly exact.
  std::vector<PatchRate> unit(np);
  for (auto& r : unit) r.interval = 1;
  tbb::enumerable_thread_specific<Scratch> scratch;
  for_each_patch(np, [&](uint32_t id) {
    Scratch& s = scratch.local();
    const PatchSampling ctx = sampling(id, unit, nullptr, s);
    const size_t n = layout.patches[id].points.size();
    const double area = claimed_area(ctx, n);
    surface_area_[id] = area;
    surface_spacing_[id] = std::sqrt(area / std::max<size_t>(1, n));
  });
}

std::vector<PatchRate> ModelResampler::rates(const RateParams& params) const {
  std::vector<PatchRate> r(geometry_.size());
  const auto& patches = model_.patches();
  for (uint32_t id = 0; id < r.size(); ++id)
    r[id] = choose_rate(profiles_[id], surface_spacing_[id], params, patches[id].sda_rms);
  return r;
}

PatchSampling ModelResampler::sampling(uint32_t id, const std::vector<PatchRate>& rates,
                                       const std::vector<blend::PatchSurface>* filtered,
                                       Scratch& s) const {
  const auto& lp = model_.layout().patches[id];
  s.neighbours.clear();
  for (uint32_t nb : lp.neighbours) {
    NeighbourRate n;
    n.geometry = &geometry_[nb];
    n.filtered = filtered ? &(*filtered)[nb] : nullptr;
    n.density = rates[nb].density();
    n.id = nb;
    s.neighbours.push_back(n);
  }
  const blend::PatchSurface& g = geometry_[id];
  s.uvh.clear();
  s.normals.clear();
  for (uint64_t k = seen_offsets_[id]; k < seen_offsets_[id + 1]; ++k) {
    const Point& p = points_[seen_ids_[k]];
    s.uvh.push_back(g.frame.to_local(pos(p)));
    s.normals.push_back(g.frame.direction_to_local(Eigen::Vector3d(p.n[0], p.n[1], p.n[2])));
  }
  s.buckets.build(s.uvh, s.normals, g.extended, g.spacing);
  PatchSampling ctx;
  ctx.id = id;
  ctx.geometry = &g;
  ctx.filtered = filtered ? &(*filtered)[id] : nullptr;
  ctx.density = rates[id].density();
  ctx.interval = rates[id].interval;
  ctx.neighbours = s.neighbours;
  ctx.buckets = &s.buckets;
  ctx.cos_overlap = cos_overlap_;
  ctx.surface_tolerance = 2.5 * g.spacing + 2 * model_.patches()[id].sda_rms;
  ctx.plane_tolerance = 0.5 * g.spacing + 3 * model_.patches()[id].sda_rms;
  ctx.cos_claim = std::cos(std::min(lp.cone.half_angle + kClaimMargin, M_PI));
  return ctx;
}

uint64_t ModelResampler::count(const std::vector<PatchRate>& rates) const {
  const size_t np = geometry_.size();
  std::vector<uint64_t> counts(np, 0);
  tbb::enumerable_thread_specific<Scratch> scratch;
  const SamplePattern& pattern = SamplePattern::standard();
  for_each_patch(np, [&](uint32_t id) {
    Scratch& s = scratch.local();
    counts[id] = count_samples(sampling(id, rates, nullptr, s), pattern);
  });
  uint64_t n = 0;
  for (uint64_t c : counts) n += c;
  return n;
}

double ModelResampler::estimate_count(const std::vector<PatchRate>& rates) const {
  double n = 0;
  for (size_t id = 0; id < rates.size(); ++id) n += surface_area_[id] * rates[id].density();
  return n;
}

double ModelResampler::find_error_bound(const ResampleOptions& options, uint32_t* passes,
                                        uint64_t* count_out) const {
  const double target = double(options.target_points);
  if (!(target > 0)) throw UsageError("resample: the target point count must be positive");
  RateParams rp = options.rate;
  rp.keep_power = 0;
  rp.factor = 0;
  auto est = [&](double e) {
    rp.max_error = e;
    return estimate_count(rates(rp));
  };
  auto real_count = [&](double e) {
    rp.max_error = e;
    return count(rates(rp));
  };
  return search_error_bound(est, real_count, target, diagonal(), options.target_tolerance,
                            options.max_count_passes, passes, count_out);
}

std::vector<double> ModelResampler::local_intervals(const std::vector<PatchRate>& rates) const {
  std::vector<double> out(points_.size(), 0);
  tbb::enumerable_thread_specific<Scratch> scratch;
  for_each_patch(geometry_.size(), [&](uint32_t id) {
    Scratch& s = scratch.local();
    const PatchSampling ctx = sampling(id, rates, nullptr, s);
    for (uint32_t i : model_.layout().patches[id].points)
      out[i] = 1.0 / std::sqrt(blended_density_at(ctx, pos(points_[i])));
  });
  return out;
}

std::vector<Point> ModelResampler::run(const ResampleOptions& options, ResampleStats& stats) const {
  stats = ResampleStats{};
  const size_t np = geometry_.size();
  const auto& patches = model_.patches();
  const auto& layout = model_.layout();
  RateParams rp = options.rate;
  auto t0 = Clock::now();
  if (options.target_points > 0) {
    rp.max_error = find_error_bound(options, &stats.count_passes);
    rp.keep_power = 0;
    rp.factor = 0;
  }
  stats.times.search = seconds_since(t0);
  stats.max_error = rp.max_error;
  stats.keep_power = rp.keep_power;
  stats.factor = rp.factor;
  const std::vector<PatchRate> rate = rates(rp);

  // Band-limited surfaces.
  t0 = Clock::now();
  std::vector<blend::PatchSurface> filtered(np);
  tbb::enumerable_thread_specific<spectral::Spectrum> spectra;
  for_each_patch(np, [&](uint32_t id) {
    const pipeline::PreparedPatch& p = patches[id];
    blend::PatchSurface& f = filtered[id];
    f.frame = p.frame;
    f.interior = p.interior;
    f.extended = p.extended;
    f.weight = p.weight;
    f.spacing = p.spacing;
    if (rate[id].cutoff_bin < 0) {
      spectral::FftEngine::instance().inverse(p.spectrum, f.height);
      return;
    }
    spectral::Spectrum& s = spectra.local();
    s = p.spectrum;
    band_limit(s, profiles_[id], rate[id].cutoff_bin);
    spectral::FftEngine::instance().inverse(s, f.height);
  });
  stats.times.filter = seconds_since(t0);

  // Placement and evaluation, then the distance of every input point to the output surface.
  std::vector<std::vector<Point>> per_patch(np);
  std::vector<uint64_t> refitted(np, 0);
  std::vector<double> patch_se(np, 0), patch_max(np, 0);
  tbb::enumerable_thread_specific<Scratch> scratch;
  const SamplePattern& pattern = SamplePattern::standard();
  std::vector<double> place_seconds(np, 0), eval_seconds(np, 0), measure_seconds(np, 0);
  t0 = Clock::now();
  for_each_patch(np, [&](uint32_t id) {
    Scratch& s = scratch.local();
    auto ta = Clock::now();
    const PatchSampling ctx = sampling(id, rate, &filtered, s);
    s.sites.clear();
    place_samples(ctx, pattern, s.sites);
    auto tb = Clock::now();
    place_seconds[id] = std::chrono::duration<double>(tb - ta).count();
    std::span<const uint32_t> seen(seen_ids_.data() + seen_offsets_[id],
                                   seen_ids_.data() + seen_offsets_[id + 1]);
    per_patch[id].reserve(s.sites.size());
    refitted[id] = evaluate_samples(ctx, s.sites, points_, seen, model_.params().blend,
                                    per_patch[id]);
    auto tc = Clock::now();
    eval_seconds[id] = std::chrono::duration<double>(tc - tb).count();
    if (!options.measure) return;
    const blend::PatchSurface* others[64];
    double se = 0, mx = 0;
    for (uint32_t i : layout.patches[id].points) {
      size_t k = 0;
      for (uint32_t c : model_.covering(i))
        if (k < 64) others[k++] = &filtered[c];
      const Eigen::Vector3d x = pos(points_[i]);
      const blend::BlendedPoint b = blend::blend_point(
          x, filtered[id], std::span<const blend::PatchSurface* const>(others, k),
          model_.params().blend);
      const double d = std::abs((x - b.position).dot(b.normal));
      se += d * d;
      mx = std::max(mx, d);
    }
    patch_se[id] = se;
    patch_max[id] = mx;
    measure_seconds[id] = std::chrono::duration<double>(Clock::now() - tc).count();
  });

  const double wall = seconds_since(t0);
  std::vector<Point> out;
  size_t total = 0;
  for (const auto& v : per_patch) total += v.size();
  out.reserve(total);
  for (auto& v : per_patch) {
    out.insert(out.end(), v.begin(), v.end());
    std::vector<Point>().swap(v);
  }

  // Statistics, reduced in patch order.
  stats.points_in = points_.size();
  stats.points_out = out.size();
  stats.patches = static_cast<uint32_t>(np);
  double se = 0, nodes = 0, kept = 0, signal = 0, mse = 0, wsum = 0, iv = 0;
  stats.interval_min = np ? 1e300 : 0;
  for (uint32_t id = 0; id < np; ++id) {
    const PatchRate& r = rate[id];
    stats.estimated_error_max = std::max(stats.estimated_error_max, r.error);
    se += r.error * r.error * profiles_[id].nodes;
    nodes += profiles_[id].nodes;
    kept += r.kept;
    signal += r.signal;
    stats.filtered_patches += r.cutoff_bin >= 0;
    stats.refitted_normals += refitted[id];
    mse += patch_se[id];
    stats.measured_error_max = std::max(stats.measured_error_max, patch_max[id]);
    const double w = double(layout.patches[id].points.size());
    iv += w * r.interval;
    wsum += w;
    stats.interval_min = std::min(stats.interval_min, r.interval);
    stats.interval_max = std::max(stats.interval_max, r.interval);
    stats.times.placement += place_seconds[id];
    stats.times.evaluation += eval_seconds[id];
    stats.times.measurement += measure_seconds[id];
  }
  // Per-task seconds are summed over threads: turn them into shares of the wall time.
  const double cpu = stats.times.placement + stats.times.evaluation + stats.times.measurement;
  if (cpu > 0) {
    stats.times.placement *= wall / cpu;
    stats.times.evaluation *= wall / cpu;
    stats.times.measurement *= wall / cpu;
  }
  stats.estimated_error_rms = nodes > 0 ? std::sqrt(se / nodes) : 0;
  stats.signal_power_kept = signal > 0 ? kept / signal : 1;
  stats.measured_error_rms = points_.empty() ? 0 : std::sqrt(mse / points_.size());
  stats.interval_mean = wsum > 0 ? iv / wsum : 0;
  return out;
}

}  // namespace specstream::resample
