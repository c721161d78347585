// `specstream filter IN OUT --filter SPEC`: the spectral pipeline, in memory for a point file or
// store, out of core for a laid-out job directory.
#include <algorithm>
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
  std::string input, output, report, memory, roi;
  std::vector<std::string> filters;
  bool ascii = false, strict = false;
  pipeline::EngineParams engine;
};

std::string filter_text(const std::vector<spectral::FilterSpec>& specs) {
  std::string t;
  for (const auto& s : specs) t += (t.empty() ? "" : ";") + s.text;
  return t;
}

// A laid-out job: the out-of-core engine, streaming, in bounded memory.
void run_job_filter(const FilterOptions& o) {
  const auto specs = parse_filters(o.filters, o.roi);
  pipeline::EngineParams engine = o.engine;
  apply_memory_option(o.memory, engine);
  auto r = pipeline::filter_job(o.input, o.output, spectral::FilterChain(specs), engine, o.ascii);
  char line[256];
  std::snprintf(line, sizeof line,
                "filter: %llu points, %u patches, filter %s: %.2f s (%.2f M points/s), peak "
                "private memory %s (budget %s), %llu normals refitted",
                static_cast<unsigned long long>(r.points), r.patches, filter_text(specs).c_str(),
                r.seconds, r.points / r.seconds / 1e6, format_bytes(r.peak_private).c_str(),
                format_bytes(engine.memory).c_str(),
                static_cast<unsigned long long>(r.refitted_normals));
  note(line);
  if (!o.report.empty()) {
    nlohmann::ordered_json j;
    j["command"] = "filter";
    j["version"] = SPECSTREAM_VERSION;
    j["job"] = o.input;
    j["output"] = o.output;
    j["filter"] = filter_text(specs);
    j["points_in"] = r.points;
    j["points_out"] = r.points;
    j["patches"] = r.patches;
    j["surfaces_computed"] = r.surfaces_computed;
    j["refitted_normals"] = r.refitted_normals;
    j["seconds"]["total"] = r.seconds;
    j["filter_stages_cpu_seconds"] = {{"read", r.cpu_read},
                                      {"dft", r.cpu_dft},
                                      {"spectral_and_inverse_dft", r.cpu_filter_inverse},
                                      {"reconstruction", r.cpu_reconstruction},
                                      {"write", r.cpu_write}};
    j["patch_points"] = {{"min", r.patch_points_min},
                         {"median", r.patch_points_median},
                         {"max", r.patch_points_max}};
    j["sda_rms"] = r.sda_rms;
    j["parseval_error_max"] = r.parseval_max;
    j["parseval_error_rms"] = r.parseval_rms;
    j["points_per_second"] = r.points / r.seconds;
    j["peak_private_memory_bytes"] = r.peak_private;
    j["memory_budget_bytes"] = engine.memory;
    j["threads"] = global_options().threads;
    write_report(o.report, j);
  }
}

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
  if (pipeline::is_job(o.input)) return run_job_filter(o);
  using Clock = std::chrono::steady_clock;
  const auto t_start = Clock::now();
  const auto specs = parse_filters(o.filters, o.roi);
  const pipeline::SpectralParams& params = o.engine.spectral;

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
  const std::string text = filter_text(specs);
  char line[512];
  std::snprintf(line, sizeof line,
                "filter: %zu points, %u patches (%.0f points/patch), filter %s\n"
                "  clustering %.2fs  merging %.2fs  SDA %.2fs  DFT %.2fs  blend fn %.2fs | "
                "spectral %.2fs  inverse DFT %.2fs  reconstruction %.2fs\n"
                "  pipeline %.2fs (%.2f M points/s), read %.2fs, write %.2fs, total %.2fs; "
                "peak memory %s; %llu normals refitted",
                out.size(), ms.patches, double(out.size()) / std::max(1u, ms.patches),
                text.c_str(), pt.clustering, pt.merging, pt.sda, pt.dft,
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
    r["filter"] = text;
    r["points_in"] = cloud.points.size() + cloud.dropped;
    r["points_dropped"] = cloud.dropped;
    r["points_out"] = out.size();
    r["patches"] = ms.patches;
    r["mean_points_per_patch"] = double(out.size()) / std::max(1u, ms.patches);
    {
      std::vector<uint32_t> sizes;
      for (const auto& p : model.layout().patches) sizes.push_back(uint32_t(p.points.size()));
      std::sort(sizes.begin(), sizes.end());
      if (!sizes.empty())
        r["patch_points"] = {{"min", sizes.front()},
                             {"median", sizes[sizes.size() / 2]},
                             {"max", sizes.back()},
                             {"mean", double(out.size()) / sizes.size()}};
    }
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
    p["leaf_min"] = params.layout.leaf_min;
    p["leaf_max"] = params.layout.leaf_max;
    p["max_patch_points"] = params.layout.max_patch_points;
    p["max_patch_extent"] = params.layout.max_patch_extent;
    p["max_aperture_degrees"] = params.layout.max_aperture * 180.0 / M_PI;
    p["overlap"] = params.overlap;
    p["kappa"] = params.kappa;
    p["threads"] = global_options().threads;
    r["parameters"] = p;
    write_report(o.report, r);
  }
}

CommandRegistration reg("filter", 50, [](CLI::App& app) {
  auto o = std::make_shared<FilterOptions>();
  auto* sub = app.add_subcommand("filter", "Spectral filtering of a point set with normals");
  sub->add_option("input", o->input, "Input point file (.ply .xyz .pts .off), store, or laid-out job directory")->required();
  sub->add_option("output", o->output, "Output point file (.ply or .xyz)")->required();
  sub->add_option("-f,--filter", o->filters,
                  "Filter, repeatable or ';'-separated (default: gaussian)\n" +
                      spectral::filter_syntax_help());
  sub->add_option("--roi", o->roi,
                  "Apply the filters only inside this region (local editing), fading in over "
                  "its edge band; FILTER@REGION gives one filter its own region\n" +
                      spectral::region_syntax_help());
  sub->add_option("--report", o->report, "Write a JSON run report here");
  sub->add_flag("--ascii", o->ascii, "Write ASCII PLY");
  sub->add_flag("--strict", o->strict, "Reject points with invalid coordinates or normals");
  add_layout_options(sub, o->engine, o->memory);
  sub->footer(
      "A point file or store is processed in memory; a job directory made by `specstream layout`\n"
      "is processed out of core, streaming, within --memory.\n"
      "Examples:\n"
      "  specstream filter noisy.ply smooth.ply --filter gaussian\n"
      "  specstream filter scan.job smooth.ply --filter gaussian --memory 512MiB\n"
      "  specstream filter scan.ply out.ply --filter 'gaussian:wavelength=6s' --report r.json\n"
      "  specstream filter blurred.ply restored.ply --filter 'wiener:blur=1.5s'\n"
      "  specstream filter scan.ply out.ply --filter gaussian:wavelength=8s --roi sphere:0,0,1,0.5\n"
      "  specstream filter scan.ply out.ply --filter 'gaussian:wavelength=8s@sphere:0,0,1,0.5' \\\n"
      "                                     --filter 'enhance:band=0.1/s-0.3/s,gain=2@box:1,1,0,2,2,1'");
  sub->callback([o] { run_filter(*o); });
});

}  // namespace
}  // namespace specstream::cli
