#include "specstream/resample/job_resampler.hpp"

#include <tbb/enumerable_thread_specific.h>
#include <algorithm>
#include <cerrno>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <numeric>

#include "../pipeline/engine_internal.hpp"
#include "specstream/core/error.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/layout/patch_records.hpp"
#include "specstream/pipeline/engine.hpp"
#include "specstream/store/store.hpp"

namespace specstream::resample {
namespace {

namespace fs = std::filesystem;
using pipeline::detail::Clock;
using pipeline::detail::seconds_since;

inline Eigen::Vector3d pos(const Point& p) {
  return {p.p[0], p.p[1], p.p[2]};
}

// The same smoothing of the geometry surface and claim margin as the in-memory driver
// (model_resampler.cpp), so both decide claims and areas alike.
constexpr const char* kGeometryFilter = "gaussian:wavelength=4s";
constexpr double kClaimMargin = 10 * M_PI / 180;

std::string job_file(const std::string& dir, const char* name) {
  return (fs::path(dir) / name).string();
}

// What the job's layout was made with (layout.json): the parameters placement depends on.
struct JobParams {
  spectral::Boundary boundary = spectral::kDefaultBoundary;
  double cos_overlap = 0;
  blend::BlendParams blend;
};

JobParams read_job_params(const std::string& dir) {
  const std::string path = job_file(dir, "layout.json");
  std::ifstream f(path);
  if (!f) throw IoError("open", path, errno);
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(f);
  } catch (const std::exception& e) {
    throw FormatError(path + ": " + e.what());
  }
  pipeline::SpectralParams defaults;
  const double aperture = j.value("max_aperture", defaults.layout.max_aperture);
  const double widen = j.value("overlap_cone_widen", defaults.overlap_cone_widen);
  JobParams p;
  p.cos_overlap = std::cos(std::min(0.5 * aperture + widen, M_PI));
  const std::string b = j.value("boundary", std::string(spectral::boundary_name(p.boundary)));
  bool known = false;
  for (auto m : {spectral::Boundary::kPeriodic, spectral::Boundary::kDetrend,
                 spectral::Boundary::kMirror, spectral::Boundary::kDetrendMirror})
    if (b == spectral::boundary_name(m)) p.boundary = m, known = true;
  if (!known) throw FormatError(path + ": unknown boundary '" + b + "'");
  p.blend = defaults.blend;
  return p;
}

void require_records(const std::string& dir) {
  if (!fs::is_directory(dir)) throw Error("'" + dir + "' is not a directory");
  if (!fs::exists(job_file(dir, "patches.rec")))
    throw Error("'" + dir +
                "' has no patch records (patches.rec): lay it out first with "
                "`specstream layout STORE --job " +
                dir + "` or `specstream run IN OUT --job " + dir + "`");
  if (!fs::exists(job_file(dir, "layout.json")) || !fs::exists(job_file(dir, "points.store")))
    throw Error("'" + dir +
                "' is not a laid-out job directory (layout.json or points.store "
                "missing): run `specstream layout` first");
}

// A patch's surfaces: the smoothed geometry that claims and validity are decided on (with
// the blending weight), the band-limited one positions come from (pass 2 only), and the
// store ids of its overlap points (to find which patches cover a point).
struct Surfaces {
  blend::PatchSurface geometry, filtered;
  std::vector<uint64_t> overlap_ids;
  std::vector<uint32_t> asked_by;  // the patches that need them: the patch and its neighbours
};
const std::vector<uint32_t>& asked_by(const Surfaces& s) {
  return s.asked_by;
}

uint64_t surfaces_bytes(const Surfaces& s) {
  return sizeof(Surfaces) +
         4 * (s.geometry.height.h.capacity() + s.geometry.weight.h.capacity() +
              s.filtered.height.h.capacity() + s.filtered.weight.h.capacity()) +
         8 * s.overlap_ids.capacity() + 4 * s.asked_by.capacity();
}

void copy_frame(const layout::PatchRecord& r, blend::PatchSurface& s) {
  s.frame = r.frame;
  s.interior = r.interior;
  s.extended = r.extended;
  s.spacing = r.spacing;
}

// Scratch a worker reuses across patches.
struct Scratch {
  spectral::Spectrum spectrum, work;
  std::vector<Point> seen;  // interior points, then overlap points (ascending store ids)
  std::vector<uint32_t> seen_ids;
  std::vector<Eigen::Vector3d> uvh, normals;
  PointBuckets buckets;
  std::vector<NeighbourRate> neighbours;
  std::vector<Site> sites;
  // The measure's blend of the interior points.
  blend::PatchBlender blender;
  blend::Cover cover;
  std::vector<const blend::PatchSurface*> others;
  std::vector<Eigen::Vector3d> x;
  std::vector<blend::BlendedPoint> blended;
};

class Job {
 public:
  Job(const std::string& dir, uint64_t memory)
      : dir_(dir),
        params_(read_job_params(dir)),
        plan_(pipeline::plan_memory(memory, pipeline::detail::worker_threads())),
        records_(job_file(dir, "patches.rec")),
        pts_(job_file(dir, "points.store"), reader_options(plan_)),
        geometry_chain_(
            std::vector<spectral::FilterSpec>{spectral::parse_filter(kGeometryFilter)}) {
    if (records_.file_id() != pts_.store_id())
      throw Error(dir + ": patches.rec does not belong to points.store (different ids)");
    if (records_.count() == 0)
      throw Error("'" + dir + "' has no patch records (patches.rec is empty)");
  }

