// End-to-end quality of the out-of-core engine against the in-memory pipeline: `specstream run`
// must land as close to the true surface as `specstream filter` on the same file, whatever the
// block size, i.e. however the BSP blocks cut the surface. The cases are chosen to cut a bumpy
// torus into 1, 2, 4 and 8 blocks: with two blocks each is a half torus, whose merged patches
// along the inner equator are long arcs with large, mostly empty boxes; a cross-block neighbour
// test on whole-patch boxes paired such an arc with patches it never comes near, their SDA then
// took in points from the far side of the hole and a few hundred output points landed up to
// 0.6 model units off the surface.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "specstream/io/point_stream.hpp"
#include "specstream/synth/generate.hpp"

namespace fs = std::filesystem;
using namespace specstream;

namespace {

fs::path temp_dir(const std::string& name) {
  fs::path d = fs::temp_directory_path() /
               ("specstream-engine-quality-seed" + name + "-" + std::to_string(::getpid()));
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

int cli(const std::string& args, const fs::path& log) {
  const std::string cmd =
      std::string(SPECSTREAM_CLI) + " -q " + args + " > " + log.string() + " 2>&1";
  return std::system(cmd.c_str());
}

std::string file_text(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

uint64_t report_number(const fs::path& report, const std::string& key) {
  const std::string text = file_text(report);
  std::string k = "\"";
  k += key;
  k += "\": ";
  const size_t at = text.find(k);
  return at == std::string::npos ? 0 : std::stoull(text.substr(at + k.size()));
}

struct Quality {
  double rms = 0, max = 0;
  uint64_t count = 0, outliers = 0;  // outliers: farther than `far` from the surface
};

Quality measure(const std::string& path, const synth::Surface& truth, double far) {
  auto r = io::open_point_reader(path);
  std::vector<Point> batch(65536);
  Quality q;
  double sum2 = 0;
  while (size_t n = r->read(batch.data(), batch.size()))
    for (size_t i = 0; i < n; ++i) {
      const double d = truth.distance({batch[i].p[0], batch[i].p[1], batch[i].p[2]});
      sum2 += d * d;
      q.max = std::max(q.max, d);
      q.outliers += d > far;
      ++q.count;
    }
  q.rms = std::sqrt(sum2 / std::max<uint64_t>(1, q.count));
  return q;
}

struct Case {
  uint64_t seed;
  uint32_t block_points;
  uint32_t blocks;  // what that block size makes of 100,000 points
};

// One generated scan, filtered in memory and out of core at several block sizes.
void check_scan(uint64_t seed, const std::vector<Case>& cases) {
  const fs::path dir = temp_dir(std::to_string(seed));
  const fs::path log = dir / "log.txt";
  const std::string scan = (dir / "scan.ply").string();
  synth::GenerateParams gp;
  gp.shape = *synth::parse_shape("bumpy-torus");
  gp.points = 100000;
  gp.noise = 0.002;
  gp.seed = seed;
  ASSERT_EQ(cli("generate --shape bumpy-torus --points 100000 --noise 0.002 --seed " +
                    std::to_string(seed) + " --out " + scan,
                log),
            0)
      << file_text(log);
  const auto truth = synth::make_true_surface(gp);
  const double sigma = gp.noise * truth->diagonal();
  const std::string filter = "--filter gaussian:wavelength=8s";

  const std::string ref = (dir / "ref.ply").string();
  ASSERT_EQ(cli("filter " + scan + " " + ref + " " + filter, log), 0) << file_text(log);
  const Quality in_memory = measure(ref, *truth, 5 * sigma);
  // The reference itself is sane: well inside the noise, nothing far off.
  EXPECT_LT(in_memory.rms, sigma);
  EXPECT_EQ(in_memory.outliers, 0u);

  for (const Case& c : cases) {
    SCOPED_TRACE("seed " + std::to_string(seed) + ", --block-points " +
                 std::to_string(c.block_points));
    const std::string out = (dir / ("out-" + std::to_string(c.block_points) + ".ply")).string();
    const fs::path report = dir / ("report-" + std::to_string(c.block_points) + ".json");
    ASSERT_EQ(cli("run " + scan + " " + out + " --job " + (dir / "job").string() +
                      " --force --block-points " + std::to_string(c.block_points) + " " +
                      filter + " --report " + report.string(),
                  log),
              0)
        << file_text(log);
    EXPECT_EQ(report_number(report, "blocks"), c.blocks);
    const Quality q = measure(out, *truth, 5 * sigma);
    std::printf("seed %llu, %u blocks: rms %.6f max %.6f far %llu (in memory: rms %.6f max %.6f)\n",
                static_cast<unsigned long long>(seed), c.blocks, q.rms, q.max,
                static_cast<unsigned long long>(q.outliers), in_memory.rms, in_memory.max);
    ASSERT_EQ(q.count, in_memory.count);
    EXPECT_EQ(q.outliers, 0u) << "points farther than 5 sigma (" << 5 * sigma
                              << ") from the true surface; max " << q.max;
    EXPECT_LT(q.max, 5 * sigma);
    EXPECT_LE(q.rms, 1.5 * in_memory.rms) << "in-memory rms " << in_memory.rms;
    if (c.blocks > 1) {
      EXPECT_GT(report_number(report, "cross_block_neighbour_pairs"), 0u);
    }
  }
  fs::remove_all(dir);
}

}  // namespace

// Seed 1 at 65,536 points per block (two blocks) gave 558 points up to 0.64 off the surface
// (rms 0.026) before cross-block neighbours were found between border leaves.
TEST(EngineQuality, MatchesInMemoryFilterAtEveryBlockCount) {
  check_scan(1, {{1, 262144, 1}, {1, 65536, 2}, {1, 32768, 4}, {1, 16384, 8}});
}

// Another sample of the same surface: two blocks gave 186 far points before the fix.
TEST(EngineQuality, TwoBlocksOfAnotherScan) {
  check_scan(4, {{4, 65536, 2}, {4, 16384, 8}});
}

// The run report carries the processing rows of the paper's Table 1 (thread seconds per stage),
// the patch size statistics and the error estimates, and they agree with the in-memory
// pipeline's on the same file: same SDA error, comparable Parseval change.
TEST(EngineReport, StagesPatchStatisticsAndErrorEstimates) {
  const fs::path dir = temp_dir("report");
  const std::string in = (dir / "in.ply").string();
  ASSERT_EQ(0, cli("generate --shape bumpy-torus --points 100000 --noise 0.002 --seed 3 --out " +
                       in, dir / "log"));
  ASSERT_EQ(0, cli("filter " + in + " " + (dir / "a.ply").string() + " --filter gaussian --report " +
                       (dir / "a.json").string(), dir / "log"));
  const std::string cmd = std::string(SPECSTREAM_CLI) + " run " + in + " " +
                          (dir / "b.ply").string() + " --job " + (dir / "b.job").string() +
                          " --filter gaussian --block-points 16384 --report " +
                          (dir / "b.json").string() + " > " + (dir / "log").string() + " 2>&1";
  ASSERT_EQ(0, std::system(cmd.c_str()));
  const auto a = nlohmann::json::parse(file_text(dir / "a.json"));
  const auto b = nlohmann::json::parse(file_text(dir / "b.json"));
  for (const char* stage : {"read", "dft", "spectral_and_inverse_dft", "reconstruction", "write"})
    EXPECT_GT(b["filter_stages_cpu_seconds"][stage].get<double>(), 0.0) << stage;
  // The BSP phase's stages: in core at this size (no streamed split, no partition files), and
  // together no longer than the phase.
  const auto& sec = b["seconds"];
  EXPECT_GT(sec["bsp_blocks"].get<double>(), 0.0);
  EXPECT_GE(sec["bsp_streamed_splits"].get<double>(), 0.0);
  EXPECT_GE(sec["bsp_distribution"].get<double>(), 0.0);
  EXPECT_LE(sec["bsp_streamed_splits"].get<double>() + sec["bsp_distribution"].get<double>() +
                sec["bsp_blocks"].get<double>(),
            sec["bsp"].get<double>());
  // In core the build reads its input once and its output once, and streams nothing.
  EXPECT_EQ(b["bsp"]["passes"].get<uint32_t>(), 2u);
  EXPECT_EQ(b["bsp"]["streamed_nodes"].get<uint64_t>(), 0u);
  EXPECT_EQ(b["bsp"]["refine_passes"].get<uint64_t>(), 0u);
  const auto& pp = b["patch_points"];
  EXPECT_GE(pp["min"].get<uint32_t>(), 1u);
  EXPECT_LE(pp["min"].get<uint32_t>(), pp["median"].get<uint32_t>());
  EXPECT_LE(pp["median"].get<uint32_t>(), pp["max"].get<uint32_t>());
  EXPECT_NEAR(pp["mean"].get<double>(), 100000.0 / b["patches"].get<double>(), 1e-9);
  const auto& pa = a["patch_points"];  // the in-memory report has the same statistics
  EXPECT_LE(pa["min"].get<uint32_t>(), pa["median"].get<uint32_t>());
  EXPECT_LE(pa["median"].get<uint32_t>(), pa["max"].get<uint32_t>());
  EXPECT_NEAR(pa["mean"].get<double>(), 100000.0 / a["patches"].get<double>(), 1e-9);
  const double sda_a = a["sda_rms"], sda_b = b["sda_rms"];
  EXPECT_NEAR(sda_b, sda_a, 0.1 * sda_a);
  const double pe_a = a["parseval_error_rms"], pe_b = b["parseval_error_rms"];
  EXPECT_GT(pe_b, 0.5 * pe_a);
  EXPECT_LT(pe_b, 2.0 * pe_a);
  const std::string log = file_text(dir / "log");
  EXPECT_NE(log.find("  filter stages (thread s): read "), std::string::npos) << log;
  EXPECT_NE(log.find("  patches: "), std::string::npos) << log;
  std::printf("[ figure ] SDA rms in memory %.5f, out of core %.5f; Parseval rms %.5f / %.5f\n",
              sda_a, sda_b, pe_a, pe_b);
  fs::remove_all(dir);
}
