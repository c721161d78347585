// End-to-end tests of `specstream normals` and `specstream import --estimate-normals`: PTX
// scanner positions orient each scan towards its scanner, --viewpoint, propagation, out of core
// on stores (byte-identical for any --memory and --threads), in core, and the usage errors.
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <random>
#include <sstream>

#include "e2e/e2e_support.hpp"
#include "specstream/store/store.hpp"
#include "specstream/synth/generate.hpp"

using namespace specstream;

namespace {

// A unit sphere centred at (5, 0, 0), scanned from its centre in two scans (upper and lower
// half), the second with the scanner turned 90 degrees about z. Points are written in each
// scanner's frame; the transform maps them back.
std::string sphere_ptx(size_t per_scan) {
  std::mt19937_64 rng(4);
  std::normal_distribution<double> g;
  std::string f;
  for (int scan = 0; scan < 2; ++scan) {
    f += std::to_string(per_scan + 1) + "\n1\n5 0 0\n1 0 0\n0 1 0\n0 0 1\n";
    f += scan == 0 ? "1 0 0 0\n0 1 0 0\n0 0 1 0\n5 0 0 1\n" : "0 1 0 0\n-1 0 0 0\n0 0 1 0\n5 0 0 1\n";
    f += "0 0 0 0.5\n";  // one empty return per scan
    for (size_t i = 0; i < per_scan; ++i) {
      double v[3];
      double l = 0;
      for (double& c : v) {
        c = g(rng);
        l += c * c;
      }
      l = std::sqrt(l);
      for (double& c : v) c /= l;
      if ((v[2] >= 0) != (scan == 0)) v[2] = -v[2];
      // World offset from the centre is v; in the turned frame local = R^-1 v: (y, -x, z).
      const double x = scan == 0 ? v[0] : v[1], y = scan == 0 ? v[1] : -v[0];
      char line[128];
      std::snprintf(line, sizeof line, "%.9f %.9f %.9f 0.5\n", x, y, v[2]);
      f += line;
    }
  }
  return f;
}

double inward_fraction(const std::vector<Point>& pts) {
  size_t in = 0;
  for (const Point& q : pts) {
    const double d = (5 - q.p[0]) * q.n[0] - q.p[1] * q.n[1] - q.p[2] * q.n[2];
    if (d > 0) ++in;
  }
  return double(in) / double(pts.size());
}

std::vector<Point> read_store(const std::string& dir) {
  store::StoreReader r(dir);
  std::vector<Point> pts;
  r.for_each_chunk([&](const store::ChunkView& v) { pts.insert(pts.end(), v.points, v.points + v.size); });
  return pts;
}

std::string file_bytes(const std::filesystem::path& p) {
  std::ifstream f(p, std::ios::binary);
  std::stringstream s;
  s << f.rdbuf();
  return s.str();
}

// Positions only: an XYZ file of a generated torus with noise.
synth::GenerateParams write_raw_torus(const std::string& path, uint64_t n) {
  synth::GenerateParams g;
  g.shape = synth::Shape::kTorus;
  g.points = n;
  g.noise = 0.001;
  std::ofstream f(path);
  char line[128];
  for (const Point& q : synth::generate(g)) {
    std::snprintf(line, sizeof line, "%.9f %.9f %.9f\n", q.p[0], q.p[1], q.p[2]);
    f << line;
  }
  return g;
}

double outward_fraction(const std::vector<Point>& pts, const synth::GenerateParams& g) {
  const auto surface = synth::make_true_surface(g);
  size_t out = 0;
  for (const Point& q : pts) {
    const synth::Vec3 e = surface->closest({q.p[0], q.p[1], q.p[2]}).normal;
    if (e[0] * q.n[0] + e[1] * q.n[1] + e[2] * q.n[2] > 0) ++out;
  }
  return double(out) / double(pts.size());
}

}  // namespace

