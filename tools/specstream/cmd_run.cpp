// `specstream run IN OUT --filter SPEC`: import, out-of-core layout and filtering in one go.
#include <filesystem>

#include "command.hpp"
#include "specstream/core/units.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/store/store.hpp"
#include "support.hpp"

namespace specstream::cli {

pipeline::LayoutReport layout_and_report(const std::string& store, const std::string& job,
                                         const pipeline::EngineParams& engine);

namespace {

struct RunOptions {
  std::string input, output, job, memory, report;
  std::vector<std::string> filters;
  bool ascii = false;
  pipeline::EngineParams engine;
};

void run(const RunOptions& o) {
  ThreadLimit threads;
  pipeline::EngineParams engine = o.engine;
  apply_memory_option(o.memory, engine);
  const std::string job = o.job.empty() ? o.output + ".job" : o.job;
  fileio::make_dirs(job);
  std::string store_dir = o.input;
  if (!store::is_store(o.input)) {
    // Import the file into the job directory first (streaming).
    store_dir = (std::filesystem::path(job) / "input.store").string();
    std::filesystem::remove_all(store_dir);
    auto reader = io::open_point_reader(o.input);
    store::StoreWriter writer(store_dir, reader->info().attributes);
    std::vector<Point> batch(65536);
    while (size_t n = reader->read(batch.data(), batch.size())) writer.append(batch.data(), n);
    writer.commit();
    if (reader->dropped_points())
      note("warning: " + o.input + ": " + std::to_string(reader->dropped_points()) +
           " invalid points were skipped");
  }
  layout_and_report(store_dir, job, engine);
  const auto specs = parse_filters(o.filters);
  auto r = pipeline::filter_job(job, o.output, spectral::FilterChain(specs), engine, o.ascii);
  note("filter: " + std::to_string(r.points) + " points, " + std::to_string(r.patches) +
       " patches in " + std::to_string(r.seconds) + " s; peak private memory " +
       format_bytes(r.peak_private));
}

CommandRegistration reg("run", 70, [](CLI::App& app) {
  auto o = std::make_shared<RunOptions>();
  auto* sub = app.add_subcommand(
      "run", "Everything out of core: import, layout and filter a scan of any size");
  sub->add_option("input", o->input, "Input point file or store")->required();
  sub->add_option("output", o->output, "Output point file (.ply or .xyz)")->required();
  sub->add_option("--job", o->job, "Job directory (default: OUTPUT.job)");
  sub->add_option("-f,--filter", o->filters, "Filter, repeatable (default: gaussian)");
  sub->add_flag("--ascii", o->ascii, "Write ASCII PLY");
  add_layout_options(sub, o->engine, o->memory);
  sub->footer(
      "Examples:\n"
      "  specstream run scan.ply smooth.ply --filter gaussian --memory 1GiB\n"
      "  specstream run huge.store out.ply --job huge.job --filter 'wiener:blur=1s'");
  sub->callback([o] { run(*o); });
});

}  // namespace
}  // namespace specstream::cli