  const layout::PatchRecordReader& records() const { return records_; }
  const store::StoreReader& points() const { return pts_; }
  const pipeline::MemoryPlan& plan() const { return plan_; }
  const JobParams& params() const { return params_; }

  // Surfaces of a patch from its record. `profile` (out, optional) receives its spectrum's
  // radial energy profile; with `rate`, the band-limited surface is made too.
  std::shared_ptr<const Surfaces> make(const layout::PatchRecord& r, const PatchRate* rate,
                                       SpectrumProfile* profile) const {
    thread_local spectral::Spectrum spectrum, smooth;
    auto s = std::make_shared<Surfaces>();
    pipeline::detail::patch_and_neighbours(r.id, r.neighbours, s->asked_by);
    spectral::FftEngine::instance().forward(r.grid, spectrum, params_.boundary);
    smooth = spectrum;
    geometry_chain_.apply(smooth, smooth.du, smooth.dv, r.spacing);
    spectral::FftEngine::instance().inverse(smooth, s->geometry.height);
    copy_frame(r, s->geometry);
    s->geometry.weight = r.weight;
    SpectrumProfile local;
    SpectrumProfile& prof = profile ? *profile : local;
    if (profile || (rate && rate->cutoff_bin >= 0)) prof = profile_spectrum(spectrum);
    if (rate) {
      if (rate->cutoff_bin >= 0) band_limit(spectrum, prof, rate->cutoff_bin);
      spectral::FftEngine::instance().inverse(spectrum, s->filtered.height);
      copy_frame(r, s->filtered);
      s->filtered.weight = r.weight;
      s->overlap_ids = r.overlap_ids;
    }
    return s;
  }

  // The points a patch sees: its interior, then its overlap points, into s.seen.
  void load_seen(const layout::PatchRecord& r, Scratch& s) const {
    s.seen.clear();
    for (const auto& range : r.interior_ranges)
      pipeline::detail::read_range(pts_, range.begin, range.count, s.seen);
    const uint64_t per = pts_.chunk_points();
    std::shared_ptr<const store::DecodedChunk> chunk;
    for (uint64_t g : r.overlap_ids) {
      if (!chunk || g < chunk->first_point || g >= chunk->first_point + chunk->points.size())
        chunk = pts_.chunk(g / per);
      s.seen.push_back(chunk->points[g - chunk->first_point]);
    }
    s.seen_ids.resize(s.seen.size());
    std::iota(s.seen_ids.begin(), s.seen_ids.end(), 0u);
  }

