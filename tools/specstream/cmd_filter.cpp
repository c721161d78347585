// `specstream filter IN OUT --filter SPEC`: the spectral pipeline on a model held in memory.
#include <chrono>
#include <cmath>
#include <cstdio>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/core/units.hpp"
#include "specstream/pipeline/spectral_model.hpp"
#include "support.hpp"

namespace specstream::cli {
namespace {

struct FilterOptions {
  std::string input, output, report;
  std::vector<std::string> filters;
  bool ascii = false, strict = false;
  uint32_t leaf_min = 25, leaf_max = 100, max_patch_points = 4000;
  double max_patch_extent = 0, max_aperture_deg = 90, overlap = 0.1, kappa = 1.0;
};

nlohmann::ordered_json times_json(const pipeline::StageTimes& pre, const pipeline::StageTimes& run) {
  nlohmann::ordered_json t;
  t["clustering"] = pre.clustering;
  t["patch_merging"] = pre.merging;
  t["sda"] = pre.sda;
  t["dft"] = pre.dft;
  t["blending_functions"] = pre.blend_functions;
  t["total_preprocess"] = pre.clustering + pre.merging + pre.sda + pre.dft + pre.blend_functions;
  t["spectral_analysis"] = run.spectral;
  t["inverse_dft"] = run.inverse_dft;
  t["reconstruction"] = run.reconstruction;
  return t;
}

void run_filter(const FilterOptions& o) {
  ThreadLimit threads;
  using Clock = std::chrono::steady_clock;
  const auto t_start = Clock::now();
  std::vector<spectral::FilterSpec> specs;
  for (const auto& f : o.filters)
    for (auto& s : spectral::parse_filter_chain(f)) specs.push_back(s);
  if (specs.empty()) specs.push_back(spectral::parse_filter("gaussian"));

  pipeline::SpectralParams params;
  params.layout.leaf_min = o.leaf_min;
  params.layout.leaf_max = o.leaf_max;
  params.layout.max_patch_points = o.max_patch_points;
  params.layout.max_patch_extent = o.max_patch_extent;
  params.layout.max_aperture = o.max_aperture_deg * M_PI / 180.0;
  params.overlap = o.overlap;
  params.kappa = o.kappa;

  auto t0 = Clock::now();
  LoadedCloud cloud = load_points(o.input, o.strict);
  const double t_read = std::chrono::duration<double>(Clock::now() - t0).count();
  if (!(cloud.attributes & kAttrNormal))
    throw Error(o.input + ": the points have no normals; spectral processing needs a normal "
                "per point (nx ny nz)");
  if (cloud.points.empty()) throw Error(o.input + ": no valid points to process");

  auto model = pipeline::SpectralModel::build(cloud.points, params);
  pipeline::FilterRunStats stats;
  auto out = model.filter(cloud.points, spectral::FilterChain(specs), stats);

  t0 = Clock::now();
  write_points(o.output, out, cloud.attributes, o.ascii);
  const double t_write = std::chrono::duration<double>(Clock::now() - t0).count();
  const double total = std::chrono::duration<double>(Clock::now() - t_start).count();

  const auto& ms = model.stats();
  const auto& pt = ms.times;
  const double compute = pt.clustering + pt.merging + pt.sda + pt.dft + pt.blend_functions +
                         stats.times.spectral + stats.times.inverse_dft +
                         stats.times.reconstruction;
  const MemoryUse mem = read_memory_use();
  std::string filter_text;
  for (const auto& s : specs) filter_text += (filter_text.empty() ? "" : ";") + s.text;
  char line[512];
  std::snprintf(line, sizeof line,
                "filter: %zu points, %u patches (%.0f points/patch), filter %s\n"
                "  clustering %.2fs  merging %.2fs  SDA %.2fs  DFT %.2fs  blend fn %.2fs | "
                "spectral %.2fs  inverse DFT %.2fs  reconstruction %.2fs\n"
                "  pipeline %.2fs (%.2f M points/s), read %.2fs, write %.2fs, total %.2fs; "
                "peak memory %s; %llu normals refitted",
                out.size(), ms.patches, double(out.size()) / std::max(1u, ms.patches),
                filter_text.c_str(), pt.clustering, pt.merging, pt.sda, pt.dft,
                pt.blend_functions, stats.times.spectral, stats.times.inverse_dft,
                stats.times.reconstruction, compute, out.size() / compute / 1e6, t_read, t_write,
                total, format_bytes(mem.peak_rss).c_str(),
                static_cast<unsigned long long>(stats.refitted_normals));
  note(line);

  if (!o.report.empty()) {
    nlohmann::ordered_json r;
    r["command"] = "filter";
    r["version"] = SPECSTREAM_VERSION;
    r["input"] = o.input;
    r["output"] = o.output;
    r["filter"] = filter_text;
    r["points_in"] = cloud.points.size() + cloud.dropped;
    r["points_dropped"] = cloud.dropped;
    r["points_out"] = out.size();
    r["patches"] = ms.patches;
    r["mean_points_per_patch"] = double(out.size()) / std::max(1u, ms.patches);
    r["overlap_points"] = ms.overlap_points;
    r["grid_cells"] = ms.grid_cells;
    r["sda_rms"] = ms.sda_rms;
    r["sda_rms_relative_to_diagonal"] = ms.sda_rms / ms.diagonal;
    r["parseval_error_max"] = stats.max_parseval_error;
    r["parseval_error_rms"] = stats.rms_parseval_error;
    r["refitted_normals"] = stats.refitted_normals;
    r["seconds"] = times_json(pt, stats.times);
    r["seconds"]["read"] = t_read;
    r["seconds"]["write"] = t_write;
    r["seconds"]["total"] = total;
    r["points_per_second_pipeline"] = out.size() / compute;
    r["peak_memory_bytes"] = mem.peak_rss;
    nlohmann::ordered_json p;
    p["leaf_min"] = o.leaf_min;
    p["leaf_max"] = o.leaf_max;
    p["max_patch_points"] = o.max_patch_points;
    p["max_patch_extent"] = o.max_patch_extent;
    p["max_aperture_degrees"] = o.max_aperture_deg;
    p["overlap"] = o.overlap;
    p["kappa"] = o.kappa;
    p["threads"] = global_options().threads;
    r["parameters"] = p;
    write_report(o.report, r);
  }
}

CommandRegistration reg("filter", 50, [](CLI::App& app) {
  auto o = std::make_shared<FilterOptions>();
  auto* sub = app.add_subcommand("filter", "Spectral filtering of a point set with normals");
  sub->add_option("input", o->input, "Input point file (.ply .xyz .pts .off) or store")->required();
  sub->add_option("output", o->output, "Output point file (.ply or .xyz)")->required();
  sub->add_option("-f,--filter", o->filters,
                  "Filter, repeatable or ';'-separated (default: gaussian)\n" +
                      spectral::filter_syntax_help());
  sub->add_option("--report", o->report, "Write a JSON run report here");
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
      "  specstream filter noisy.ply smooth.ply --filter gaussian\n"
      "  specstream filter scan.ply out.ply --filter 'gaussian:wavelength=6s' --report r.json\n"
      "  specstream filter blurred.ply restored.ply --filter 'wiener:blur=1.5s'");
  sub->callback([o] { run_filter(*o); });
});

}  // namespace
}  // namespace specstream::cli
