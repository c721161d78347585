// Tests of normal estimation and orientation: the kNN index against brute force, the angular
// error of estimated normals against the exact normals of generated surfaces with noise, the
// orientation of closed surfaces without a viewpoint, viewpoint (scan) orientation,
// determinism across thread counts, degenerate input, and the figures on the libcgal-demo
// point sets that ship with normals.
#include <gtest/gtest.h>
#include <tbb/global_control.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <random>

#include "specstream/core/error.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/normals/knn.hpp"
#include "specstream/normals/normals.hpp"
#include "specstream/synth/generate.hpp"

namespace fs = std::filesystem;
using namespace specstream;

namespace {

double angle_deg(const float* a, const float* b, bool unsigned_angle) {
  double d = 0, la = 0, lb = 0;
  for (int k = 0; k < 3; ++k) {
    d += double(a[k]) * b[k];
    la += double(a[k]) * a[k];
    lb += double(b[k]) * b[k];
  }
  d /= std::sqrt(la * lb);
  if (unsigned_angle) d = std::fabs(d);
  return std::acos(std::clamp(d, -1.0, 1.0)) * 180.0 / M_PI;
}

struct Figures {
  double median_deg = 0;     // unsigned angle error
  double same_fraction = 0;  // fraction oriented like the reference
};

Figures compare(const std::vector<Point>& est, const std::vector<Point>& ref) {
  std::vector<double> err(est.size());
  uint64_t same = 0;
  for (size_t i = 0; i < est.size(); ++i) {
    err[i] = angle_deg(est[i].n, ref[i].n, true);
    if (angle_deg(est[i].n, ref[i].n, false) < 90) ++same;
  }
  std::nth_element(err.begin(), err.begin() + err.size() / 2, err.end());
  return {err[err.size() / 2], double(same) / double(est.size())};
}

std::vector<Point> generated(synth::Shape shape, uint64_t n, double noise, uint64_t seed = 1) {
  synth::GenerateParams g;
  g.shape = shape;
  g.points = n;
  g.noise = noise;
  g.seed = seed;
  return synth::generate(g);
}

}  // namespace

TEST(Knn, MatchesBruteForceWithTiesAndRadius) {
  std::mt19937_64 rng(3);
  std::uniform_int_distribution<int> grid(0, 20);  // a lattice: many equal distances
  std::vector<Point> pts(3000);
  for (Point& q : pts)
    for (double& c : q.p) c = grid(rng) * 0.5;
  pts[10] = pts[11];  // duplicates
  const normals::KnnIndex index(pts);
  std::vector<uint32_t> idx(20);
  std::vector<double> d2(20);
  for (size_t i = 0; i < pts.size(); i += 7) {
    for (double radius : {0.0, 0.8}) {
      std::vector<std::pair<double, uint32_t>> all;
      for (uint32_t j = 0; j < pts.size(); ++j) {
        double d = 0;
        for (int a = 0; a < 3; ++a) d += (pts[j].p[a] - pts[i].p[a]) * (pts[j].p[a] - pts[i].p[a]);
        if (radius == 0 || d <= radius * radius) all.push_back({d, j});
      }
      std::sort(all.begin(), all.end());
      const size_t m = index.query(pts[i].p, 20, radius, idx.data(), d2.data());
      ASSERT_EQ(m, std::min<size_t>(20, all.size()));
      for (size_t k = 0; k < m; ++k) {
        EXPECT_EQ(idx[k], all[k].second) << "query " << i << " rank " << k;
        EXPECT_EQ(d2[k], all[k].first);
      }
    }
  }
}

// Median unsigned angle error at noise sigma = 0.1% of the diagonal, per shape, 50k points
// (sigma is then 0.2-0.35 of the point spacing). The PCA error from noise falls like 1/k, so
// this needs k = 48 (the default); with k = 16 the same clouds give 3.8-5.6 degrees
// (docs/normals.md has the table). At a tenth of that noise k = 16 is within 1 degree.
TEST(Normals, AngularErrorOnGeneratedSurfaces) {
  struct Case {
    double noise;
    uint32_t k;
    double max_median_deg;
  };
  for (const Case c : {Case{0.001, 48, 2.0}, Case{0.0001, 16, 1.0}}) {
    for (synth::Shape shape : {synth::Shape::kSphere, synth::Shape::kTorus,
                               synth::Shape::kBumpyTorus, synth::Shape::kTerrain}) {
      const std::string name(synth::shape_name(shape));
      SCOPED_TRACE(name + " noise " + std::to_string(c.noise));
      const auto truth = generated(shape, 50000, c.noise);
      auto pts = truth;
      normals::NormalParams params;
      params.k = c.k;
      normals::NormalStats stats;
      normals::estimate_normals(pts, params, stats);
      const Figures f = compare(pts, truth);
      std::printf("  %-12s noise %.2f%% k=%u: median error %.3f deg, oriented %.5f\n",
                  name.c_str(), c.noise * 100, c.k, f.median_deg, f.same_fraction);
      RecordProperty(name + "_k" + std::to_string(c.k) + "_median_deg",
                     std::to_string(f.median_deg));
      EXPECT_LE(f.median_deg, c.max_median_deg);
      EXPECT_EQ(stats.degenerate, 0u);
      EXPECT_EQ(stats.points, 50000u);
    }
  }
}

