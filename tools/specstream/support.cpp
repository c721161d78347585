#include "support.hpp"

#include <cstdio>
#include <iostream>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/core/units.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/store/store.hpp"

namespace specstream::cli {

LoadedCloud load_points(const std::string& path, bool strict) {
  LoadedCloud c;
  if (store::is_store(path)) {
    store::StoreReader reader(path);
    c.points.reserve(reader.count());
    reader.for_each_chunk([&](const store::ChunkView& v) {
      c.points.insert(c.points.end(), v.points, v.points + v.size);
    });
    c.attributes = reader.attributes();
    c.source = "store";
    return c;
  }
  io::ReadOptions options;
  options.drop_invalid = !strict;
  auto reader = io::open_point_reader(path, options);
  const io::CloudInfo& info = reader->info();
  std::vector<Point> batch(65536);
  while (size_t n = reader->read(batch.data(), batch.size()))
    c.points.insert(c.points.end(), batch.begin(), batch.begin() + n);
  c.attributes = info.attributes;
  c.dropped = reader->dropped_points();
  c.comments = info.comments;
  c.source = "file (" + info.format + ")";
  if (c.dropped > 0)
    note("warning: " + path + ": " + std::to_string(c.dropped) +
         " points with non-finite coordinates or unusable normals were skipped");
  return c;
}

void write_points(const std::string& path, const std::vector<Point>& points, uint32_t attributes,
                  bool ascii, const std::vector<std::string>& comments) {
  io::WriteOptions options;
  options.ascii = ascii;
  options.attributes = attributes;
  options.comments = comments;
  auto writer = io::create_point_writer(path, options, points.size());
  constexpr size_t kBatch = 65536;
  for (size_t i = 0; i < points.size(); i += kBatch)
    writer->write(points.data() + i, std::min(kBatch, points.size() - i));
  writer->commit();
}

ThreadLimit::ThreadLimit() {
  if (global_options().threads > 0)
    control_ = std::make_unique<tbb::global_control>(
        tbb::global_control::max_allowed_parallelism, global_options().threads);
}

void write_report(const std::string& path, const nlohmann::ordered_json& report) {
  const std::string text = report.dump(2) + "\n";
  fileio::AtomicFile f(path);
  f.write(text.data(), text.size());
  f.commit();
}

void note(const std::string& line) {
  if (!global_options().quiet) std::cerr << line << "\n";
}

}  // namespace specstream::cli

// ---- options shared by layout, filter and run ---------------------------------------------
namespace specstream::cli {

void add_layout_options(CLI::App* sub, pipeline::EngineParams& p, std::string& memory_text) {
  auto& l = p.spectral.layout;
  sub->add_option("--leaf-min", l.leaf_min, "Target minimum points per leaf patch")
      ->capture_default_str();
  sub->add_option("--leaf-max", l.leaf_max, "Maximum points per leaf patch")->capture_default_str();
  sub->add_option("--max-patch-points", l.max_patch_points, "Maximum points per patch")
      ->capture_default_str();
  sub->add_option("--max-patch-extent", l.max_patch_extent,
                  "Maximum patch box diagonal in model units (0 = none)")
      ->capture_default_str();
  sub->add_option_function<double>(
         "--max-aperture", [&l](double deg) { l.max_aperture = deg * M_PI / 180.0; },
         "Normal cone aperture bound, degrees (default 90)")
      ->check(CLI::Range(1.0, 179.0));
  sub->add_option("--overlap", p.spectral.overlap, "Patch overlap as a fraction of its size")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  sub->add_option("--kappa", p.spectral.kappa, "SDA grid oversampling factor")
      ->capture_default_str()
      ->check(CLI::Range(0.1, 8.0));
  sub->add_option("--block-points", p.block_points,
                  "Points per BSP block of the out-of-core layout (a layout parameter)")
      ->capture_default_str()
      ->check(CLI::Range(1024u, 1u << 26));
  sub->add_option("--memory", memory_text,
                  "Memory budget for caches and patches in flight, e.g. 512MiB (default 1GiB)");
}

std::vector<spectral::FilterSpec> parse_filters(const std::vector<std::string>& texts,
                                               const std::string& roi) {
  std::vector<spectral::FilterSpec> specs;
  for (const auto& f : texts)
    for (auto& s : spectral::parse_filter_chain(f)) specs.push_back(s);
  if (specs.empty()) specs.push_back(spectral::parse_filter("gaussian"));
  if (!roi.empty()) {
    const spectral::Region region = spectral::parse_region(roi);
    for (auto& s : specs) {
      if (s.region) continue;  // FILTER@REGION keeps its own region
      s.region = region;
      s.text += "@" + region.text;
    }
  }
  return specs;
}

void apply_memory_option(const std::string& memory_text, pipeline::EngineParams& params) {
  if (!memory_text.empty()) params.memory = parse_byte_size(memory_text);
  if (params.memory < (16ull << 20))
    throw UsageError("--memory " + memory_text + " is too small: at least 16MiB");
}

}  // namespace specstream::cli