  // The sampling context of a patch (as ModelResampler::sampling): neighbours' surfaces and
  // densities, buckets of the points it sees (s.seen must be loaded).
  PatchSampling sampling(const layout::PatchRecord& r, const Surfaces& home,
                         std::span<const std::shared_ptr<const Surfaces>> nbs,
                         std::span<const double> nb_density, double density, double interval,
                         bool filtered, Scratch& s) const {
    s.neighbours.clear();
    for (size_t k = 0; k < nbs.size(); ++k) {
      NeighbourRate n;
      n.geometry = &nbs[k]->geometry;
      n.filtered = filtered ? &nbs[k]->filtered : nullptr;
      n.density = nb_density[k];
      n.id = r.neighbours[k];
      s.neighbours.push_back(n);
    }
    const blend::PatchSurface& g = home.geometry;
    s.uvh.clear();
    s.normals.clear();
    for (const Point& p : s.seen) {
      s.uvh.push_back(g.frame.to_local(pos(p)));
      s.normals.push_back(g.frame.direction_to_local(Eigen::Vector3d(p.n[0], p.n[1], p.n[2])));
    }
    s.buckets.build(s.uvh, s.normals, g.extended, g.spacing);
    PatchSampling ctx;
    ctx.id = r.id;
    ctx.geometry = &g;
    ctx.filtered = filtered ? &home.filtered : nullptr;
    ctx.density = density;
    ctx.interval = interval;
    ctx.neighbours = s.neighbours;
    ctx.buckets = &s.buckets;
    ctx.cos_overlap = params_.cos_overlap;
    ctx.surface_tolerance = 2.5 * g.spacing + 2 * r.sda_rms;
    ctx.plane_tolerance = 0.5 * g.spacing + 3 * r.sda_rms;
    ctx.cos_claim = std::cos(std::min(r.cone.half_angle + kClaimMargin, M_PI));
    return ctx;
  }

 private:
  static store::ReaderOptions reader_options(const pipeline::MemoryPlan& plan) {
    store::ReaderOptions ro;
    ro.cache_bytes = plan.chunk_cache;
    return ro;
  }
  std::string dir_;
  JobParams params_;
  pipeline::MemoryPlan plan_;
  layout::PatchRecordReader records_;
  store::StoreReader pts_;
  spectral::FilterChain geometry_chain_;
};

// Pass 1's result for one patch.
struct RateMsg {
  uint32_t id = 0;
  PatchRate rate;
  SpectrumProfile profile;
  double nodes = 0, area = 0, spacing = 0, sda_rms = 0;
  uint64_t interior = 0;
};

// Pass 2's result for one patch.
struct OutMsg {
  uint32_t id = 0;
  std::vector<Point> points;
  uint64_t refitted = 0;
  double se = 0, max = 0;
  double place = 0, eval = 0, measure = 0;
};

}  // namespace

double job_diagonal(const std::string& job_dir) {
  require_records(job_dir);
  store::StoreReader pts(job_file(job_dir, "points.store"));
  return pts.bounds().diagonal();
}

uint64_t job_point_count(const std::string& job_dir) {
  require_records(job_dir);
  store::StoreReader pts(job_file(job_dir, "points.store"));
  return pts.count();
}