// Without a viewpoint, closed (and upward open) surfaces come out oriented outward / upward.
TEST(Normals, PropagationOrientsClosedSurfacesOutward) {
  for (synth::Shape shape : {synth::Shape::kSphere, synth::Shape::kTorus,
                             synth::Shape::kBumpyTorus, synth::Shape::kTerrain}) {
    const std::string name(synth::shape_name(shape));
    SCOPED_TRACE(name);
    for (double noise : {0.0, 0.001}) {
      const auto truth = generated(shape, 40000, noise, 5);
      auto pts = truth;
      normals::NormalStats stats;
      normals::estimate_normals(pts, {}, stats);
      const Figures f = compare(pts, truth);
      std::printf("  %-12s noise %.3f: oriented %.5f, %llu components, %llu unconfident\n",
                  name.c_str(), noise, f.same_fraction,
                  static_cast<unsigned long long>(stats.components),
                  static_cast<unsigned long long>(stats.unconfident));
      EXPECT_GE(f.same_fraction, 0.999);
      EXPECT_EQ(stats.by_propagation, pts.size());
      EXPECT_EQ(stats.by_viewpoint, 0u);
    }
  }
}

TEST(Normals, ViewpointsOrientTowardsTheScanner) {
  // A plane z = 0 seen from above (first half) and from below (second half).
  std::mt19937_64 rng(9);
  std::uniform_real_distribution<double> u(-1, 1);
  std::vector<Point> pts(20000);
  for (Point& q : pts) {
    q.p[0] = u(rng);
    q.p[1] = u(rng);
  }
  normals::NormalParams params;
  params.views = {{0, 10000, {0, 0, 5}}, {10000, 20000, {0.5, 0, -3}}};
  normals::NormalStats stats;
  normals::estimate_normals(pts, params, stats);
  for (size_t i = 0; i < pts.size(); ++i) {
    ASSERT_NEAR(std::fabs(pts[i].n[2]), 1.0, 1e-6);
    ASSERT_EQ(pts[i].n[2] > 0, i < 10000) << i;
  }
  EXPECT_EQ(stats.by_viewpoint, 20000u);
  EXPECT_EQ(stats.by_propagation, 0u);
  // One global viewpoint inside a sphere: every normal points inward.
  const auto truth = generated(synth::Shape::kSphere, 20000, 0.001);
  auto sphere = truth;
  params = {};
  params.viewpoint = std::array<double, 3>{0.1, 0, 0};
  normals::estimate_normals(sphere, params, stats);
  EXPECT_EQ(compare(sphere, truth).same_fraction, 0.0);
}

TEST(Normals, DeterministicWhateverTheThreadCount) {
  const auto truth = generated(synth::Shape::kBumpyTorus, 50000, 0.002, 2);
  auto one = truth, two = truth;
  normals::NormalStats s1, s2;
  {
    tbb::global_control c(tbb::global_control::max_allowed_parallelism, 1);
    normals::estimate_normals(one, {}, s1);
  }
  normals::estimate_normals(two, {}, s2);
  for (size_t i = 0; i < one.size(); ++i)
    ASSERT_EQ(std::memcmp(one[i].n, two[i].n, sizeof one[i].n), 0) << i;
  EXPECT_EQ(s1.unconfident, s2.unconfident);
  EXPECT_EQ(s1.components, s2.components);
}

TEST(Normals, DegenerateInputAndParameters) {
  std::vector<Point> two(2);
  two[1].p[0] = 1;
  normals::NormalStats stats;
  normals::estimate_normals(two, {}, stats);
  EXPECT_EQ(stats.degenerate, 2u);
  for (const Point& q : two) EXPECT_EQ(q.n[2], 1.0f);
  // All at one spot: no plane.
  std::vector<Point> same(50);
  stats = {};
  normals::estimate_normals(same, {}, stats);
  EXPECT_EQ(stats.degenerate, 50u);
  // A radius that holds no neighbours.
  auto pts = generated(synth::Shape::kPlane, 1000, 0);
  normals::NormalParams p;
  p.radius = 1e-9;
  stats = {};
  normals::estimate_normals(pts, p, stats);
  EXPECT_EQ(stats.degenerate, 1000u);
  // Two far-apart clouds are two components.
  auto a = generated(synth::Shape::kSphere, 3000, 0);
  auto b = a;
  for (Point& q : b) q.p[0] += 100;
  a.insert(a.end(), b.begin(), b.end());
  stats = {};
  normals::estimate_normals(a, {}, stats);
  EXPECT_EQ(stats.components, 2u);
  EXPECT_EQ(stats.minor_component_points, 3000u);
  std::vector<Point> empty;
  normals::estimate_normals(empty, {}, stats);

  p = {};
  p.k = 2;
  EXPECT_THROW(normals::estimate_normals(pts, p, stats), UsageError);
  p = {};
  p.radius = -1;
  EXPECT_THROW(normals::estimate_normals(pts, p, stats), UsageError);
  p = {};
  p.views = {{0, 5000, {0, 0, 0}}};
  EXPECT_THROW(normals::estimate_normals(pts, p, stats), UsageError);
}