TEST(NormalsCli, ImportEstimatesNormalsOutOfCoreWhateverTheBudget) {
  const auto dir = e2e::temp_dir("normals-import");
  const std::string raw = (dir / "torus.xyz").string();
  const synth::GenerateParams g = write_raw_torus(raw, 40000);
  std::string first;
  int run = 0;
  for (const char* opts : {"--threads 1 import", "--threads 2 import"})
    for (const char* mem : {"24MiB", "1GiB"}) {
      // (std::string("s") + ...: GCC 12 warns falsely (-Wrestrict) on "s" + std::to_string.)
      const std::string st = (dir / (std::string("s") + std::to_string(run++) + ".store")).string();
      auto r = e2e::run(std::string(opts) + " " + raw + " --store " + st +
                        " --estimate-normals --block-points 2048 --memory " + mem);
      ASSERT_EQ(r.exit_code, 0) << r.output;
      EXPECT_NE(r.output.find("normals: 40000 points"), std::string::npos) << r.output;
      const std::string bytes =
          file_bytes(std::filesystem::path(st) / "points.bin") +
          file_bytes(std::filesystem::path(st) / "manifest.bin");
      if (first.empty()) {
        first = bytes;
        const auto pts = read_store(st);
        ASSERT_EQ(pts.size(), 40000u);
        EXPECT_GE(outward_fraction(pts, g), 0.999);
      } else {
        EXPECT_TRUE(bytes == first) << opts << " " << mem;
      }
    }
  // No temporary directories left beside the stores.
  for (const auto& e : std::filesystem::directory_iterator(dir))
    EXPECT_EQ(e.path().filename().string().find("tmp"), std::string::npos) << e.path();
  // `normals` on that store, out of core, into a file; and on the raw file in core.
  const std::string out = (dir / "again.ply").string();
  auto r = e2e::run("normals " + (dir / "s0.store").string() + " " + out +
                    " --block-points 4096 --report " + (dir / "r.json").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_GE(outward_fraction(e2e::read_all(out), g), 0.999);
  EXPECT_NE(file_bytes(dir / "r.json").find("\"out_of_core\": true"), std::string::npos);
  r = e2e::run("normals " + raw + " " + out + " --in-core");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_GE(outward_fraction(e2e::read_all(out), g), 0.999);
  // An existing store is refused without --force.
  r = e2e::run("import " + raw + " --store " + (dir / "s0.store").string() + " --estimate-normals");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("--force"), std::string::npos) << r.output;
}

TEST(NormalsCli, ImportPtxOrientsTowardsEachScanner) {
  const auto dir = e2e::temp_dir("normals-import-ptx");
  const std::string in = (dir / "site.ptx").string(), st = (dir / "site.store").string();
  {
    std::ofstream f(in);
    f << sphere_ptx(5000);
  }
  auto r = e2e::run("import " + in + " --store " + st + " --estimate-normals");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("2 scans; normals oriented towards their scanner positions"),
            std::string::npos) << r.output;
  EXPECT_EQ(inward_fraction(read_store(st)), 1.0);
  // Ignoring the scanners: propagation orients the closed sphere outward.
  r = e2e::run("import " + in + " --store " + st + " --force --estimate-normals --ignore-scans");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_LE(inward_fraction(read_store(st)), 0.001);
  // --viewpoint outside the sphere, far along +x: the normals face it (x-component sign).
  r = e2e::run("import " + in + " --store " + st + " --force --estimate-normals --viewpoint 50,0,0");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  size_t away = 0;
  for (const Point& q : read_store(st))
    if ((50 - q.p[0]) * q.n[0] - q.p[1] * q.n[1] - q.p[2] * q.n[2] < -1e-6) ++away;
  EXPECT_EQ(away, 0u);
}

TEST(NormalsCli, OutOfCoreUsageErrors) {
  const auto dir = e2e::temp_dir("normals-ooc-usage");
  const std::string raw = (dir / "torus.xyz").string();
  write_raw_torus(raw, 3000);
  auto r = e2e::run("import " + raw + " --store " + (dir / "a.store").string() + " --k 12");
  EXPECT_EQ(r.exit_code, 2) << r.output;  // --k needs --estimate-normals
  r = e2e::run("normals " + raw + " " + (dir / "a.store").string() + " --memory 1MiB");
  EXPECT_EQ(r.exit_code, 2) << r.output;
  EXPECT_NE(r.output.find("give at least"), std::string::npos) << r.output;
  EXPECT_FALSE(std::filesystem::exists(dir / "a.store"));
  r = e2e::run("normals " + raw + " " + (dir / "a.bin").string());
  EXPECT_EQ(r.exit_code, 2) << r.output;
  r = e2e::run("normals " + raw + " " + (dir / "a.store").string() + " --in-core");
  EXPECT_EQ(r.exit_code, 2) << r.output;
  r = e2e::run("normals " + raw + " " + (dir / "a.store").string() + " --keep-orientation");
  EXPECT_EQ(r.exit_code, 2) << r.output;  // the xyz file has no normals to keep
}