JobResampleStats resample_job(const std::string& job_dir, const std::string& output,
                              const JobResampleOptions& options) {
  const auto t_start = Clock::now();
  pipeline::detail::PeakSampler sampler;
  require_records(job_dir);
  const RateParams rp = options.rate;
  if (!(rp.max_error > 0) && !(rp.keep_power > 0) && !(rp.factor > 0) && options.target_points == 0)
    throw UsageError("resample_job: give a max error, a kept power, a factor or a target count");
  Job job(job_dir, options.memory);
  const auto& records = job.records();
  const uint32_t np = records.count();
  const uint32_t in_flight = job.plan().in_flight;
  tbb::enumerable_thread_specific<Scratch> scratch;

  JobResampleStats stats;
  stats.max_error = rp.max_error;
  stats.keep_power = rp.keep_power;
  stats.factor = rp.factor;

  // ---- Pass 1: rates. The claimed area of a patch (the same lattice test as the in-memory
  // driver, with unit rates: claims never depend on rates) gives its surface spacing; its
  // spectrum's profile and its SDA error give the rest. Without a count target only the rate
  // is kept per patch; a target search keeps the profiles too (a few hundred bytes a patch).
  const bool search = options.target_points > 0;
  auto t0 = Clock::now();
  std::vector<PatchRate> rates(np);
  std::vector<double> nodes(np, 0), spacing(np, 0), area_of(np, 0), sda_rms(np, 0);
  std::vector<uint64_t> interior(np, 0);
  std::vector<SpectrumProfile> profiles(search ? np : 0);
  // Smoothed geometry surfaces, shared by pass 1 and the count passes of a search.
  auto geometry =
      std::make_unique<pipeline::detail::NextUseCache<Surfaces>>(job.plan().surface_cache);
  auto geometry_of = [&](uint32_t nb, uint32_t now) {
    return geometry->get(
        nb, now,
        [&] {
          layout::PatchRecord q;
          records.read(nb, q);
          return job.make(q, nullptr, nullptr);
        },
        asked_by, surfaces_bytes);
  };
  pipeline::detail::ordered_stream<RateMsg>(
      0, np, in_flight,
      [&](uint32_t id) {
        auto m = std::make_shared<RateMsg>();
        m->id = id;
        layout::PatchRecord r;
        records.read(id, r);
        // The home's own entry is made here (its profile comes with it).
        auto home = job.make(r, nullptr, &m->profile);
        geometry->get(
            id, id, [&] { return home; }, asked_by, surfaces_bytes);
        std::vector<std::shared_ptr<const Surfaces>> nbs;
        nbs.reserve(r.neighbours.size());
        for (uint32_t nb : r.neighbours) nbs.push_back(geometry_of(nb, id));
        Scratch& s = scratch.local();
        job.load_seen(r, s);
        const std::vector<double> unit(nbs.size(), 1.0);
        const PatchSampling ctx = job.sampling(r, *home, nbs, unit, 1.0, 1.0, false, s);
        const uint64_t n = r.interior_count();
        const double area = claimed_area(ctx, n);
        m->area = area;
        m->spacing = std::sqrt(area / double(std::max<uint64_t>(1, n)));
        m->sda_rms = r.sda_rms;
        if (!search) m->rate = choose_rate(m->profile, m->spacing, rp, r.sda_rms);
        m->nodes = m->profile.nodes;
        m->interior = n;
        return m;
      },
      [&](RateMsg& m) {
        rates[m.id] = m.rate;
        nodes[m.id] = m.nodes;
        interior[m.id] = m.interior;
        spacing[m.id] = m.spacing;
        area_of[m.id] = m.area;
        sda_rms[m.id] = m.sda_rms;
        if (search) profiles[m.id] = std::move(m.profile);
      });
  stats.seconds_rates = seconds_since(t0);

  // ---- Count target: the bound search of ModelResampler::find_error_bound, with the count
  // estimate from the patches' areas (in memory, no I/O) and each real count one streamed
  // placement pass over the geometry surfaces.
  if (search) {
    t0 = Clock::now();
    auto rates_for = [&](double e) {
      RateParams q = rp;
      q.max_error = e;
      q.keep_power = 0;
      q.factor = 0;
      std::vector<PatchRate> out(np);
      for (uint32_t id = 0; id < np; ++id)
        out[id] = choose_rate(profiles[id], spacing[id], q, sda_rms[id]);
      return out;
    };
    auto est = [&](double e) {
      const auto r = rates_for(e);
      double n = 0;
      for (uint32_t id = 0; id < np; ++id) n += area_of[id] * r[id].density();
      return n;
    };
    struct CountMsg {
      uint32_t id = 0;
      uint64_t count = 0;
    };
    auto count = [&](const std::vector<PatchRate>& r) {
      uint64_t total = 0;
      const SamplePattern& pattern = SamplePattern::standard();
      pipeline::detail::ordered_stream<CountMsg>(
          0, np, in_flight,
          [&](uint32_t id) {
            auto m = std::make_shared<CountMsg>();
            m->id = id;
            layout::PatchRecord rec;
            records.read(id, rec);
            auto home = geometry_of(id, id);
            std::vector<std::shared_ptr<const Surfaces>> nbs;
            std::vector<double> density;
            for (uint32_t nb : rec.neighbours) {
              nbs.push_back(geometry_of(nb, id));
              density.push_back(r[nb].density());
            }
            Scratch& s = scratch.local();
            job.load_seen(rec, s);
            m->count = count_samples(
                job.sampling(rec, *home, nbs, density, r[id].density(), r[id].interval, false, s),
                pattern);
            return m;
          },
          [&](CountMsg& m) { total += m.count; });
      return total;
    };
    const double best_e = search_error_bound(
        est, [&](double e) { return count(rates_for(e)); }, double(options.target_points),
        job.points().bounds().diagonal(), options.target_tolerance, options.max_count_passes,
        &stats.count_passes);
    rates = rates_for(best_e);
    stats.max_error = best_e;
    stats.keep_power = 0;
    stats.factor = 0;
    stats.times.search = seconds_since(t0);
    std::vector<SpectrumProfile>().swap(profiles);
  }

  // ---- Pass 2: band limiting, placement, evaluation, measurement, in patch order.
  geometry.reset();  // its budget goes to the surfaces of pass 2
  t0 = Clock::now();
  io::WriteOptions wo;
  wo.ascii = options.ascii;
  wo.attributes = job.points().attributes();
  std::unique_ptr<io::PointWriter> writer = io::create_point_writer(output, wo);
  std::vector<uint64_t> refitted(np, 0);
  std::vector<double> patch_se(np, 0), patch_max(np, 0);
  uint64_t points_out = 0;
  double t_place = 0, t_eval = 0, t_measure = 0;
  const SamplePattern& pattern = SamplePattern::standard();
  pipeline::detail::NextUseCache<Surfaces> surfaces(job.plan().surface_cache);
  const blend::BlendParams& blend = job.params().blend;
  pipeline::detail::ordered_stream<OutMsg>(
      0, np, in_flight,
      [&](uint32_t id) {
        auto m = std::make_shared<OutMsg>();
        m->id = id;
        layout::PatchRecord r;
        records.read(id, r);
        auto home = surfaces.get(
            id, id, [&] { return job.make(r, &rates[id], nullptr); }, asked_by, surfaces_bytes);
        std::vector<std::shared_ptr<const Surfaces>> nbs;
        std::vector<double> density;
        nbs.reserve(r.neighbours.size());
        for (uint32_t nb : r.neighbours) {
          nbs.push_back(surfaces.get(
              nb, id,
              [&] {
                layout::PatchRecord q;
                records.read(nb, q);
                return job.make(q, &rates[nb], nullptr);
              },
              asked_by, surfaces_bytes));
          density.push_back(rates[nb].density());
        }
        Scratch& s = scratch.local();
        auto ta = Clock::now();
        job.load_seen(r, s);
        const PatchSampling ctx =
            job.sampling(r, *home, nbs, density, rates[id].density(), rates[id].interval, true, s);
        s.sites.clear();
        place_samples(ctx, pattern, s.sites);
        auto tb = Clock::now();
        m->place = std::chrono::duration<double>(tb - ta).count();
        m->points.reserve(s.sites.size());
        m->refitted = evaluate_samples(ctx, s.sites, s.seen, s.seen_ids, blend, m->points);
        auto tc = Clock::now();
        m->eval = std::chrono::duration<double>(tc - tb).count();
        if (!options.measure) return m;
        // Every interior point against the blended band-limited surface: the covering patches
        // are the neighbours whose (ascending) overlap ids hold the point.
        pipeline::detail::build_cover(r.interior_ranges, nbs, s.cover);
        s.others.clear();
        for (const auto& nb : nbs) s.others.push_back(&nb->filtered);
        const uint64_t interior = r.interior_count();
        s.x.resize(interior);
        for (size_t k = 0; k < interior; ++k) s.x[k] = pos(s.seen[k]);
        s.blended.resize(interior);
        s.blender.blend(s.x, home->filtered, s.others, s.cover, blend, s.blended);
        for (size_t k = 0; k < interior; ++k) {
          const blend::BlendedPoint& b = s.blended[k];
          const double d = std::abs((s.x[k] - b.position).dot(b.normal));
          m->se += d * d;
          m->max = std::max(m->max, d);
        }
        m->measure = std::chrono::duration<double>(Clock::now() - tc).count();
        return m;
      },
      [&](const OutMsg& m) {
        writer->write(m.points.data(), m.points.size());
        points_out += m.points.size();
        refitted[m.id] = m.refitted;
        patch_se[m.id] = m.se;
        patch_max[m.id] = m.max;
        t_place += m.place;
        t_eval += m.eval;
        t_measure += m.measure;
      });
  writer->commit();
  stats.seconds_output = seconds_since(t0);
  stats.surfaces_computed = surfaces.made();

  // Statistics, reduced in patch order (as ModelResampler::run).
  stats.points_in = job.points().count();
  stats.points_out = points_out;
  stats.patches = np;
  double se = 0, node_sum = 0, kept = 0, signal = 0, mse = 0, wsum = 0, iv = 0;
  stats.interval_min = 1e300;
  for (uint32_t id = 0; id < np; ++id) {
    const PatchRate& r = rates[id];
    stats.estimated_error_max = std::max(stats.estimated_error_max, r.error);
    se += r.error * r.error * nodes[id];
    node_sum += nodes[id];
    kept += r.kept;
    signal += r.signal;
    stats.filtered_patches += r.cutoff_bin >= 0;
    stats.refitted_normals += refitted[id];
    mse += patch_se[id];
    stats.measured_error_max = std::max(stats.measured_error_max, patch_max[id]);
    const double w = double(interior[id]);
    iv += w * r.interval;
    wsum += w;
    stats.interval_min = std::min(stats.interval_min, r.interval);
    stats.interval_max = std::max(stats.interval_max, r.interval);
  }
  stats.estimated_error_rms = node_sum > 0 ? std::sqrt(se / node_sum) : 0;
  stats.signal_power_kept = signal > 0 ? kept / signal : 1;
  stats.measured_error_rms = stats.points_in == 0 ? 0 : std::sqrt(mse / double(stats.points_in));
  stats.interval_mean = wsum > 0 ? iv / wsum : 0;
  // Per-patch seconds are thread seconds: turn them into shares of pass 2's wall time.
  const double cpu = t_place + t_eval + t_measure;
  const double wall = stats.seconds_output;
  if (cpu > 0) {
    stats.times.placement = t_place * wall / cpu;
    stats.times.evaluation = t_eval * wall / cpu;
    stats.times.measurement = t_measure * wall / cpu;
  }
  stats.times.filter = stats.seconds_rates;
  stats.peak_private = sampler.stop();
  stats.seconds = seconds_since(t_start);
  return stats;
}

}  // namespace specstream::resample
