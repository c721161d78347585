// `specstream run IN OUT --filter SPEC`: import, out-of-core layout and filtering in one go,
// as a resumable job (a job directory with a journal; see pipeline/engine.hpp).
#include <cstdio>
#include <filesystem>

#include "command.hpp"
#include "specstream/core/interrupt.hpp"
#include "specstream/core/progress.hpp"
#include "specstream/core/units.hpp"
#include "support.hpp"

namespace specstream::cli {
namespace {

struct RunOptions {
  std::string input, output, job, memory, report;
  std::vector<std::string> filters;
  std::string roi;
  bool ascii = false, resume = false, force = false;
  pipeline::EngineParams engine;
};

nlohmann::ordered_json report_json(const RunOptions& o, const pipeline::JobSpec& spec,
                                   const pipeline::RunReport& r) {
  nlohmann::ordered_json j;
  j["command"] = "run";
  j["version"] = SPECSTREAM_VERSION;
  j["input"] = o.input;
  j["output"] = o.output;
  j["job"] = spec.job_dir;
  j["filters"] = spec.filters;
  j["resumed"] = r.resumed;
  j["already_complete"] = r.already_complete;
  nlohmann::ordered_json phases = nlohmann::ordered_json::array();
  for (const auto& p : r.phases)
    phases.push_back({{"phase", p.name},
                      {"skipped", p.skipped},
                      {"items", p.items},
                      {"resumed_from", p.resumed_from},
                      {"seconds", p.seconds}});
  j["phases"] = phases;
  j["notes"] = r.notes;
  j["points"] = r.layout.points;
  j["dropped_points"] = r.dropped_points;
  j["blocks"] = r.layout.blocks;
  j["patches"] = r.layout.patches;
  j["cross_block_neighbour_pairs"] = r.layout.cross_block_pairs;
  j["bsp"] = {{"passes", r.layout.bsp_passes},
              {"refine_passes", r.layout.bsp_refine_passes},
              {"streamed_nodes", r.layout.bsp_streamed_nodes}};
  j["seconds"] = {{"bsp", r.layout.seconds_bsp},
                  {"bsp_streamed_splits", r.layout.seconds_bsp_split},
                  {"bsp_distribution", r.layout.seconds_bsp_distribute},
                  {"bsp_blocks", r.layout.seconds_bsp_blocks},
                  {"clustering", r.layout.seconds_clustering},
                  {"patch_merging", r.layout.seconds_merging},
                  {"neighbours", r.layout.seconds_neighbours},
                  {"sda_and_records", r.layout.seconds_records},
                  {"filter", r.filter.seconds},
                  {"total", r.seconds}};
  // The processing rows of the paper's Table 1, in thread seconds over the workers.
  j["filter_stages_cpu_seconds"] = {{"read", r.filter.cpu_read},
                                    {"dft", r.filter.cpu_dft},
                                    {"spectral_and_inverse_dft", r.filter.cpu_filter_inverse},
                                    {"reconstruction", r.filter.cpu_reconstruction},
                                    {"write", r.filter.cpu_write}};
  j["points_per_second"] = r.seconds > 0 ? r.layout.points / r.seconds : 0.0;
  j["patch_points"] = {
      {"min", r.filter.patch_points_min},
      {"median", r.filter.patch_points_median},
      {"max", r.filter.patch_points_max},
      {"mean", r.layout.patches ? double(r.layout.points) / r.layout.patches : 0.0}};
  // Over the patches this run filtered (all of them unless it was resumed in its filter phase).
  j["sda_rms"] = r.filter.sda_rms;
  j["parseval_error_max"] = r.filter.parseval_max;
  j["parseval_error_rms"] = r.filter.parseval_rms;
  j["refitted_normals"] = r.filter.refitted_normals;
  j["peak_private_memory_bytes"] = r.peak_private;
  j["memory_budget_bytes"] = spec.params.memory;
  j["disk_needed_bytes"] = r.disk_needed;
  j["disk_free_bytes"] = r.disk_free;
  j["job_disk_bytes"] = r.layout.disk_bytes;
  return j;
}

void run(const RunOptions& o) {
  ThreadLimit threads;
  set_progress_quiet(global_options().quiet);
  install_interrupt_handlers();
  if (o.resume && o.force) throw UsageError("--resume and --force exclude each other");
  pipeline::JobSpec spec;
  spec.input = o.input;
  spec.output = o.output;
  spec.job_dir = o.job.empty() ? o.output + ".job" : o.job;
  spec.params = o.engine;
  apply_memory_option(o.memory, spec.params);
  const auto specs = parse_filters(o.filters, o.roi);
  spec.filters = o.filters.empty() ? std::vector<std::string>{"gaussian"} : o.filters;
  if (!o.roi.empty()) {  // the job's parameters name the regions each filter got
    spec.filters.clear();
    for (const auto& s : specs) spec.filters.push_back(s.text);
  }
  spec.chain = spectral::FilterChain(specs);
  spec.ascii = o.ascii;
  spec.mode = o.force    ? pipeline::JobSpec::Mode::Force
              : o.resume ? pipeline::JobSpec::Mode::Resume
                         : pipeline::JobSpec::Mode::Continue;
  const pipeline::RunReport r = pipeline::run_job(spec);
  for (const auto& n : r.notes) note("note: " + n);
  if (r.already_complete) {
    note("run: the job in " + spec.job_dir + " is already complete; " + o.output +
         " is its output (add --force to run it again)");
  } else {
    std::string line = r.resumed ? "run (resumed):" : "run:";
    char buf[256];
    for (const auto& p : r.phases) {
      if (p.skipped)
        std::snprintf(buf, sizeof buf, " %s done before;", p.name.c_str());
      else if (p.resumed_from)
        std::snprintf(buf, sizeof buf, " %s %.2f s (from %llu of %llu);", p.name.c_str(), p.seconds,
                      static_cast<unsigned long long>(p.resumed_from),
                      static_cast<unsigned long long>(p.items));
      else
        std::snprintf(buf, sizeof buf, " %s %.2f s;", p.name.c_str(), p.seconds);
      line += buf;
    }
    std::snprintf(buf, sizeof buf, " %llu points, %u patches in %.2f s; peak private memory ",
                  static_cast<unsigned long long>(r.layout.points), r.layout.patches, r.seconds);
    note(line + buf + format_bytes(r.peak_private) + " (budget " +
         format_bytes(spec.params.memory) + ")");
    const auto& f = r.filter;
    if (f.patch_points_max > 0) {
      std::snprintf(buf, sizeof buf,
                    "  filter stages (thread s): read %.2f, DFT %.2f, filter + inverse DFT %.2f, "
                    "reconstruction %.2f, write %.2f",
                    f.cpu_read, f.cpu_dft, f.cpu_filter_inverse, f.cpu_reconstruction, f.cpu_write);
      note(buf);
      std::snprintf(buf, sizeof buf,
                    "  patches: %u..%u points (median %u); SDA rms %.4g; Parseval change max %.4g, "
                    "rms %.4g",
                    f.patch_points_min, f.patch_points_max, f.patch_points_median, f.sda_rms,
                    f.parseval_max, f.parseval_rms);
      note(buf);
    }
    if (r.dropped_points)
      note("warning: " + o.input + ": " + std::to_string(r.dropped_points) +
           " invalid points were skipped");
  }
  if (!o.report.empty()) write_report(o.report, report_json(o, spec, r));
}

CommandRegistration reg("run", 70, [](CLI::App& app) {
  auto o = std::make_shared<RunOptions>();
  auto* sub = app.add_subcommand(
      "run", "Everything out of core as a resumable job: import, layout and filter a scan");
  sub->add_option("input", o->input, "Input point file or store")->required();
  sub->add_option("output", o->output, "Output point file (.ply, .xyz, .las or .store)")
      ->required();
  sub->add_option("--job", o->job, "Job directory (default: OUTPUT.job)");
  sub->add_option("-f,--filter", o->filters,
                  "Filter, repeatable (default: gaussian); FILTER@REGION acts only inside REGION");
  sub->add_option("--roi", o->roi,
                  "Apply the filters only inside this region: sphere:X,Y,Z,R or "
                  "box:X0,Y0,Z0,X1,Y1,Z1 (optional ,edge=W), fading in over its edge band");
  sub->add_flag("--ascii", o->ascii, "Write ASCII PLY");
  sub->add_flag("--resume", o->resume,
                "Continue the job in the job directory (an error if there is none); running "
                "the same command again does the same");
  sub->add_flag("--force", o->force, "Discard what the job directory holds and start over");
  sub->add_option("--report", o->report, "Write a JSON run report here");
  add_layout_options(sub, o->engine, o->memory);
  sub->add_option("--unit-points", o->engine.unit_points,
                  "Points per journaled unit (checkpoint spacing; never changes the output)")
      ->capture_default_str()
      ->check(CLI::Range(uint64_t(1024), uint64_t(1) << 40));
  sub->footer(
      "A killed or interrupted run (Ctrl-C, SIGTERM, a crash, a full disk) keeps its work in\n"
      "the job directory: run the same command again, or add --resume, to continue.\n"
      "Examples:\n"
      "  specstream run scan.ply smooth.ply --filter gaussian --memory 1GiB\n"
      "  specstream run huge.store out.ply --job huge.job --filter 'wiener:blur=1s'\n"
      "  specstream run huge.store out.ply --job huge.job --resume\n"
      "  specstream run scan.ply out.ply --filter gaussian:wavelength=8s --roi sphere:0,0,1,0.5");
  sub->callback([o] { run(*o); });
});

}  // namespace
}  // namespace specstream::cli