TEST(NormalsCli, PtxScansFaceTheirScanner) {
  const auto dir = e2e::temp_dir("normals");
  const std::string in = (dir / "site.ptx").string(), out = (dir / "site.ply").string();
  {
    std::ofstream f(in);
    f << sphere_ptx(5000);
  }
  auto r = e2e::run("normals " + in + " " + out + " --report " + (dir / "r.json").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("2 scans; normals oriented towards their scanner positions"),
            std::string::npos) << r.output;
  const auto pts = e2e::read_all(out);
  ASSERT_EQ(pts.size(), 10000u);  // the two empty returns skipped
  EXPECT_EQ(inward_fraction(pts), 1.0);  // the scanners sit inside
  // Ignoring the scans, propagation orients the closed surface outward.
  r = e2e::run("normals " + in + " " + out + " --ignore-scans");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_LE(inward_fraction(e2e::read_all(out)), 0.001);
  // One global viewpoint inside the sphere instead of the scans: inward again.
  r = e2e::run("normals " + in + " " + out + " --ignore-scans --viewpoint 5,0,0.2 --k 24");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_EQ(inward_fraction(e2e::read_all(out)), 1.0);
}

TEST(NormalsCli, UsageErrors) {
  const auto dir = e2e::temp_dir("normals-usage");
  const std::string in = (dir / "a.xyz").string();
  {
    std::ofstream f(in);
    f << "0 0 0\n1 0 0\n0 1 0\n1 1 0\n";
  }
  auto r = e2e::run("normals " + in + " " + (dir / "o.las").string());
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_NE(r.output.find("a LAS 1.2 file has no normal fields"), std::string::npos) << r.output;
  r = e2e::run("normals " + in + " " + (dir / "o.ply").string() + " --viewpoint 1,2");
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_NE(r.output.find("--viewpoint expects three finite numbers"), std::string::npos);
  r = e2e::run("normals " + in + " " + (dir / "o.ply").string() + " --k 2");
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_FALSE(std::filesystem::exists(dir / "o.ply"));
  r = e2e::run("normals " + in + " " + (dir / "o.ply").string());
  EXPECT_EQ(r.exit_code, 0) << r.output;
  const auto pts = e2e::read_all((dir / "o.ply").string());
  ASSERT_EQ(pts.size(), 4u);
  for (const Point& q : pts) EXPECT_NEAR(q.n[2], 1.0, 1e-6);  // a plane, highest point +z
}

// --keep-orientation with --in-core: every estimate takes the side of the input's own normal
// (here outward on one half of a sphere and inward on the other), as the out-of-core path does.
TEST(NormalsCli, InCoreKeepsTheInputOrientation) {
  const auto dir = e2e::temp_dir("normals-keep");
  const std::string in = (dir / "in.xyz").string(), out = (dir / "out.ply").string();
  {
    std::ofstream f(in);
    std::mt19937_64 rng(5);
    std::normal_distribution<double> g;
    for (int i = 0; i < 4000; ++i) {
      double v[3] = {g(rng), g(rng), g(rng)};
      const double r = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
      const double side = v[0] < 0 ? -1.0 : 1.0;  // inward where x < 0
      f << v[0] / r << ' ' << v[1] / r << ' ' << v[2] / r << ' ' << side * v[0] / r << ' '
        << side * v[1] / r << ' ' << side * v[2] / r << '\n';
    }
  }
  for (const char* mode : {" --in-core", ""}) {
    auto r = e2e::run("normals " + in + " " + out + " --keep-orientation" + mode);
    ASSERT_EQ(r.exit_code, 0) << mode << r.output;
    const auto pts = e2e::read_all(out);
    ASSERT_EQ(pts.size(), 4000u);
    size_t wrong = 0;
    for (const Point& q : pts) {
      const double radial = q.p[0] * q.n[0] + q.p[1] * q.n[1] + q.p[2] * q.n[2];
      if ((q.p[0] < 0) != (radial < 0)) ++wrong;
    }
    EXPECT_EQ(wrong, 0u) << mode;
  }
}
