// `specstream layout STORE --job DIR`: the out-of-core preprocessing, done once per layout.
#include <cstdio>

#include "command.hpp"
#include "specstream/core/units.hpp"
#include "support.hpp"

namespace specstream::cli {

// Shared with `run`: lays out a store into a job directory and reports it.
pipeline::LayoutReport layout_and_report(const std::string& store, const std::string& job,
                                         const pipeline::EngineParams& engine) {
  auto r = pipeline::layout_job(store, job, engine);
  char line[512];
  std::snprintf(line, sizeof line,
                "layout: %llu points, %u blocks, %u patches (%llu neighbour pairs across block "
                "borders), %.2f s: BSP %.2f s, clustering %.2f s, merging %.2f s, SDA and "
                "records %.2f s (%.2f M points/s); peak private memory %s (budget %s); job %s "
                "uses %s on disk",
                static_cast<unsigned long long>(r.points), r.blocks, r.patches,
                static_cast<unsigned long long>(r.cross_block_pairs), r.seconds_total,
                r.seconds_bsp, r.seconds_clustering, r.seconds_merging, r.seconds_records,
                r.points / r.seconds_total / 1e6, format_bytes(r.peak_private).c_str(),
                format_bytes(engine.memory).c_str(), job.c_str(),
                format_bytes(r.disk_bytes).c_str());
  note(line);
  note("  peak private memory by phase: BSP " + format_bytes(r.peak_private_bsp) + ", clustering " +
       format_bytes(r.peak_private_clustering) + ", records " + format_bytes(r.peak_private));
  return r;
}

namespace {

struct LayoutOptions {
  std::string store, job, memory, report;
  pipeline::EngineParams engine;
};

CommandRegistration reg("layout", 40, [](CLI::App& app) {
  auto o = std::make_shared<LayoutOptions>();
  auto* sub = app.add_subcommand(
      "layout", "Preprocess a store out of core: BSP blocks, patch layout, SDA, patch records");
  sub->add_option("store", o->store, "Input point store (from `specstream import`)")->required();
  sub->add_option("--job", o->job, "Job directory to create (layout, records)")->required();
  add_layout_options(sub, o->engine, o->memory);
  sub->add_option("--report", o->report, "Write a JSON run report here");
  sub->footer(
      "Examples:\n"
      "  specstream import scan.ply --store scan.store\n"
      "  specstream layout scan.store --job scan.job --memory 512MiB\n"
      "  specstream filter scan.job smooth.ply --filter gaussian");
  sub->callback([o] {
    ThreadLimit threads;
    pipeline::EngineParams engine = o->engine;
    apply_memory_option(o->memory, engine);
    auto r = layout_and_report(o->store, o->job, engine);
    if (!o->report.empty()) {
      nlohmann::ordered_json j;
      j["command"] = "layout";
      j["version"] = SPECSTREAM_VERSION;
      j["store"] = o->store;
      j["job"] = o->job;
      j["points"] = r.points;
      j["blocks"] = r.blocks;
      j["patches"] = r.patches;
      j["cross_block_neighbour_pairs"] = r.cross_block_pairs;
      j["overlap_points"] = r.overlap_points;
      j["bsp"] = {{"passes", r.bsp_passes},
                  {"refine_passes", r.bsp_refine_passes},
                  {"streamed_nodes", r.bsp_streamed_nodes}};
      j["seconds"] = {{"bsp", r.seconds_bsp},
                      {"bsp_streamed_splits", r.seconds_bsp_split},
                      {"bsp_distribution", r.seconds_bsp_distribute},
                      {"bsp_blocks", r.seconds_bsp_blocks},
                      {"clustering", r.seconds_clustering},
                      {"patch_merging", r.seconds_merging},
                      {"neighbours", r.seconds_neighbours},
                      {"sda_and_records", r.seconds_records},
                      {"total", r.seconds_total}};
      j["points_per_second"] = r.points / r.seconds_total;
      j["peak_private_memory_bytes"] = r.peak_private;
      j["memory_budget_bytes"] = engine.memory;
      j["disk_bytes"] = r.disk_bytes;
      write_report(o->report, j);
    }
  });
});

}  // namespace
}  // namespace specstream::cli
