// `specstream subsample IN OUT`: error-controlled Fourier subsampling (and upsampling) of a
// point set with normals held in memory; voxel-grid and random subsampling as baselines. On a
// laid-out job directory it runs out of core, streaming patch by patch within --memory.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/core/units.hpp"
#include "specstream/geom/box.hpp"
#include "specstream/resample/baselines.hpp"
#include "specstream/resample/job_resampler.hpp"
#include "specstream/resample/model_resampler.hpp"
#include "support.hpp"

namespace specstream::cli {
namespace {

struct SubsampleOptions {
  std::string input, output, report;
  std::string max_error, keep_power, target_points, method = "spectral", memory;
  double factor = 0, max_interval = 8, min_interval = 1;
  bool ascii = false, strict = false, no_measure = false;
  uint32_t leaf_min = 25, leaf_max = 100, max_patch_points = 4000;
  double max_patch_extent = 0, max_aperture_deg = 90, overlap = 0.1, kappa = 1.0;
  uint64_t seed = 1;
};

// A length in model units ("0.002"), or relative to the bounding-box diagonal: "0.05%" (percent)
// or "0.0005d" (fraction).
double parse_error_bound(const std::string& text, double diagonal) {
  if (text.empty()) return 0;
  std::string t = text;
  double scale = 1;
  if (t.back() == '%') scale = 0.01 * diagonal, t.pop_back();
  else if (t.back() == 'd') scale = diagonal, t.pop_back();
  size_t used = 0;
  double v = 0;
  try {
    v = std::stod(t, &used);
  } catch (const std::exception&) {
    used = 0;
  }
  if (used != t.size() || !(v > 0) || !std::isfinite(v))
    throw UsageError("--max-error: '" + text + "' is not a positive length (model units, or "
                     "relative to the diagonal as '0.05%' or '0.0005d')");
  return v * scale;
}

// A fraction: "98%" or "0.98".
double parse_fraction(const std::string& text, const char* option) {
  if (text.empty()) return 0;
  std::string t = text;
  double scale = 1;
  if (t.back() == '%') scale = 0.01, t.pop_back();
  size_t used = 0;
  double v = 0;
  try {
    v = std::stod(t, &used);
  } catch (const std::exception&) {
    used = 0;
  }
  v *= scale;
  if (used != t.size() || !(v > 0) || !(v <= 1))
    throw UsageError(std::string(option) + ": '" + text + "' is not a fraction in (0, 1] "
                     "('98%' or '0.98')");
  return v;
}

// A count ("287165", "300k"), or a percentage of the input ("10%").
uint64_t parse_target(const std::string& text, uint64_t input_count) {
  if (text.empty()) return 0;
  if (text.back() == '%') {
    const double f = parse_fraction(text, "--target-points");
    return std::max<uint64_t>(1, uint64_t(std::llround(f * double(input_count))));
  }
  const uint64_t n = parse_count(text);
  if (n == 0) throw UsageError("--target-points must be positive");
  return n;
}

// A directory holding a job (made by `layout --job` or `run --job`), whether or not its patch
// records are there yet (the driver says what is missing).
bool looks_like_job(const std::string& path) {
  namespace fs = std::filesystem;
  if (!fs::is_directory(path)) return false;
  for (const char* f : {"layout.json", "job.json", "patches.rec", "points.store"})
    if (fs::exists(fs::path(path) / f)) return true;
  return false;
}

// A laid-out job: the out-of-core driver, streaming, in bounded memory.
void run_job_subsample(const SubsampleOptions& o) {
  using Clock = std::chrono::steady_clock;
  const auto t_start = Clock::now();
  if (o.method != "spectral")
    throw UsageError("--method " + o.method + " works on a point file or store, not on a job "
                     "directory");
  resample::JobResampleOptions jo;
  pipeline::EngineParams engine;
  apply_memory_option(o.memory, engine);
  jo.memory = engine.memory;
  jo.ascii = o.ascii;
  jo.measure = !o.no_measure;
  const double diag = resample::job_diagonal(o.input);
  jo.target_points = parse_target(o.target_points, resample::job_point_count(o.input));
  jo.rate.max_error = parse_error_bound(o.max_error, diag);
  jo.rate.keep_power = parse_fraction(o.keep_power, "--keep-power");
  jo.rate.factor = o.factor;
  jo.rate.max_interval = o.max_interval;
  jo.rate.min_interval = o.min_interval;
  if (jo.rate.max_error <= 0 && jo.rate.keep_power <= 0 && jo.rate.factor <= 0 &&
      jo.target_points == 0)
    jo.rate.keep_power = 0.98;
  const resample::JobResampleStats st = resample::resample_job(o.input, o.output, jo);
  const double n_in = double(std::max<uint64_t>(1, st.points_in));
  char line[768];
  char mline[160] = "measured error: not measured (--no-measure)";
  if (jo.measure)
    std::snprintf(mline, sizeof mline,
                  "measured (input points to the output surface): RMS %.4g, max %.4g",
                  st.measured_error_rms, st.measured_error_max);
  std::snprintf(
      line, sizeof line,
      "subsample (job, out of core): %llu -> %llu points (%.2f%%), %u patches (%u band-limited)\n"
      "  signal power kept %.2f%%; Parseval estimate: max %.4g, RMS %.4g; %s\n"
      "  bound %.4g (%.4f%% of the diagonal); interval %.4g .. %.4g (mean %.4g)\n"
      "  rates %.2fs, search %.2fs (%u placements), output %.2fs; peak private memory %s "
      "(budget %s)",
      (unsigned long long)st.points_in, (unsigned long long)st.points_out,
      100.0 * st.points_out / n_in, st.patches, st.filtered_patches, 100 * st.signal_power_kept,
      st.estimated_error_max, st.estimated_error_rms, mline, st.max_error,
      diag > 0 ? 100 * st.max_error / diag : 0.0, st.interval_min, st.interval_max,
      st.interval_mean, st.seconds_rates, st.times.search, st.count_passes, st.seconds_output, format_bytes(st.peak_private).c_str(),
      format_bytes(jo.memory).c_str());
  note(line);
  if (o.report.empty()) return;
  nlohmann::ordered_json r;
  r["command"] = "subsample";
  r["version"] = SPECSTREAM_VERSION;
  r["job"] = o.input;
  r["input"] = o.input;
  r["output"] = o.output;
  r["method"] = "spectral";
  r["out_of_core"] = true;
  r["points_in"] = st.points_in;
  r["points_out"] = st.points_out;
  r["ratio"] = double(st.points_out) / n_in;
  r["patches"] = st.patches;
  r["band_limited_patches"] = st.filtered_patches;
  r["diagonal"] = diag;
  r["max_error"] = st.max_error;
  r["max_error_relative_to_diagonal"] = diag > 0 ? st.max_error / diag : 0;
  r["keep_power"] = st.keep_power;
  r["factor"] = st.factor;
  r["target_points"] = jo.target_points;
  r["count_passes"] = st.count_passes;
  r["signal_power_kept"] = st.signal_power_kept;
  r["estimated_error"] = {{"what", "Parseval RMS of the band limiting over each patch grid"},
                          {"max", st.estimated_error_max},
                          {"rms", st.estimated_error_rms}};
  if (jo.measure)
    r["measured_error"] = {
        {"what", "distance of every input point to the output surface (the blended "
                 "band-limited surface the samples lie on), along its normal"},
        {"rms", st.measured_error_rms},
        {"max", st.measured_error_max},
        {"rms_relative_to_diagonal", diag > 0 ? st.measured_error_rms / diag : 0}};
  r["interval"] = {{"min", st.interval_min}, {"mean", st.interval_mean},
                   {"max", st.interval_max}};
  r["refitted_normals"] = st.refitted_normals;
  r["surfaces_computed"] = st.surfaces_computed;
  r["seconds"] = {{"rates", st.seconds_rates},
                  {"search", st.times.search},
                  {"output", st.seconds_output},
                  {"placement", st.times.placement},
                  {"evaluation", st.times.evaluation},
                  {"measurement", st.times.measurement},
                  {"resample", st.seconds},
                  {"total", std::chrono::duration<double>(Clock::now() - t_start).count()}};
  r["peak_private_memory_bytes"] = st.peak_private;
  r["peak_memory_bytes"] = read_memory_use().peak_rss;
  r["memory_budget_bytes"] = jo.memory;
  r["parameters"] = {{"max_interval_spacings", o.max_interval},
                     {"min_interval_spacings", o.min_interval},
                     {"threads", global_options().threads}};
  write_report(o.report, r);
}

void run_subsample(const SubsampleOptions& o) {
  ThreadLimit threads;
  using Clock = std::chrono::steady_clock;
  const auto t_start = Clock::now();
  if (o.method != "spectral" && o.method != "voxel" && o.method != "random")
    throw UsageError("--method must be spectral, voxel or random");
  if (o.factor > 0 && (!o.max_error.empty() || !o.keep_power.empty() || !o.target_points.empty()))
    throw UsageError("--factor sets a uniform rate: do not combine it with --max-error, "
                     "--keep-power or --target-points");
  if (!o.target_points.empty() && (!o.max_error.empty() || !o.keep_power.empty()))
    throw UsageError("--target-points searches the error bound itself: do not combine it with "
                     "--max-error or --keep-power");
  if (o.method != "spectral" && o.target_points.empty() && !(o.factor > 0 && o.factor <= 1))
    throw UsageError("--method " + o.method + " needs --target-points, or --factor <= 1");
  if (looks_like_job(o.input)) return run_job_subsample(o);

  auto t0 = Clock::now();
  LoadedCloud cloud = load_points(o.input, o.strict);
  const double t_read = std::chrono::duration<double>(Clock::now() - t0).count();
  if (cloud.points.empty()) throw Error(o.input + ": no valid points to process");
  const uint64_t n_in = cloud.points.size();
  const uint64_t target = parse_target(o.target_points, n_in);

  nlohmann::ordered_json r;
  r["command"] = "subsample";
  r["version"] = SPECSTREAM_VERSION;
  r["input"] = o.input;
  r["output"] = o.output;
  r["method"] = o.method;
  std::vector<Point> out;
  char line[768];

  if (o.method != "spectral") {
    // Baselines: no spectral model, no normals needed.
    const uint64_t want = target > 0 ? target : uint64_t(std::llround(o.factor * double(n_in)));
    double side = 0;
    t0 = Clock::now();
    out = o.method == "voxel" ? resample::voxel_subsample_to_count(cloud.points, want, 0.005, &side)
                              : resample::random_subsample(cloud.points, want, o.seed);
    const double t_run = std::chrono::duration<double>(Clock::now() - t0).count();
    std::snprintf(line, sizeof line, "subsample (%s): %llu -> %zu points (%.2f%%) in %.2fs",
                  o.method.c_str(), (unsigned long long)n_in, out.size(),
                  100.0 * out.size() / n_in, t_run);
    note(line);
    r["points_in"] = n_in + cloud.dropped;
    r["points_dropped"] = cloud.dropped;
    r["points_out"] = out.size();
    r["target_points"] = want;
    if (o.method == "voxel") r["voxel_side"] = side;
    if (o.method == "random") r["seed"] = o.seed;
    r["seconds"] = {{"read", t_read}, {"subsample", t_run}};
  } else {
    if (!(cloud.attributes & kAttrNormal))
      throw Error(o.input + ": the points have no normals; spectral subsampling needs a normal "
                  "per point (nx ny nz)");
    pipeline::SpectralParams params;
    params.layout.leaf_min = o.leaf_min;
    params.layout.leaf_max = o.leaf_max;
    params.layout.max_patch_points = o.max_patch_points;
    params.layout.max_patch_extent = o.max_patch_extent;
    params.layout.max_aperture = o.max_aperture_deg * M_PI / 180.0;
    params.overlap = o.overlap;
    params.kappa = o.kappa;

    t0 = Clock::now();
    auto model = pipeline::SpectralModel::build(cloud.points, params);
    resample::ModelResampler resampler(model, cloud.points);
    const double t_pre = std::chrono::duration<double>(Clock::now() - t0).count();
    const double diag = resampler.diagonal();

    resample::ResampleOptions ro;
    ro.rate.max_error = parse_error_bound(o.max_error, diag);
    ro.rate.keep_power = parse_fraction(o.keep_power, "--keep-power");
    ro.rate.factor = o.factor;
    ro.rate.max_interval = o.max_interval;
    ro.rate.min_interval = o.min_interval;
    ro.target_points = target;
    ro.measure = !o.no_measure;
    // The paper's David setting when nothing is asked: keep 98% of the signal power.
    if (ro.rate.max_error <= 0 && ro.rate.keep_power <= 0 && ro.rate.factor <= 0 && target == 0)
      ro.rate.keep_power = 0.98;
    resample::ResampleStats st;
    t0 = Clock::now();
    out = resampler.run(ro, st);
    const double t_run = std::chrono::duration<double>(Clock::now() - t0).count();

    const auto& ms = model.stats();
    char mline[160] = "measured error: not measured (--no-measure)";
    if (ro.measure)
      std::snprintf(mline, sizeof mline,
                    "measured (input points to the output surface): RMS %.4g, max %.4g",
                    st.measured_error_rms, st.measured_error_max);
    const std::string measured = mline;
    std::snprintf(
        line, sizeof line,
        "subsample: %llu -> %zu points (%.2f%%), %u patches (%u band-limited)\n"
        "  bound %.4g (%.4f%% of the diagonal)%s; signal power kept %.2f%%\n"
        "  Parseval estimate: max %.4g, RMS %.4g; %s\n"
        "  interval %.4g .. %.4g (mean %.4g); preprocess %.2fs, resample %.2fs "
        "(search %.2fs, %u placements)",
        (unsigned long long)n_in, out.size(), 100.0 * out.size() / n_in, ms.patches,
        st.filtered_patches, st.max_error, 100 * st.max_error / diag,
        ro.rate.keep_power > 0 ? (", keep power " + std::to_string(ro.rate.keep_power)).c_str()
        : ro.rate.factor > 0   ? (", factor " + std::to_string(ro.rate.factor)).c_str()
                               : "",
        100 * st.signal_power_kept, st.estimated_error_max, st.estimated_error_rms,
        measured.c_str(), st.interval_min, st.interval_max,
        st.interval_mean, t_pre, t_run, st.times.search, st.count_passes);
    note(line);

    r["points_in"] = n_in + cloud.dropped;
    r["points_dropped"] = cloud.dropped;
    r["points_out"] = out.size();
    r["ratio"] = double(out.size()) / n_in;
    r["patches"] = ms.patches;
    r["band_limited_patches"] = st.filtered_patches;
    r["diagonal"] = diag;
    r["max_error"] = st.max_error;
    r["max_error_relative_to_diagonal"] = st.max_error / diag;
    r["keep_power"] = st.keep_power;
    r["factor"] = st.factor;
    r["target_points"] = target;
    r["signal_power_kept"] = st.signal_power_kept;
    r["estimated_error"] = {{"what", "Parseval RMS of the band limiting over each patch grid"},
                            {"max", st.estimated_error_max},
                            {"rms", st.estimated_error_rms}};
    if (ro.measure)
      r["measured_error"] = {
          {"what", "distance of every input point to the output surface (the blended "
                   "band-limited surface the samples lie on), along its normal"},
          {"rms", st.measured_error_rms},
          {"max", st.measured_error_max},
          {"rms_relative_to_diagonal", st.measured_error_rms / diag}};
    r["interval"] = {{"min", st.interval_min}, {"mean", st.interval_mean},
                     {"max", st.interval_max}};
    r["count_passes"] = st.count_passes;
    r["refitted_normals"] = st.refitted_normals;
    r["sda_rms"] = ms.sda_rms;
    nlohmann::ordered_json s;
    s["read"] = t_read;
    s["preprocess"] = t_pre;
    s["search"] = st.times.search;
    s["band_limit"] = st.times.filter;
    s["placement"] = st.times.placement;
    s["evaluation"] = st.times.evaluation;
    s["measurement"] = st.times.measurement;
    s["resample"] = t_run;
    r["seconds"] = s;
    nlohmann::ordered_json p;
    p["leaf_min"] = o.leaf_min;
    p["leaf_max"] = o.leaf_max;
    p["max_patch_points"] = o.max_patch_points;
    p["max_patch_extent"] = o.max_patch_extent;
    p["max_aperture_degrees"] = o.max_aperture_deg;
    p["overlap"] = o.overlap;
    p["kappa"] = o.kappa;
    p["max_interval_spacings"] = o.max_interval;
    p["min_interval_spacings"] = o.min_interval;
    p["threads"] = global_options().threads;
    r["parameters"] = p;
  }

  t0 = Clock::now();
  write_points(o.output, out, cloud.attributes, o.ascii);
  const double t_write = std::chrono::duration<double>(Clock::now() - t0).count();
  if (!o.report.empty()) {
    r["seconds"]["write"] = t_write;
    r["seconds"]["total"] = std::chrono::duration<double>(Clock::now() - t_start).count();
    r["peak_memory_bytes"] = read_memory_use().peak_rss;
    write_report(o.report, r);
  }
}

CommandRegistration reg("subsample", 60, [](CLI::App& app) {
  auto o = std::make_shared<SubsampleOptions>();
  auto* sub = app.add_subcommand(
      "subsample", "Error-controlled Fourier subsampling (or upsampling) of a point set");
  sub->add_option("input", o->input,
                  "Input point file (.ply .xyz .pts .off), store, or laid-out job directory")
      ->required();
  sub->add_option("output", o->output, "Output point file (.ply or .xyz)")->required();
  sub->add_option("--max-error", o->max_error,
                  "Bound on each patch's Parseval RMS error of the band limiting: model units, "
                  "or relative to the bounding-box diagonal ('0.05%' or '0.0005d')");
  sub->add_option("--keep-power", o->keep_power,
                  "Keep at least this fraction of each patch's signal power ('98%' or 0.98; "
                  "the default when no other mode is given)");
  sub->add_option("--target-points", o->target_points,
                  "Find the error bound that gives this many points (+-1%): a count ('300k') "
                  "or a share of the input ('10%')");
  sub->add_option("--factor", o->factor,
                  "Uniform resampling: output density = F x input density (F > 1 upsamples)")
      ->check(CLI::Range(1e-4, 64.0));
  sub->add_option("--max-interval", o->max_interval,
                  "Largest sampling interval, in local point spacings")
      ->capture_default_str()
      ->check(CLI::Range(1.0, 1000.0));
  sub->add_option("--min-interval", o->min_interval,
                  "Smallest sampling interval of error-driven subsampling, in local spacings")
      ->capture_default_str()
      ->check(CLI::Range(0.05, 100.0));
  sub->add_option("--method", o->method,
                  "spectral, or a baseline for comparisons: voxel (centroid per voxel) or "
                  "random (with --target-points or --factor <= 1)")
      ->capture_default_str();
  sub->add_option("--seed", o->seed, "Seed of --method random")->capture_default_str();
  sub->add_option("--report", o->report, "Write a JSON run report here");
  sub->add_option("--memory", o->memory,
                  "Job directory only: memory budget for caches and patches in flight, e.g. "
                  "512MiB (default 1GiB)");
  sub->add_flag("--no-measure", o->no_measure,
                "Skip measuring the input points against the output surface");
  sub->add_flag("--ascii", o->ascii, "Write ASCII PLY");
  sub->add_flag("--strict", o->strict, "Reject points with invalid coordinates or normals");
  sub->add_option("--leaf-min", o->leaf_min, "Target minimum points per leaf patch")
      ->capture_default_str();
  sub->add_option("--leaf-max", o->leaf_max, "Maximum points per leaf patch")
      ->capture_default_str();
  sub->add_option("--max-patch-points", o->max_patch_points, "Maximum points per patch")
      ->capture_default_str();
  sub->add_option("--max-patch-extent", o->max_patch_extent,
                  "Maximum patch box diagonal in model units (0 = none)")
      ->capture_default_str();
  sub->add_option("--max-aperture", o->max_aperture_deg, "Normal cone aperture bound, degrees")
      ->capture_default_str()
      ->check(CLI::Range(1.0, 179.0));
  sub->add_option("--overlap", o->overlap, "Patch overlap as a fraction of its size")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  sub->add_option("--kappa", o->kappa, "SDA grid oversampling factor")
      ->capture_default_str()
      ->check(CLI::Range(0.1, 8.0));
  sub->footer(
      "Examples:\n"
      "  specstream subsample scan.ply small.ply --max-error 0.05%\n"
      "  specstream subsample scan.ply small.ply --keep-power 98% --report r.json\n"
      "  specstream subsample scan.ply small.ply --target-points 10%\n"
      "  specstream subsample scan.ply dense.ply --factor 4\n"
      "  specstream subsample scan.ply vox.ply --method voxel --target-points 300k\n"
      "  specstream subsample scan.job small.ply --keep-power 98% --memory 512MiB\n"
      "A job directory (from `specstream layout` or `run --job`) is resampled out of core on\n"
      "its persisted layout; the layout options are then ignored.");
  sub->callback([o] { run_subsample(*o); });
});

}  // namespace
}  // namespace specstream::cli
