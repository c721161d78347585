// `specstream import`: streams any supported point file into a chunked store. Memory stays at
// a few chunks whatever the input size; the store appears atomically when the import is done.
// With --estimate-normals the points go to a temporary store first and the store is written by
// the out-of-core normal estimator (normals/out_of_core.hpp): PCA normals, oriented towards the
// scanner of each PTX scan, a --viewpoint, or by propagation; points in BSP block order.
#include <tbb/global_control.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <optional>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/units.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/normals/out_of_core.hpp"
#include "specstream/store/store.hpp"
#include "support.hpp"

namespace specstream::cli {
namespace {

struct ImportOptions {
  std::string input, store;
  std::string chunk_points = std::to_string(store::kDefaultChunkPoints);
  bool strict = false;
  bool force = false;
  // --estimate-normals
  bool normals = false, no_scans = false;
  uint32_t k = normals::NormalParams{}.k, orient_k = 8, block_points = 65536;
  double radius = 0;
  std::string viewpoint, memory = "1GiB";
};

void import_with_normals(const ImportOptions& o, uint32_t chunk) {
  namespace fs = std::filesystem;
  const auto t0 = std::chrono::steady_clock::now();
  normals::OutOfCoreParams p;
  p.normals.k = o.k;
  p.normals.orient_k = o.orient_k;
  p.normals.radius = o.radius;
  if (!o.viewpoint.empty()) p.normals.viewpoint = normals::parse_viewpoint(o.viewpoint);
  p.block_points = o.block_points;
  p.memory = parse_byte_size(o.memory);
  p.replace_existing = o.force;
  p.chunk_points = chunk;
  if (store::is_store(o.store) && !o.force)
    throw Error("'" + o.store + "' exists; use --force to replace it");
  const fs::path abs = fs::absolute(o.store);
  const std::string work = (abs.parent_path() / ("." + abs.filename().string() + ".import-tmp." +
                                                 std::to_string(::getpid())))
                               .string();
  struct Cleanup {
    std::string dir;
    ~Cleanup() {
      std::error_code ec;
      fs::remove_all(dir, ec);
    }
  } cleanup{work};
  fs::remove_all(work);
  fs::create_directories(work);
  io::ReadOptions ro;
  ro.drop_invalid = !o.strict;
  auto reader = io::open_point_reader(o.input, ro);
  const std::string raw = (fs::path(work) / "raw.store").string();
  store::WriterOptions wo;
  wo.chunk_points = chunk;
  const normals::HintImport hi = normals::import_with_scan_hints(
      *reader, raw, wo, !o.no_scans && o.viewpoint.empty());
  if (hi.points == 0) throw Error(o.input + ": no valid points");
  if (hi.scans > 0) {
    p.orient_like_input = true;
    note(o.input + ": " + std::to_string(hi.scans) +
         " scans; normals oriented towards their scanner positions");
  }
  if (hi.dropped > 0)
    note("warning: dropped " + std::to_string(hi.dropped) +
         " invalid points (non-finite position or unusable normal); use --strict to make them "
         "an error");
  p.temp_dir = work;
  const normals::OutOfCoreStats st = normals::estimate_normals_store(raw, o.store, p);
  const double secs =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  note(normals::describe(st, o.k));
  char line[256];
  std::snprintf(line, sizeof line, "imported %llu points (%s) with normals -> %s in %.2f s",
                static_cast<unsigned long long>(hi.points), reader->info().format.c_str(),
                o.store.c_str(), secs);
  note(line);
}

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
  if (o.normals) return import_with_normals(o, static_cast<uint32_t>(chunk));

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
  auto* sub = app.add_subcommand(
      "import", "Stream a point file (PLY, XYZ/PTS, OFF, LAS, PTX) into a store, optionally "
                "estimating normals");
  sub->add_option("input", o->input, "Input point file")->required()->check(CLI::ExistingFile);
  sub->add_option("--store", o->store, "Store directory to create")->required();
  sub->add_option("--chunk-points", o->chunk_points,
                  "Points per chunk (default 65536; suffixes k, M)");
  sub->add_flag("--strict", o->strict,
                "Fail on the first invalid point instead of dropping and counting it");
  sub->add_flag("--force", o->force, "Replace an existing store (never a non-store directory)");
  auto* en = sub->add_flag("--estimate-normals", o->normals,
                           "Estimate a normal per point (PCA of the k nearest), out of core; "
                           "the store's points are then in BSP block order");
  sub->add_option("--k", o->k, "With --estimate-normals: neighbours of the plane fit")
      ->capture_default_str()
      ->check(CLI::Range(3, 256))
      ->needs(en);
  sub->add_option("--radius", o->radius,
                  "With --estimate-normals: only neighbours within this distance (model units)")
      ->check(CLI::NonNegativeNumber)
      ->needs(en);
  sub->add_option("--orient-k", o->orient_k, "Neighbours per point in the orientation graph")
      ->capture_default_str()
      ->check(CLI::Range(1, 256))
      ->needs(en);
  sub->add_option("--viewpoint", o->viewpoint,
                  "Orient the normals towards x,y,z (default: PTX scanner positions, else "
                  "propagation over the neighbour graph)")
      ->needs(en);
  sub->add_flag("--ignore-scans", o->no_scans, "Do not orient towards PTX scanner positions")
      ->needs(en);
  sub->add_option("--memory", o->memory, "Memory budget for --estimate-normals (default 1GiB)")
      ->needs(en);
  sub->add_option("--block-points", o->block_points, "Points per BSP block (default 65536)")
      ->check(CLI::Range(1024u, 1u << 24))
      ->needs(en);
  sub->footer("Examples:\n  specstream import scan.ply --store scan.store\n"
              "  specstream import site.ptx --store site.store --estimate-normals\n"
              "  specstream import tile.las --store tile.store --estimate-normals --k 32 "
              "--viewpoint 0,0,1000 --memory 512MiB");
  sub->callback([o] { run_import(*o); });
});

}  // namespace
}  // namespace specstream::cli
