// End-to-end: `specstream import` then `export` on a small PLY, values compared; refusals,
// --force, info --json, an injected disk-full error and a damaged store through the CLI.
#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <random>
#include <sstream>

#include "specstream/io/point_stream.hpp"
#include "specstream/store/store.hpp"

namespace fs = std::filesystem;
using namespace specstream;

namespace {

const std::string& root() {
  static const std::string r = [] {
    std::string p =
        (fs::temp_directory_path() / ("specstream_store_cli_" + std::to_string(::getpid()))).string();
    fs::remove_all(p);
    fs::create_directories(p);
    return p;
  }();
  return r;
}

struct CliRun {
  int code = -1;
  std::string out, err;
};

CliRun run(const std::string& args, const std::string& env = "") {
  const std::string o = root() + "/stdout.txt", e = root() + "/stderr.txt";
  const std::string cmd = env + " " + SPECSTREAM_CLI + " " + args + " >" + o + " 2>" + e;
  const int status = std::system(cmd.c_str());
  CliRun r;
  r.code = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
  std::ifstream fo(o), fe(e);
  std::stringstream so, se;
  so << fo.rdbuf();
  se << fe.rdbuf();
  r.out = so.str();
  r.err = se.str();
  return r;
}

std::vector<Point> make_points(size_t n) {
  std::mt19937_64 rng(3);
  std::uniform_real_distribution<double> u(-1, 1);
  std::vector<Point> pts(n);
  for (size_t i = 0; i < n; ++i) {
    Point& q = pts[i];
    q.p[0] = 300000.0 + 50 * u(rng);
    q.p[1] = 5000000.0 + 50 * u(rng);
    q.p[2] = 100 + u(rng);
    const double l = std::sqrt(0.01 + 0.01 + 1);
    q.n[0] = float(0.1 / l), q.n[1] = float(-0.1 / l), q.n[2] = float(1 / l);
    for (int k = 0; k < 3; ++k) q.rgb[k] = uint8_t(rng());
  }
  return pts;
}

std::vector<Point> read_all(const std::string& path, uint32_t* attrs) {
  auto r = io::open_point_reader(path);
  *attrs = r->info().attributes;
  std::vector<Point> all, batch(4096);
  while (size_t n = r->read(batch.data(), batch.size())) all.insert(all.end(), batch.begin(), batch.begin() + long(n));
  return all;
}

}  // namespace

TEST(StoreCli, ImportExportRoundTrip) {
  const uint32_t attrs = kAttrNormal | kAttrColor;
  const auto pts = make_points(5000);
  const std::string in = root() + "/in.ply", st = root() + "/s.store", out = root() + "/out.ply";
  {
    io::WriteOptions wo;
    wo.attributes = attrs;
    auto w = io::create_point_writer(in, wo, pts.size());
    w->write(pts.data(), pts.size());
    w->commit();
  }
  CliRun r = run("import " + in + " --store " + st + " --chunk-points 1000");
  ASSERT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.err.find("5000 points"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("5 chunks"), std::string::npos) << r.err;

  r = run("export " + st + " " + out);
  ASSERT_EQ(r.code, 0) << r.err;
  uint32_t got_attrs = 0;
  const auto back = read_all(out, &got_attrs);
  EXPECT_EQ(got_attrs, attrs);
  ASSERT_EQ(back.size(), pts.size());
  double max_err = 0;
  for (size_t i = 0; i < pts.size(); ++i) {
    for (int k = 0; k < 3; ++k) {
      max_err = std::max(max_err, std::fabs(back[i].p[k] - pts[i].p[k]));
      ASSERT_EQ(back[i].n[k], pts[i].n[k]) << i;
      ASSERT_EQ(back[i].rgb[k], pts[i].rgb[k]) << i;
    }
  }
  // Chunks span 100 units: float offsets from the chunk centre keep 2^-24 * 50 = 3e-6.
  EXPECT_LE(max_err, std::ldexp(50.0, -24) + 1e-9);
  std::printf("[ metric ] CLI round trip: 5000 points, max position error %.3g\n", max_err);

  r = run("info " + st + " --json");
  ASSERT_EQ(r.code, 0) << r.err;
  const auto j = nlohmann::json::parse(r.out);
  EXPECT_EQ(j["kind"], "store");
  EXPECT_EQ(j["points"], 5000);
  EXPECT_EQ(j["chunks"], 5);
  EXPECT_GT(double(j["spacing"]["mean_nearest_neighbour"]), 0.0);
  r = run("info " + in + " --json");
  ASSERT_EQ(r.code, 0) << r.err;
  EXPECT_EQ(nlohmann::json::parse(r.out)["points"], 5000);
  EXPECT_EQ(run("info " + st).code, 0);

  // An existing store is replaced only with --force; a non-store directory never.
  r = run("import " + in + " --store " + st);
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.err.find("--force"), std::string::npos) << r.err;
  EXPECT_EQ(run("import " + in + " --store " + st + " --force --chunk-points 1k").code, 0);
  fs::create_directories(root() + "/plain");
  std::ofstream(root() + "/plain/keep.txt") << "x";
  r = run("import " + in + " --store " + root() + "/plain --force");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.err.find("not a specstream store"), std::string::npos) << r.err;
  EXPECT_TRUE(fs::exists(root() + "/plain/keep.txt"));

  // Disk full on the first write: clean error, no store.
  r = run("import " + in + " --store " + root() + "/full.store", "SPECSTREAM_FAULT=write:1:ENOSPC");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.err.find("No space left"), std::string::npos) << r.err;
  EXPECT_FALSE(fs::exists(root() + "/full.store"));

  // A damaged chunk: export refuses, naming the file, the chunk and the offset.
  store::StoreReader reader(st);
  const uint64_t at = reader.chunk_info(2).offset + 5;
  {
    std::fstream f(st + "/points.bin", std::ios::in | std::ios::out | std::ios::binary);
    f.seekg(long(at));
    char c;
    f.get(c);
    f.seekp(long(at));
    f.put(char(c ^ 0x10));
  }
  r = run("export " + st + " " + root() + "/bad.ply");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.err.find("points.bin"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("chunk 2"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("offset " + std::to_string(reader.chunk_info(2).offset)), std::string::npos)
      << r.err;
  EXPECT_FALSE(fs::exists(root() + "/bad.ply"));
  fs::remove_all(root());
}
