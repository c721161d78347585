// The out-of-core engine: determinism across memory budgets and thread counts, the memory
// bound, and quality against the true surface (block borders leave no seam).
#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <iterator>

#include "specstream/bsp/block_tree.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/pipeline/engine.hpp"
#include "specstream/store/store.hpp"
#include "specstream/synth/generate.hpp"
#include "specstream/synth/measure.hpp"

using namespace specstream;
namespace fs = std::filesystem;

namespace {

#if defined(__SANITIZE_ADDRESS__)
constexpr uint64_t kPoints = 300000;  // sanitizer builds are ~5x slower
#else
constexpr uint64_t kPoints = 2000000;
#endif

fs::path temp_dir(const std::string& name) {
  auto d = fs::temp_directory_path() / ("specstream-engine-" + name + "-" + std::to_string(getpid()));
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

synth::GenerateParams scan_params(uint64_t n) {
  synth::GenerateParams g;
  g.shape = synth::Shape::kBumpyTorus;
  g.points = n;
  g.noise = 0.002;
  g.seed = 21;
  return g;
}

// Generates the scan straight into a store, batch by batch (never all in memory).
std::string make_store(const fs::path& dir, uint64_t n) {
  const std::string path = (dir / "input.store").string();
  store::StoreWriter w(path, kAttrNormal);
  synth::generate(scan_params(n), [&](std::span<const Point> b) { w.append(b.data(), b.size()); });
  w.commit();
  return path;
}

std::string file_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

std::vector<Point> read_all(const std::string& path) {
  auto r = io::open_point_reader(path);
  std::vector<Point> pts, batch(65536);
  while (size_t n = r->read(batch.data(), batch.size())) pts.insert(pts.end(), batch.begin(), batch.begin() + n);
  return pts;
}

}  // namespace

namespace {

// Runs the command line; returns its exit code (output to `log`).
int cli(const std::string& args, const fs::path& log) {
  const std::string cmd = std::string(SPECSTREAM_CLI) + " " + args + " > " + log.string() + " 2>&1";
  return std::system(cmd.c_str());
}

uint64_t report_peak(const fs::path& report) {
  std::ifstream in(report);
  const std::string text((std::istreambuf_iterator<char>(in)), {});
  const std::string key = "\"peak_private_memory_bytes\": ";
  const size_t at = text.find(key);
  return at == std::string::npos ? 0 : std::stoull(text.substr(at + key.size()));
}

}  // namespace

// The command as a user runs it, in its own process so that its peak private memory (sampled
// from /proc/self/status by the engine and written to the report) is its own.
TEST(Engine, ByteIdenticalAcrossMemoryBudgetsAndThreadsWithinTheBudget) {
  auto dir = temp_dir("det");
  const std::string input = make_store(dir, kPoints);
  struct Run {
    const char* memory;
    int threads;
  };
  std::vector<std::string> outputs;
  int k = 0;
  for (Run run : {Run{"48MiB", 2}, Run{"8GiB", 2}, Run{"48MiB", 1}}) {
    const fs::path job = dir / ("job" + std::to_string(k)), out = dir / ("out" + std::to_string(k) + ".ply");
    const fs::path lrep = dir / ("layout" + std::to_string(k) + ".json"), frep = dir / ("filter" + std::to_string(k) + ".json");
    const std::string common = "--threads " + std::to_string(run.threads) + " ";
    ASSERT_EQ(0, cli(common + "layout " + input + " --job " + job.string() + " --memory " + run.memory +
                         " --report " + lrep.string(), dir / "log.txt"));
    ASSERT_EQ(0, cli(common + "filter " + job.string() + " " + out.string() + " --memory " + run.memory +
                         " --report " + frep.string(), dir / "log.txt"));
    const uint64_t lpeak = report_peak(lrep), fpeak = report_peak(frep);
    std::printf("[ figure ] %llu points, --memory %s, %d threads: peak private memory layout "
                "%.1f MiB, filter %.1f MiB\n", static_cast<unsigned long long>(kPoints),
                run.memory, run.threads, lpeak / 1048576.0, fpeak / 1048576.0);
    EXPECT_GT(lpeak, 0u);
#if !defined(__SANITIZE_ADDRESS__)  // the sanitizer's shadow memory is private memory too
    if (std::string(run.memory) == "48MiB") {
      EXPECT_LE(lpeak, 48ull << 20);
      EXPECT_LE(fpeak, 48ull << 20);
    }
#endif
    outputs.push_back(file_bytes(out.string()));
    fs::remove_all(job);
    fs::remove(out);
    ++k;
  }
  ASSERT_FALSE(outputs[0].empty());
  EXPECT_TRUE(outputs[0] == outputs[1]) << "48MiB vs 8GiB differ";
  EXPECT_TRUE(outputs[0] == outputs[2]) << "2 threads vs 1 thread differ";
  fs::remove_all(dir);
}

TEST(Engine, DenoisesLikeTheInCorePathWithoutSeamsAtBlockBorders) {
  auto dir = temp_dir("quality");
  const uint64_t n = 200000;
  const std::string input = make_store(dir, n);
  pipeline::EngineParams p;
  p.block_points = 16384;  // many blocks, so many block borders
  p.memory = 64ull << 20;
  const std::string job = (dir / "job").string(), out = (dir / "out.ply").string();
  auto lr = pipeline::layout_job(input, job, p);
  pipeline::filter_job(job, out, spectral::FilterChain({spectral::parse_filter("gaussian")}), p);
  auto truth = synth::make_true_surface(scan_params(n));
  std::vector<Point> in_pts;
  store::StoreReader(input).for_each_chunk(
      [&](const store::ChunkView& v) { in_pts.insert(in_pts.end(), v.points, v.points + v.size); });
  auto out_pts = read_all(out);
  ASSERT_EQ(out_pts.size(), n);
  const double before = synth::measure_against_surface(*truth, in_pts, false).distance.rms;
  const double after = synth::measure_against_surface(*truth, out_pts, false).distance.rms;
  // Block borders: output point k is point k of points.store, whose blocks are contiguous
  // ranges in block order; a point is at a block border when it lies within two point
  // spacings of a face of its block's box that is a split plane (not the root box's face).
  const bsp::BlockTree tree = bsp::read_block_tree((fs::path(job) / "blocks.bin").string());
  const Box3& root = tree.nodes[0].box;
  const double spacing = std::sqrt(4 * M_PI * M_PI * synth::kTorusMajor * synth::kTorusMinor / n);
  double se_border = 0, se_inner = 0;
  size_t n_border = 0, n_inner = 0;
  for (uint64_t k = 0; k < n; ++k) {
    const Box3& box = tree.block_node(tree.block_of(k)).box;
    bool border = false;
    for (int a = 0; a < 3 && !border; ++a) {
      const double x = out_pts[k].p[a];
      if (box.lo[a] > root.lo[a] && x - box.lo[a] < 2 * spacing) border = true;
      if (box.hi[a] < root.hi[a] && box.hi[a] - x < 2 * spacing) border = true;
    }
    const double d = truth->distance({out_pts[k].p[0], out_pts[k].p[1], out_pts[k].p[2]});
    (border ? se_border : se_inner) += d * d;
    ++(border ? n_border : n_inner);
  }
  const double rms_border = std::sqrt(se_border / std::max<size_t>(1, n_border));
  const double rms_inner = std::sqrt(se_inner / std::max<size_t>(1, n_inner));
  std::printf("[ figure ] block borders: RMS to truth %.3e (%zu points) vs elsewhere %.3e "
              "(%zu points), ratio %.3f\n", rms_border, n_border, rms_inner, n_inner,
              rms_border / rms_inner);
  EXPECT_GT(n_border, n / 50);
  EXPECT_LE(rms_border, 1.5 * rms_inner);
  std::printf("[ figure ] out of core, %u blocks, %u patches: RMS to truth %.3e -> %.3e "
              "(%.2fx)\n", lr.blocks, lr.patches, before, after, before / after);
  EXPECT_GE(before / after, 3.0);
  fs::remove_all(dir);
}
