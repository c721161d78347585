// `specstream normals IN OUT`: estimates and orients a normal per point of a raw scan (LAS,
// PTX, XYZ, ... or a store; normals already present are replaced) and writes the cloud with its
// normals to a point file or a store. Out of core by default, in bounded memory
// (normals/out_of_core.hpp; the output is then in BSP block order); --in-core keeps the input
// order and holds everything in memory (normals/normals.hpp). PTX scanner positions orient each
// scan's normals towards its scanner; --viewpoint gives one viewpoint; without either the
// orientation is propagated over the kNN graph.
#include <unistd.h>

#include <array>
#include <chrono>
#include <cstdio>
#include <filesystem>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/core/units.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/io/scans.hpp"
#include "specstream/normals/normals.hpp"
#include "specstream/normals/out_of_core.hpp"
#include "specstream/store/store.hpp"
#include "support.hpp"

namespace specstream::cli {
namespace {

namespace fs = std::filesystem;

struct NormalsOptions {
  std::string input, output, viewpoint, report, memory = "1GiB";
  uint32_t k = normals::NormalParams{}.k, orient_k = 8, block_points = 65536;
  double radius = 0;
  bool ascii = false, strict = false, no_scans = false, in_core = false, keep = false,
       force = false;
};

bool is_store_path(const std::string& path) {
  return store::is_store(path) ||
         (path.size() > 6 && path.compare(path.size() - 6, 6, ".store") == 0);
}

void run_in_core(const NormalsOptions& o) {
  using Clock = std::chrono::steady_clock;
  const auto t_start = Clock::now();
  if (is_store_path(o.output)) throw UsageError("--in-core writes a point file, not a store");
  normals::NormalParams params;
  params.k = o.k;
  params.orient_k = o.orient_k;
  params.radius = o.radius;
  if (!o.viewpoint.empty()) params.viewpoint = normals::parse_viewpoint(o.viewpoint);

  // Read here rather than with load_points so a PTX file's scanner positions come along.
  std::vector<Point> pts;
  uint32_t attributes = 0;
  std::vector<std::string> comments;
  uint64_t dropped = 0;
  if (store::is_store(o.input)) {
    LoadedCloud c = load_points(o.input, o.strict);
    pts = std::move(c.points);
    attributes = c.attributes;
  } else {
    io::ReadOptions ro;
    ro.drop_invalid = !o.strict;
    auto reader = io::open_point_reader(o.input, ro);
    std::vector<Point> batch(65536);
    while (size_t n = reader->read(batch.data(), batch.size()))
      pts.insert(pts.end(), batch.begin(), batch.begin() + n);
    attributes = reader->info().attributes;
    comments = reader->info().comments;
    dropped = reader->dropped_points();
    if (const io::ScanSource* scans = io::scan_source(*reader); scans && !o.no_scans) {
      for (const io::ScanOrigin& s : scans->scans()) {
        if (s.points == 0) continue;
        normals::ViewRange v;
        v.begin = s.first_point;
        v.end = s.first_point + s.points;
        std::copy(s.position, s.position + 3, v.position);
        params.views.push_back(v);
      }
      note(o.input + ": " + std::to_string(scans->scans().size()) +
           " scans; normals oriented towards their scanner positions");
    }
  }
  if (dropped > 0)
    note("warning: " + o.input + ": " + std::to_string(dropped) +
         " points with non-finite coordinates were skipped");
  if (pts.empty()) throw Error(o.input + ": no valid points");
  const double t_read = std::chrono::duration<double>(Clock::now() - t_start).count();

  // --keep-orientation: estimate unoriented, then turn each normal towards the input's own
  // (the same rule as the out-of-core path's orient_like_input).
  std::vector<std::array<float, 3>> hint;
  if (o.keep) {
    if (!(attributes & kAttrNormal))
      throw UsageError(o.input + ": --keep-orientation needs input normals");
    hint.resize(pts.size());
    for (size_t i = 0; i < pts.size(); ++i) hint[i] = {pts[i].n[0], pts[i].n[1], pts[i].n[2]};
    params.orient = false;
    params.views.clear();
    params.viewpoint.reset();
  }
  normals::NormalStats stats;
  normals::estimate_normals(pts, params, stats);
  if (o.keep) {
    for (size_t i = 0; i < pts.size(); ++i) {
      const float d = pts[i].n[0] * hint[i][0] + pts[i].n[1] * hint[i][1] + pts[i].n[2] * hint[i][2];
      if (d < 0)
        for (float& c : pts[i].n) c = -c;
    }
  }

  auto t0 = Clock::now();
  write_points(o.output, pts, attributes | kAttrNormal, o.ascii, comments);
  const double t_write = std::chrono::duration<double>(Clock::now() - t0).count();
  const double total = std::chrono::duration<double>(Clock::now() - t_start).count();
  const double estimate = stats.knn_seconds + stats.pca_seconds + stats.orient_seconds;
  const MemoryUse mem = read_memory_use();

  char line[512];
  std::snprintf(line, sizeof line,
                "normals: %llu points, k=%u: %llu oriented towards a viewpoint, %llu by "
                "propagation (%llu components), %llu unconfident, %llu degenerate; %.2f s "
                "(%.2f M points/s), peak memory %s",
                static_cast<unsigned long long>(stats.points), o.k,
                static_cast<unsigned long long>(stats.by_viewpoint),
                static_cast<unsigned long long>(stats.by_propagation),
                static_cast<unsigned long long>(stats.components),
                static_cast<unsigned long long>(stats.unconfident),
                static_cast<unsigned long long>(stats.degenerate), estimate,
                estimate > 0 ? stats.points / estimate / 1e6 : 0.0,
                format_bytes(mem.peak_rss).c_str());
  note(line);
  if (!o.report.empty()) {
    nlohmann::ordered_json r;
    r["command"] = "normals";
    r["input"] = o.input;
    r["output"] = o.output;
    r["points"] = stats.points;
    r["k"] = o.k;
    r["radius"] = o.radius;
    r["scans"] = params.views.size();
    r["oriented_by_viewpoint"] = stats.by_viewpoint;
    r["oriented_by_propagation"] = stats.by_propagation;
    r["components"] = stats.components;
    r["minor_component_points"] = stats.minor_component_points;
    r["unconfident"] = stats.unconfident;
    r["degenerate"] = stats.degenerate;
    r["seconds"] = {{"read", t_read},          {"index", stats.knn_seconds},
                    {"knn_pca", stats.pca_seconds}, {"orient", stats.orient_seconds},
                    {"write", t_write},        {"total", total}};
    r["peak_rss_bytes"] = mem.peak_rss;
    write_report(o.report, r);
  }
}

// Out of core: a file is first streamed into a temporary store (PTX: with view directions to
// the scanners as normals); the result store is the output, or is streamed into the file.
void run_out_of_core(const NormalsOptions& o) {
  using Clock = std::chrono::steady_clock;
  const auto t_start = Clock::now();
  normals::OutOfCoreParams p;
  p.normals.k = o.k;
  p.normals.orient_k = o.orient_k;
  p.normals.radius = o.radius;
  if (!o.viewpoint.empty()) p.normals.viewpoint = normals::parse_viewpoint(o.viewpoint);
  p.block_points = o.block_points;
  p.memory = parse_byte_size(o.memory);
  p.replace_existing = o.force;
  p.orient_like_input = o.keep;
  const bool to_store = is_store_path(o.output);
  const fs::path out_abs = fs::absolute(o.output);
  const std::string work = (out_abs.parent_path() / ("." + out_abs.filename().string() +
                                                     ".normals-tmp." + std::to_string(::getpid())))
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

  std::string input_store = o.input;
  uint64_t dropped = 0, scans = 0;
  std::vector<std::string> comments;
  if (!store::is_store(o.input)) {
    io::ReadOptions ro;
    ro.drop_invalid = !o.strict;
    auto reader = io::open_point_reader(o.input, ro);
    comments = reader->info().comments;
    input_store = (fs::path(work) / "input.store").string();
    const bool hints = !o.no_scans && o.viewpoint.empty() && !o.keep;
    const normals::HintImport hi =
        normals::import_with_scan_hints(*reader, input_store, store::WriterOptions{}, hints);
    dropped = hi.dropped;
    scans = hi.scans;
    if (scans > 0) {
      p.orient_like_input = true;
      note(o.input + ": " + std::to_string(scans) +
           " scans; normals oriented towards their scanner positions");
    }
    if (hi.points == 0) throw Error(o.input + ": no valid points");
  }
  if (dropped > 0)
    note("warning: " + o.input + ": " + std::to_string(dropped) +
         " points with non-finite coordinates were skipped");
  p.temp_dir = work;
  const std::string result = to_store ? o.output : (fs::path(work) / "result.store").string();
  const normals::OutOfCoreStats st = normals::estimate_normals_store(input_store, result, p);
  double t_write = 0;
  if (!to_store) {
    const auto t0 = Clock::now();
    store::StoreReader r(result);
    io::WriteOptions wo;
    wo.ascii = o.ascii;
    wo.attributes = r.attributes();
    wo.comments = comments;
    auto writer = io::create_point_writer(o.output, wo, r.count());
    r.for_each_chunk([&](const store::ChunkView& v) { writer->write(v.points, v.size); });
    writer->commit();
    t_write = std::chrono::duration<double>(Clock::now() - t0).count();
  }
  const double total = std::chrono::duration<double>(Clock::now() - t_start).count();
  note(normals::describe(st, o.k));
  if (!o.report.empty()) {
    const normals::NormalStats& n = st.normals;
    nlohmann::ordered_json r;
    r["command"] = "normals";
    r["input"] = o.input;
    r["output"] = o.output;
    r["out_of_core"] = true;
    r["points"] = n.points;
    r["k"] = o.k;
    r["radius"] = o.radius;
    r["memory_bytes"] = p.memory;
    r["block_points"] = o.block_points;
    r["scans"] = scans;
    r["oriented_by_viewpoint"] = n.by_viewpoint;
    r["oriented_by_propagation"] = n.by_propagation;
    r["components"] = n.components;
    r["minor_component_points"] = n.minor_component_points;
    r["unconfident"] = n.unconfident;
    r["degenerate"] = n.degenerate;
    r["blocks"] = st.blocks;
    r["pieces"] = st.pieces;
    r["flipped_pieces"] = st.flipped_pieces;
    r["unconfident_pieces"] = st.unconfident_pieces;
    r["cross_block_edges"] = st.cross_edges;
    r["halo_width"] = st.halo_width;
    r["halo_points"] = st.halo_points;
    r["widened_blocks"] = st.widened_blocks;
    r["brute_force_points"] = st.brute_force_points;
    r["seconds"] = {{"bsp", st.seconds_bsp},     {"estimate", st.seconds_estimate},
                    {"orient", st.seconds_orient}, {"write", st.seconds_write + t_write},
                    {"total", total}};
    r["points_per_second"] = total > 0 ? double(n.points) / total : 0.0;
    r["peak_private_bytes"] = st.peak_private;
    r["peak_rss_bytes"] = read_memory_use().peak_rss;
    write_report(o.report, r);
  }
}

void run_normals(const NormalsOptions& o) {
  ThreadLimit threads;
  if (io::format_from_extension(o.output) == "las")
    throw UsageError("cannot write '" + o.output + "': a LAS 1.2 file has no normal fields; "
                     "write a .ply or .xyz file or a store");
  if (!is_store_path(o.output) && io::format_from_extension(o.output).empty())
    throw UsageError("cannot tell the format of '" + o.output +
                     "': give a .ply or .xyz file, or a .store directory");
  if (o.in_core)
    run_in_core(o);
  else
    run_out_of_core(o);
}

CommandRegistration reg("normals", 25, [](CLI::App& app) {
  auto o = std::make_shared<NormalsOptions>();
  auto* sub = app.add_subcommand(
      "normals", "Estimate and orient a normal per point of a raw scan (LAS, PTX, XYZ, ...)");
  sub->add_option("input", o->input, "Input point file or store")->required()->check(CLI::ExistingPath);
  sub->add_option("output", o->output, "Output point file (.ply, .xyz) or store (.store)")
      ->required();
  sub->add_option("--k", o->k, "Neighbours of the plane fit")
      ->capture_default_str()
      ->check(CLI::Range(3, 256));
  sub->add_option("--radius", o->radius,
                  "Only neighbours within this distance, in model units (default 0: kNN only)")
      ->check(CLI::NonNegativeNumber);
  sub->add_option("--orient-k", o->orient_k,
                  "Neighbours per point in the orientation graph (default 8)")
      ->check(CLI::Range(1, 256));
  sub->add_option("--viewpoint", o->viewpoint,
                  "Orient normals towards x,y,z (points of PTX scans use their scanner)");
  sub->add_flag("--ignore-scans", o->no_scans,
                "Do not use PTX scanner positions; orient by --viewpoint or propagation");
  sub->add_flag("--keep-orientation", o->keep,
                "Orient every estimate like the input's own normal (which must be present)");
  sub->add_option("--memory", o->memory, "Memory budget, e.g. 512MiB (default 1GiB)");
  sub->add_option("--block-points", o->block_points,
                  "Points per BSP block out of core (default 65536; normals do not depend on "
                  "it, the propagated orientation may)")
      ->check(CLI::Range(1024u, 1u << 24));
  sub->add_flag("--in-core", o->in_core,
                "All in memory, output in input order (no BSP); for small clouds");
  sub->add_flag("--force", o->force, "Replace an existing output store");
  sub->add_option("--report", o->report, "Write a JSON report here");
  sub->add_flag("--ascii", o->ascii, "Write ascii PLY instead of binary");
  sub->add_flag("--strict", o->strict, "Fail on the first invalid point instead of skipping it");
  sub->footer("Examples:\n  specstream normals site.ptx site.ply\n"
              "  specstream normals scan.las scan.ply --viewpoint 0,0,100 --memory 512MiB\n"
              "  specstream normals raw.store withnormals.store --k 32\n"
              "Out of core (default) the points come out in BSP block order.");
  sub->callback([o] { run_normals(*o); });
});

}  // namespace
}  // namespace specstream::cli
