// `specstream export`: streams a store's chunks, in order, into a PLY or XYZ file. The point
// count is known up front, so the PLY header is written first and nothing is spooled.
#include <chrono>
#include <cstdio>
#include <memory>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/store/store.hpp"

namespace specstream::cli {
namespace {

struct ExportOptions {
  std::string store, out;
  bool ascii = false;
};

void run_export(const ExportOptions& o) {
  const auto t0 = std::chrono::steady_clock::now();
  store::StoreReader reader(o.store);
  io::WriteOptions wo;
  wo.ascii = o.ascii;
  wo.attributes = reader.attributes();
  auto writer = io::create_point_writer(o.out, wo, reader.count());
  reader.for_each_chunk([&](const store::ChunkView& v) { writer->write(v.points, v.size); });
  writer->commit();
  const double secs =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if (!global_options().quiet)
    std::fprintf(stderr, "exported %llu points from %s -> %s in %.2f s (%.2f M points/s)\n",
                 static_cast<unsigned long long>(reader.count()), o.store.c_str(), o.out.c_str(),
                 secs, secs > 0 ? double(reader.count()) / secs / 1e6 : 0.0);
}

CommandRegistration reg("export", 80, [](CLI::App& app) {
  auto o = std::make_shared<ExportOptions>();
  auto* sub = app.add_subcommand("export", "Write a store's points to a PLY or XYZ file");
  sub->add_option("store", o->store, "Store directory")->required();
  sub->add_option("out", o->out, "Output file (.ply or .xyz)")->required();
  sub->add_flag("--ascii", o->ascii, "ASCII PLY instead of binary little-endian");
  sub->footer("Example:\n  specstream export scan.store scan.ply");
  sub->callback([o] { run_export(*o); });
});

}  // namespace
}  // namespace specstream::cli
