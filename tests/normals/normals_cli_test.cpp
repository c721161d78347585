// End-to-end tests of `specstream normals`: PTX scanner positions orient each scan towards its
// scanner, --viewpoint, propagation, and the usage errors.
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <random>

#include "e2e/e2e_support.hpp"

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

}  // namespace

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
