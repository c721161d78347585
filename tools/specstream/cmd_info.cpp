// `specstream info`: what a store or a point file holds. For a store everything comes from the
// manifest except the spacing estimate (one decoded chunk); a file is streamed once for its
// real count and bounds, in constant memory.
#include <algorithm>
#include <cstdio>
#include <iostream>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/units.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/store/store.hpp"

namespace specstream::cli {
namespace {

using nlohmann::json;

struct InfoOptions {
  std::string path;
  bool json = false;
};

json attribute_list(uint32_t a) {
  json list = json::array({"position"});
  if (a & kAttrNormal) list.push_back("normal");
  if (a & kAttrColor) list.push_back("color");
  if (a & kAttrIntensity) list.push_back("intensity");
  return list;
}

json box_json(const Box3& b) {
  if (b.empty()) return nullptr;
  return json{{"min", {b.lo[0], b.lo[1], b.lo[2]}}, {"max", {b.hi[0], b.hi[1], b.hi[2]}}};
}

std::string join(const json& list) {
  std::string s;
  for (const auto& v : list) s += (s.empty() ? "" : ", ") + v.get<std::string>();
  return s;
}

void print_box(const char* label, const Box3& b) {
  if (b.empty()) {
    std::printf("%-14s (empty)\n", label);
    return;
  }
  std::printf("%-14s [%.10g, %.10g, %.10g] .. [%.10g, %.10g, %.10g]\n", label, b.lo[0], b.lo[1],
              b.lo[2], b.hi[0], b.hi[1], b.hi[2]);
}

void store_info(const InfoOptions& o) {
  store::StoreReader r(o.path);
  const uint64_t nc = r.chunk_count();
  uint64_t cmin = 0, cmax = 0;
  for (uint64_t i = 0; i < nc; ++i) {
    const uint32_t c = r.chunk_info(i).compressed_size;
    cmin = i == 0 ? c : std::min<uint64_t>(cmin, c);
    cmax = std::max<uint64_t>(cmax, c);
  }
  const double cmean = nc ? double(r.compressed_bytes()) / double(nc) : 0.0;
  const double ratio = r.compressed_bytes() ? double(r.raw_bytes()) / r.compressed_bytes() : 0.0;
  const store::SpacingEstimate sp = store::estimate_spacing(r);
  char id[24];
  std::snprintf(id, sizeof id, "%016llx", static_cast<unsigned long long>(r.store_id()));
  if (o.json) {
    json j{{"kind", "store"},
           {"path", o.path},
           {"format_version", store::kFormatVersion},
           {"store_id", id},
           {"points", r.count()},
           {"attributes", attribute_list(r.attributes())},
           {"bounds", box_json(r.bounds())},
           {"origin", {{"rule", "per-chunk: centre of the chunk's bounding box"},
                       {"first_chunk", nc ? json{r.chunk_info(0).origin[0],
                                                 r.chunk_info(0).origin[1],
                                                 r.chunk_info(0).origin[2]}
                                          : json(nullptr)}}},
           {"spacing", {{"mean_nearest_neighbour", sp.mean_nn},
                        {"chunk", sp.chunk},
                        {"queries", sp.queries},
                        {"method", "mean nearest-neighbour distance of evenly spaced points of "
                                   "the middle chunk, among all its points (grid hash)"}}},
           {"chunk_points", r.chunk_points()},
           {"chunks", nc},
           {"byte_shuffle", r.shuffled()},
           {"raw_bytes", r.raw_bytes()},
           {"compressed_bytes", r.compressed_bytes()},
           {"compression_ratio", ratio},
           {"chunk_compressed_bytes", {{"min", cmin}, {"max", cmax}, {"mean", cmean}}}};
    std::cout << j.dump(2) << "\n";
    return;
  }
  std::printf("%-14s %s (specstream store, format version %u, id %s)\n", "store", o.path.c_str(),
              store::kFormatVersion, id);
  std::printf("%-14s %llu\n", "points", static_cast<unsigned long long>(r.count()));
  std::printf("%-14s %s\n", "attributes", join(attribute_list(r.attributes())).c_str());
  print_box("bounds", r.bounds());
  if (nc)
    std::printf("%-14s per chunk, centre of its bounds (chunk 0: %.10g, %.10g, %.10g)\n", "origin",
                r.chunk_info(0).origin[0], r.chunk_info(0).origin[1], r.chunk_info(0).origin[2]);
  std::printf("%-14s %.6g (mean nearest-neighbour distance, %llu points of chunk %llu)\n",
              "spacing", sp.mean_nn, static_cast<unsigned long long>(sp.queries),
              static_cast<unsigned long long>(sp.chunk));
  std::printf("%-14s %llu of %u points%s\n", "chunks", static_cast<unsigned long long>(nc),
              r.chunk_points(), r.shuffled() ? ", byte-shuffled LZ4" : ", LZ4");
  std::printf("%-14s %s raw, %s compressed, ratio %.2f\n", "size",
              format_bytes(r.raw_bytes()).c_str(), format_bytes(r.compressed_bytes()).c_str(),
              ratio);
  std::printf("%-14s min %s, max %s, mean %s\n", "chunk size", format_bytes(cmin).c_str(),
              format_bytes(cmax).c_str(), format_bytes(uint64_t(cmean)).c_str());
}

void file_info(const InfoOptions& o) {
  auto reader = io::open_point_reader(o.path);
  const io::CloudInfo info = reader->info();
  std::vector<Point> batch(1 << 16);
  uint64_t count = 0;
  Box3 box;
  while (size_t n = reader->read(batch.data(), batch.size())) {
    for (size_t i = 0; i < n; ++i) box.add(batch[i].p);
    count += n;
  }
  if (o.json) {
    json j{{"kind", "file"},
           {"path", o.path},
           {"format", info.format},
           {"declared_points", info.count ? json(*info.count) : json(nullptr)},
           {"attributes", attribute_list(info.attributes)},
           {"comments", info.comments},
           {"points", count},
           {"dropped_points", reader->dropped_points()},
           {"bounds", box_json(box)}};
    std::cout << j.dump(2) << "\n";
    return;
  }
  std::printf("%-14s %s (%s)\n", "file", o.path.c_str(), info.format.c_str());
  if (info.count)
    std::printf("%-14s %llu\n", "declared", static_cast<unsigned long long>(*info.count));
  std::printf("%-14s %llu valid", "points", static_cast<unsigned long long>(count));
  if (reader->dropped_points())
    std::printf(", %llu invalid dropped", static_cast<unsigned long long>(reader->dropped_points()));
  std::printf("\n%-14s %s\n", "attributes", join(attribute_list(info.attributes)).c_str());
  print_box("bounds", box);
  for (const std::string& c : info.comments) std::printf("%-14s %s\n", "comment", c.c_str());
}

CommandRegistration reg("info", 30, [](CLI::App& app) {
  auto o = std::make_shared<InfoOptions>();
  auto* sub = app.add_subcommand("info", "Describe a store or a point file");
  sub->add_option("path", o->path, "Store directory or point file")->required();
  sub->add_flag("--json", o->json, "Machine-readable JSON on stdout");
  sub->footer("Example:\n  specstream info scan.store --json");
  sub->callback([o] {
    if (store::is_store(o->path))
      store_info(*o);
    else
      file_info(*o);
  });
});

}  // namespace
}  // namespace specstream::cli
