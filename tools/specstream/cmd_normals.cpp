// `specstream normals IN OUT`: estimates and orients a normal per point of a raw scan (LAS,
// PTX, XYZ, ...; normals already present are replaced) and writes the cloud with its normals.
// PTX scanner positions orient each scan's normals towards its scanner; --viewpoint gives one
// viewpoint for everything else; without either the orientation is propagated over the kNN
// graph (normals/normals.hpp).
#include <chrono>
#include <cstdio>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/core/units.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/io/scans.hpp"
#include "specstream/normals/normals.hpp"
#include "specstream/store/store.hpp"
#include "support.hpp"

namespace specstream::cli {
namespace {

struct NormalsOptions {
  std::string input, output, viewpoint, report;
  uint32_t k = 16, orient_k = 8;
  double radius = 0;
  bool ascii = false, strict = false, no_scans = false;
};

std::array<double, 3> parse_viewpoint(const std::string& text) {
  std::array<double, 3> v{};
  size_t at = 0;
  for (int a = 0; a < 3; ++a) {
    const size_t comma = text.find(',', at);
    const std::string part = text.substr(at, comma == std::string::npos ? std::string::npos
                                                                         : comma - at);
    char* end = nullptr;
    v[a] = std::strtod(part.c_str(), &end);
    if (part.empty() || end != part.c_str() + part.size() || !std::isfinite(v[a]) ||
        (a < 2 && comma == std::string::npos) || (a == 2 && comma != std::string::npos))
      throw UsageError("--viewpoint expects three finite numbers 'x,y,z', got '" + text + "'");
    at = comma + 1;
  }
  return v;
}

void run_normals(const NormalsOptions& o) {
  ThreadLimit threads;
  using Clock = std::chrono::steady_clock;
  const auto t_start = Clock::now();
  if (io::format_from_extension(o.output) == "las")
    throw UsageError("cannot write '" + o.output + "': a LAS 1.2 file has no normal fields; "
                     "write a .ply or .xyz file");
  normals::NormalParams params;
  params.k = o.k;
  params.orient_k = o.orient_k;
  params.radius = o.radius;
  if (!o.viewpoint.empty()) params.viewpoint = parse_viewpoint(o.viewpoint);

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

  normals::NormalStats stats;
  normals::estimate_normals(pts, params, stats);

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

CommandRegistration reg("normals", 25, [](CLI::App& app) {
  auto o = std::make_shared<NormalsOptions>();
  auto* sub = app.add_subcommand(
      "normals", "Estimate and orient a normal per point of a raw scan (LAS, PTX, XYZ, ...)");
  sub->add_option("input", o->input, "Input point file or store")->required()->check(CLI::ExistingPath);
  sub->add_option("output", o->output, "Output point file (.ply, .xyz, ...)")->required();
  sub->add_option("--k", o->k, "Neighbours of the plane fit (default 16)")->check(CLI::Range(3, 256));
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
  sub->add_option("--report", o->report, "Write a JSON report here");
  sub->add_flag("--ascii", o->ascii, "Write ascii PLY instead of binary");
  sub->add_flag("--strict", o->strict, "Fail on the first invalid point instead of skipping it");
  sub->footer("Example:\n  specstream normals site.ptx site.ply --k 24\n"
              "  specstream normals scan.las scan.ply --viewpoint 0,0,100");
  sub->callback([o] { run_normals(*o); });
});

}  // namespace
}  // namespace specstream::cli
