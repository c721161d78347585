// Helpers shared by the subcommands: loading a point file or store into memory, writing
// points, applying --threads, and the run report.
#pragma once

#include <tbb/global_control.h>

#include <CLI/CLI.hpp>

#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "specstream/geom/point.hpp"
#include "specstream/pipeline/engine.hpp"

namespace specstream::cli {

struct LoadedCloud {
  std::vector<Point> points;
  uint32_t attributes = 0;
  uint64_t dropped = 0;  // invalid points the reader skipped
  std::vector<std::string> comments;
  std::string source;  // "file (ply-binary-le)" or "store"
};

// Reads a point file (any supported format) or a point store directory.
LoadedCloud load_points(const std::string& path, bool strict);

// Writes points to a .ply (binary, or ascii) or .xyz file, atomically.
void write_points(const std::string& path, const std::vector<Point>& points, uint32_t attributes,
                  bool ascii, const std::vector<std::string>& comments = {});

// Limits TBB to --threads for the lifetime of the object (no limit when threads == 0).
class ThreadLimit {
 public:
  ThreadLimit();

 private:
  std::unique_ptr<tbb::global_control> control_;
};

// Writes a JSON report atomically (pretty-printed, keys in a fixed order).
void write_report(const std::string& path, const nlohmann::ordered_json& report);

// Prints a line to stderr unless --quiet.
void note(const std::string& line);

}  // namespace specstream::cli

// ---- options shared by layout, filter and run ---------------------------------------------
namespace specstream::cli {

// Layout and SDA parameters (--leaf-min ... --kappa), bound to `params.spectral`, and
// --block-points; `memory_text` receives --memory (parsed by engine_memory()).
void add_layout_options(CLI::App* sub, pipeline::EngineParams& params, std::string& memory_text);
// The --filter options as one chain (repeated options and ';' both chain); `gaussian` when
// none is given.
// The --filter options as one chain (default gaussian). A non-empty `roi` (--roi REGION) is
// the region of every filter that has none of its own (FILTER@REGION).
std::vector<spectral::FilterSpec> parse_filters(const std::vector<std::string>& texts,
                                               const std::string& roi = "");
// Parses the --memory text ("1GiB" default) into params.memory (UsageError on bad text).
void apply_memory_option(const std::string& memory_text, pipeline::EngineParams& params);

}  // namespace specstream::cli
