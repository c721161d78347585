// The spectral filter on real scans from Debian's libcgal-demo data (point sets with normals):
// every point comes out, finite, close to the input, and the surface is smoother (lower
// local roughness: RMS distance of each point to the plane fitted through its neighbours).
#include <gtest/gtest.h>

#include <Eigen/Dense>
#include <algorithm>
#include <cstdlib>
#include <unordered_map>

#include "e2e_support.hpp"
#include "specstream/geom/box.hpp"

using specstream::Point;
namespace fs = std::filesystem;

namespace {

const char* kCgalData = "/usr/share/doc/libcgal-dev/data.tar.gz";

// Roughness: RMS over points of the distance to the least-squares plane of the point's
// k nearest neighbours (uniform grid search).
double roughness(const std::vector<Point>& pts, int k = 12) {
  specstream::Box3 box;
  for (const auto& p : pts) box.add(p.p);
  const double cell = box.diagonal() / std::cbrt(double(pts.size())) * 1.5;
  auto key = [&](int x, int y, int z) { return (int64_t(x) * 73856093) ^ (int64_t(y) * 19349663) ^ (int64_t(z) * 83492791); };
  auto coord = [&](double v, int a) { return int(std::floor((v - box.lo[a]) / cell)); };
  std::unordered_multimap<int64_t, uint32_t> grid;
  for (uint32_t i = 0; i < pts.size(); ++i)
    grid.emplace(key(coord(pts[i].p[0], 0), coord(pts[i].p[1], 1), coord(pts[i].p[2], 2)), i);
  double se = 0;
  std::vector<std::pair<double, uint32_t>> cand;
  for (uint32_t i = 0; i < pts.size(); ++i) {
    cand.clear();
    const int cx = coord(pts[i].p[0], 0), cy = coord(pts[i].p[1], 1), cz = coord(pts[i].p[2], 2);
    for (int dx = -1; dx <= 1; ++dx)
      for (int dy = -1; dy <= 1; ++dy)
        for (int dz = -1; dz <= 1; ++dz) {
          auto range = grid.equal_range(key(cx + dx, cy + dy, cz + dz));
          for (auto it = range.first; it != range.second; ++it) {
            const Point& q = pts[it->second];
            double d2 = 0;
            for (int a = 0; a < 3; ++a) d2 += (q.p[a] - pts[i].p[a]) * (q.p[a] - pts[i].p[a]);
            cand.emplace_back(d2, it->second);
          }
        }
    if (int(cand.size()) < k) continue;
    std::partial_sort(cand.begin(), cand.begin() + k, cand.end());
    Eigen::Vector3d mean = Eigen::Vector3d::Zero();
    for (int j = 0; j < k; ++j) mean += Eigen::Vector3d(pts[cand[j].second].p);
    mean /= k;
    Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
    for (int j = 0; j < k; ++j) {
      Eigen::Vector3d d = Eigen::Vector3d(pts[cand[j].second].p) - mean;
      cov += d * d.transpose();
    }
    Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es(cov);
    const Eigen::Vector3d n = es.eigenvectors().col(0);
    const double d = n.dot(Eigen::Vector3d(pts[i].p) - mean);
    se += d * d;
  }
  return std::sqrt(se / pts.size());
}

class RealScans : public ::testing::TestWithParam<std::string> {};

}  // namespace

TEST_P(RealScans, GaussianFilterSmoothsAndKeepsEveryPoint) {
  if (!fs::exists(kCgalData)) GTEST_SKIP() << "libcgal-demo data not installed";
  const std::string name = GetParam();
  auto dir = e2e::temp_dir("real");
  const std::string cmd = "tar -xzf " + std::string(kCgalData) + " -C " + dir.string() +
                          " data/points_3/" + name;
  ASSERT_EQ(0, std::system(cmd.c_str()));
  const std::string in = (dir / "data/points_3" / name).string();
  const std::string out = (dir / "out.ply").string();
  auto r = e2e::run("filter " + in + " " + out + " --filter gaussian");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  auto a = e2e::read_all(in), b = e2e::read_all(out);
  ASSERT_EQ(a.size(), b.size());
  specstream::Box3 box;
  double se = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    box.add(a[i].p);
    for (int k = 0; k < 3; ++k) {
      ASSERT_TRUE(std::isfinite(b[i].p[k]));
      se += (a[i].p[k] - b[i].p[k]) * (a[i].p[k] - b[i].p[k]);
    }
  }
  const double moved = std::sqrt(se / a.size()) / box.diagonal();
  const double ra = roughness(a), rb = roughness(b);
  std::printf("[ figure ] %s: %zu points, RMS displacement %.4f%% of diagonal, roughness "
              "%.3e -> %.3e (%.2fx)\n", name.c_str(), a.size(), 100 * moved, ra, rb, ra / rb);
  EXPECT_LT(moved, 0.02);  // noisy scans: the filter removes noise, it does not reshape
  EXPECT_LT(rb, ra);
  fs::remove_all(dir);
}

INSTANTIATE_TEST_SUITE_P(CgalDemoData, RealScans,
                         ::testing::Values("kitten.xyz", "sphere_20k_normal.xyz", "hippo1.ply",
                                           "building.ply"),
                         [](const auto& info) {
                           std::string s = info.param;
                           for (auto& c : s)
                             if (!std::isalnum(static_cast<unsigned char>(c))) c = '_';
                           return s;
                         });
