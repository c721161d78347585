// `specstream import`: streams any supported point file into a chunked store. Memory stays at
// a few chunks whatever the input size; the store appears atomically when the import is done.
#include <tbb/global_control.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <optional>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/units.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/store/store.hpp"

namespace specstream::cli {
namespace {

struct ImportOptions {
  std::string input, store;
  std::string chunk_points = std::to_string(store::kDefaultChunkPoints);
  bool strict = false;
  bool force = false;
};

void run_import(const ImportOptions& o) {
  std::optional<tbb::global_control> threads;
  if (global_options().threads > 0)
    threads.emplace(tbb::global_control::max_allowed_parallelism, global_options().threads);
  const uint64_t chunk = parse_count(o.chunk_points);
  if (chunk == 0 || chunk > store::kMaxChunkPoints)
    throw UsageError("--chunk-points must be 1.." + std::to_string(store::kMaxChunkPoints));
  std::error_code ec;
  if (std::filesystem::equivalent(o.input, o.store, ec))
    throw UsageError("the input and the store are the same path");

  const auto t0 = std::chrono::steady_clock::now();
  io::ReadOptions ro;
  ro.drop_invalid = !o.strict;
  auto reader = io::open_point_reader(o.input, ro);
  store::WriterOptions wo;
  wo.chunk_points = static_cast<uint32_t>(chunk);
  wo.replace_existing = o.force;
  store::StoreWriter writer(o.store, reader->info().attributes, wo);
  std::vector<Point> batch(1 << 16);
  while (size_t n = reader->read(batch.data(), batch.size())) writer.append(batch.data(), n);
  const store::WriteSummary s = writer.commit();
  const double secs =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();

  if (!global_options().quiet) {
    if (reader->dropped_points() > 0)
      std::fprintf(stderr,
                   "specstream: warning: dropped %llu invalid points (non-finite position or "
                   "unusable normal); use --strict to make them an error\n",
                   static_cast<unsigned long long>(reader->dropped_points()));
    std::fprintf(stderr,
                 "imported %llu points (%s) -> %s: %llu chunks, %s compressed (ratio %.2f), "
                 "%.2f s, %.2f M points/s\n",
                 static_cast<unsigned long long>(s.points), reader->info().format.c_str(),
                 o.store.c_str(), static_cast<unsigned long long>(s.chunks),
                 format_bytes(s.compressed_bytes).c_str(),
                 s.compressed_bytes ? double(s.raw_bytes) / double(s.compressed_bytes) : 0.0,
                 secs, secs > 0 ? double(s.points) / secs / 1e6 : 0.0);
  }
}

CommandRegistration reg("import", 20, [](CLI::App& app) {
  auto o = std::make_shared<ImportOptions>();
  auto* sub = app.add_subcommand("import", "Stream a point file (PLY, XYZ/PTS, OFF) into a store");
  sub->add_option("input", o->input, "Input point file")->required()->check(CLI::ExistingFile);
  sub->add_option("--store", o->store, "Store directory to create")->required();
  sub->add_option("--chunk-points", o->chunk_points,
                  "Points per chunk (default 65536; suffixes k, M)");
  sub->add_flag("--strict", o->strict,
                "Fail on the first invalid point instead of dropping and counting it");
  sub->add_flag("--force", o->force, "Replace an existing store (never a non-store directory)");
  sub->footer("Example:\n  specstream import scan.ply --store scan.store");
  sub->callback([o] { run_import(*o); });
});

}  // namespace
}  // namespace specstream::cli