// The libcgal-demo point sets that ship with normals: how close estimated normals come.
TEST(Normals, CgalDemoPointSets) {
  const std::string archive = "/usr/share/doc/libcgal-dev/data.tar.gz";
  if (!fs::exists(archive)) GTEST_SKIP() << archive << " is not installed";
  const fs::path dir = fs::temp_directory_path() / ("specstream_normals_cgal." +
                                                   std::to_string(::getpid()));
  fs::create_directories(dir);
  const std::string files[] = {"data/points_3/kitten.xyz", "data/points_3/sphere_20k_normal.xyz",
                               "data/points_3/hippo1.ply", "data/points_3/building.ply"};
  std::string cmd = "tar -xzf " + archive + " -C " + dir.string();
  for (const auto& f : files) cmd += " " + f;
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
  for (const auto& f : files) {
    auto reader = io::open_point_reader((dir / f).string());
    ASSERT_TRUE(reader->info().attributes & kAttrNormal) << f;
    std::vector<Point> ref, batch(65536);
    while (size_t n = reader->read(batch.data(), batch.size()))
      ref.insert(ref.end(), batch.begin(), batch.begin() + n);
    auto pts = ref;
    normals::NormalStats stats;
    normals::NormalParams p16;  // these clean scans keep more detail with few neighbours
    p16.k = 16;
    normals::estimate_normals(pts, p16, stats);
    const Figures fig = compare(pts, ref);
    const std::string name = fs::path(f).stem().string();
    if (name == "sphere_20k_normal") {
      // This set is a noisy sphere whose shipped normals are perturbed too: measure both
      // against the radial direction, the true normal of the unit sphere.
      auto radial = ref;
      for (Point& q : radial) {
        const double l = std::sqrt(q.p[0] * q.p[0] + q.p[1] * q.p[1] + q.p[2] * q.p[2]);
        for (int a = 0; a < 3; ++a) q.n[a] = static_cast<float>(q.p[a] / l);
      }
      const Figures ours = compare(pts, radial), shipped = compare(ref, radial);
      // Its noise is about twice the point spacing: a wide neighbourhood is what it needs.
      auto wide = ref;
      normals::NormalParams p64;
      p64.k = 64;
      normals::NormalStats s64;
      normals::estimate_normals(wide, p64, s64);
      const Figures ours64 = compare(wide, radial);
      std::printf("  %-18s against the radial direction: ours %.3f deg (outward %.4f), with "
                  "k=64 %.3f deg (outward %.4f); shipped %.3f deg (outward %.4f)\n",
                  name.c_str(), ours.median_deg, ours.same_fraction, ours64.median_deg,
                  ours64.same_fraction, shipped.median_deg, shipped.same_fraction);
      EXPECT_LT(ours64.median_deg, shipped.median_deg);
      EXPECT_GE(ours64.same_fraction, 0.99);
    }
    std::printf("  %-18s %7zu points: median unsigned error %.3f deg, same orientation %.4f, "
                "%llu components, %llu unconfident\n",
                name.c_str(), pts.size(), fig.median_deg, fig.same_fraction,
                static_cast<unsigned long long>(stats.components),
                static_cast<unsigned long long>(stats.unconfident));
    RecordProperty(name + "_median_deg", std::to_string(fig.median_deg));
    RecordProperty(name + "_same_orientation", std::to_string(fig.same_fraction));
    // Loose bounds that still catch a broken estimator (a random normal has a median unsigned
    // error of 60 degrees, a random sign half the points flipped).
    if (name == "kitten" || name == "hippo1") {
      EXPECT_LT(fig.median_deg, 10.0) << name;
      EXPECT_GE(fig.same_fraction, 0.99) << name;
    } else if (name == "building") {  // planar pieces meeting at creases, 12 components
      EXPECT_LT(fig.median_deg, 10.0) << name;
      EXPECT_GE(fig.same_fraction, 0.8) << name;
    }
  }
  fs::remove_all(dir);
}
