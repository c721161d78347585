// Tests of the analytic surfaces, the generator and the measurement tools.
#include <gtest/gtest.h>
#include <tbb/task_arena.h>

#include <Eigen/Dense>
#include <chrono>
#include <cmath>
#include <cstring>
#include <numbers>

#include "specstream/core/error.hpp"
#include "specstream/synth/generate.hpp"
#include "specstream/synth/measure.hpp"
#include "specstream/synth/surface.hpp"

namespace specstream::synth {
namespace {

constexpr double kPi = std::numbers::pi;

Vec3 pos(const Point& q) {
  return {q.p[0], q.p[1], q.p[2]};
}

GenerateParams params_for(Shape s, uint64_t n, double noise = 0, double blur = 0,
                          uint64_t seed = 1) {
  GenerateParams p;
  p.shape = s;
  p.points = n;
  p.noise = noise;
  p.blur = blur;
  p.seed = seed;
  return p;
}

class EveryShape : public ::testing::TestWithParam<Shape> {};

// Zero-noise samples lie on the surface and carry its exact normal.
TEST_P(EveryShape, SamplesLieOnSurfaceWithExactNormals) {
  for (double blur : {0.0, 0.01}) {
    const auto params = params_for(GetParam(), 20000, 0, blur);
    const auto surface = make_surface(params);
    const double diag = surface->diagonal();
    const auto pts = generate(params);
    ASSERT_EQ(pts.size(), 20000u);
    double worst_d = 0, worst_angle = 0;
    Box3 box;
    for (const auto& q : pts) {
      const auto c = surface->closest(pos(q));
      ASSERT_TRUE(c.converged);
      worst_d = std::max(worst_d, std::abs(c.signed_distance));
      const double n[3] = {q.n[0], q.n[1], q.n[2]};
      worst_angle = std::max(worst_angle, angle_deg(n, c.normal.data()));
      EXPECT_NEAR(std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), 1.0, 1e-6);
      box.add(q.p);
    }
    EXPECT_LE(worst_d, 1e-9 * diag) << shape_name(GetParam()) << " blur " << blur;
    EXPECT_LE(worst_angle, 1e-3) << shape_name(GetParam());  // float-stored normals
    // The nominal bounds contain every sample and are not loose by more than 10% in diagonal.
    const Box3 nominal = surface->bounds();
    for (int k = 0; k < 3; ++k) {
      EXPECT_GE(box.lo[k], nominal.lo[k] - 1e-12);
      EXPECT_LE(box.hi[k], nominal.hi[k] + 1e-12);
    }
    EXPECT_GT(box.diagonal(), 0.9 * diag);
  }
}

// Points moved by a known offset along the normal are found at that signed distance, with
// the original point as closest point.
TEST_P(EveryShape, DistanceRecoversKnownOffsets) {
  const auto params = params_for(GetParam(), 4000);
  const auto surface = make_surface(params);
  const double diag = surface->diagonal();
  const auto pts = generate(params);
  Rng rng(77);
  double worst_d = 0, worst_p = 0, worst_n = 0;
  for (const auto& q : pts) {
    const double off = rng.uniform(-0.03, 0.03) * diag;
    const Vec3 moved{q.p[0] + off * q.n[0], q.p[1] + off * q.n[1], q.p[2] + off * q.n[2]};
    const auto c = surface->closest(moved);
    ASSERT_TRUE(c.converged);
    worst_d = std::max(worst_d, std::abs(c.signed_distance - off));
    worst_p = std::max(worst_p,
                       std::hypot(c.point[0] - q.p[0], c.point[1] - q.p[1], c.point[2] - q.p[2]));
    const double n[3] = {q.n[0], q.n[1], q.n[2]};
    worst_n = std::max(worst_n, angle_deg(n, surface->normal_at_closest(moved).data()));
    EXPECT_NEAR(surface->distance(moved), std::abs(off), 1e-6 * diag);
  }
  // The offset is along the float-rounded normal, hence ~1e-8 relative slack.
  EXPECT_LE(worst_d, 1e-8 * diag) << shape_name(GetParam());
  EXPECT_LE(worst_p, 1e-6 * diag) << shape_name(GetParam());
  EXPECT_LE(worst_n, 1e-3) << shape_name(GetParam());
}

INSTANTIATE_TEST_SUITE_P(Shapes, EveryShape, ::testing::ValuesIn(all_shapes()),
                         [](const auto& info) {
                           std::string s(shape_name(info.param));
                           for (auto& c : s)
                             if (c == '-') c = '_';
                           return s;
                         });

// Measured noise sigma (std of signed distance to the true surface) matches the request.
TEST(Generate, NoiseSigmaMatchesRequest) {
  for (Shape s : {Shape::kBumpyTorus, Shape::kTerrain, Shape::kSphere}) {
    const auto params = params_for(s, 40000, 0.002);
    const auto surface = make_true_surface(params);
    const auto pts = generate(params);
    const auto err = measure_against_surface(*surface, pts);
    const double sigma = 0.002 * surface->diagonal();
    const double sd = std::sqrt(err.distance.rms * err.distance.rms -
                                err.distance.mean_signed * err.distance.mean_signed);
    EXPECT_NEAR(sd / sigma, 1.0, 0.03) << shape_name(s);
    EXPECT_NEAR(err.distance.mean_signed / sigma, 0.0, 0.03) << shape_name(s);
    // Normals are exact: the noise moves points along them, so the angle error is tiny.
    EXPECT_LT(err.normal.max_deg, 1.0) << shape_name(s);
    EXPECT_EQ(err.unconverged, 0u);
  }
}

// Same seed, same bytes; another seed, other points; thread count irrelevant.
TEST(Generate, DeterministicFromSeed) {
  auto params = params_for(Shape::kBumpyTorus, 150000, 0.003, 0.002, 42);
  params.colors = params.intensity = true;
  const auto a = generate(params);
  std::vector<Point> b;
  tbb::task_arena one(1);
  one.execute([&] { b = generate(params); });
  ASSERT_EQ(a.size(), b.size());
  EXPECT_EQ(0, std::memcmp(a.data(), b.data(), a.size() * sizeof(Point)));
  params.seed = 43;
  const auto c = generate(params);
  size_t same = 0;
  for (size_t i = 0; i < a.size(); ++i) same += a[i].p[0] == c[i].p[0];
  EXPECT_EQ(same, 0u);
  // A prefix of a larger run is the smaller run: batch b depends on (seed, b) only.
  params.seed = 42;
  params.points = 70000;
  const auto d = generate(params);
  EXPECT_EQ(0, std::memcmp(a.data(), d.data(), d.size() * sizeof(Point)));
  // Colour and intensity are set and vary.
  std::set<int> reds;
  for (size_t i = 0; i < 1000; ++i) reds.insert(a[i].rgb[0]);
  EXPECT_GT(reds.size(), 20u);
  EXPECT_GE(a[0].intensity, 0.2f);
}

// Noise-free positions do not depend on the noise level: a noisy file and its clean twin
// correspond point by point, displaced along the normal only.
TEST(Generate, NoisyAndCleanTwinsCorrespond) {
  const auto clean = generate(params_for(Shape::kTerrain, 10000, 0));
  const auto noisy = generate(params_for(Shape::kTerrain, 10000, 0.004));
  for (size_t i = 0; i < clean.size(); ++i) {
    double d[3], cross = 0;
    for (int k = 0; k < 3; ++k) d[k] = noisy[i].p[k] - clean[i].p[k];
    cross = std::hypot(d[1] * clean[i].n[2] - d[2] * clean[i].n[1],
                       d[2] * clean[i].n[0] - d[0] * clean[i].n[2],
                       d[0] * clean[i].n[1] - d[1] * clean[i].n[0]);
    ASSERT_LT(cross, 1e-7);
  }
}

// Blur attenuates each bump by exp(-2 pi^2 f^2 W^2): least-squares amplitudes of the
// displacement of the generated points from the plain torus.
TEST(Generate, BlurAttenuatesBumpsAsPredicted) {
  const auto torus = make_shape(Shape::kTorus);
  const auto& bumps = bumpy_torus_bumps();
  for (double blur : {0.0, 0.01}) {
    const auto params = params_for(Shape::kBumpyTorus, 30000, 0, blur);
    const double w = blur * make_shape(Shape::kBumpyTorus)->diagonal();
    const auto pts = generate(params);
    const int m = static_cast<int>(bumps.size());
    Eigen::MatrixXd a(pts.size(), 2 * m);
    Eigen::VectorXd h(pts.size());
    for (size_t i = 0; i < pts.size(); ++i) {
      const Vec3 p = pos(pts[i]);
      // The plain torus's closest point to T + h N is T: distance = h, angles from projection.
      h[i] = torus->closest(p).signed_distance;
      const double theta = std::atan2(p[1], p[0]);
      const double phi = std::atan2(p[2], std::hypot(p[0], p[1]) - kTorusMajor);
      for (int j = 0; j < m; ++j) {
        const double arg = bumps[j].m * theta + bumps[j].n * phi;
        a(i, 2 * j) = std::sin(arg);
        a(i, 2 * j + 1) = std::cos(arg);
      }
    }
    const Eigen::VectorXd c = a.colPivHouseholderQr().solve(h);
    EXPECT_LT((a * c - h).norm() / std::sqrt(double(pts.size())), 1e-9);
    for (int j = 0; j < m; ++j) {
      const double amp = std::hypot(c[2 * j], c[2 * j + 1]);
      const double predicted = blur_attenuation(torus_bump_frequency(bumps[j]), w);
      EXPECT_NEAR(amp / bumps[j].amplitude, predicted, 1e-6) << "bump " << j << " blur " << blur;
      if (blur > 0) {
        EXPECT_LT(predicted, 0.97);  // the blur is strong enough to see
      }
    }
  }
}

// Area-uniform sampling: the sphere's equal-area bands and the torus's phi bands receive their
// area's share (chi-square at the 99.9% level).
TEST(Generate, SamplingIsUniformByArea) {
  const size_t n = 200000;
  {
    const auto pts = generate(params_for(Shape::kSphere, n));
    std::vector<double> counts(10, 0);
    for (const auto& q : pts) counts[std::min(9, int((q.p[2] + 1.0) / 0.2))] += 1;
    double chi2 = 0;
    for (double c : counts) chi2 += (c - n / 10.0) * (c - n / 10.0) / (n / 10.0);
    EXPECT_LT(chi2, 27.9);  // 9 degrees of freedom
  }
  {
    const auto pts = generate(params_for(Shape::kTorus, n));
    const int bands = 12;
    std::vector<double> counts(bands, 0);
    for (const auto& q : pts) {
      double phi = std::atan2(q.p[2], std::hypot(q.p[0], q.p[1]) - kTorusMajor);
      if (phi < 0) phi += 2 * kPi;
      counts[std::min(bands - 1, int(phi / (2 * kPi / bands)))] += 1;
    }
    double chi2 = 0;
    for (int b = 0; b < bands; ++b) {
      const double p0 = b * 2 * kPi / bands, p1 = (b + 1) * 2 * kPi / bands;
      const double share = (kTorusMajor * (p1 - p0) + kTorusMinor * (std::sin(p1) - std::sin(p0))) /
                           (2 * kPi * kTorusMajor);
      chi2 += (counts[b] - n * share) * (counts[b] - n * share) / (n * share);
    }
    EXPECT_LT(chi2, 31.3);  // 11 degrees of freedom
  }
}

// On a height field the xy density of area-uniform samples is proportional to the area
// element 1 / n_z, so weighting each sample by n_z must give a uniform xy distribution.
TEST(Generate, HeightFieldSamplingIsUniformByArea) {
  for (Shape s : {Shape::kTerrain, Shape::kFlatCurved}) {
    const size_t n = 400000;
    const auto pts = generate(params_for(s, n));
    std::vector<double> weighted(16, 0), raw(16, 0);
    double total = 0;
    for (const auto& q : pts) {
      const int cx = std::min(3, int((q.p[0] + 1.0) / 0.5));
      const int cy = std::min(3, int((q.p[1] + 1.0) / 0.5));
      weighted[cx * 4 + cy] += q.n[2];
      raw[cx * 4 + cy] += 1;
      total += q.n[2];
    }
    double worst = 0, raw_spread = 0;
    for (int c = 0; c < 16; ++c) {
      worst = std::max(worst, std::abs(weighted[c] / total * 16 - 1));
      raw_spread = std::max(raw_spread, std::abs(raw[c] / n * 16 - 1));
    }
    EXPECT_LT(worst, 0.025) << shape_name(s);
    // The test can tell: slopes make the raw xy counts differ between cells by more.
    EXPECT_GT(raw_spread, 0.04) << shape_name(s);
  }
}

TEST(Generate, CommentRoundTrips) {
  auto p = params_for(Shape::kFlatCurved, 2000000, 0.0023, 0.0007, 123456789012345ull);
  p.colors = true;
  const std::string line = generator_comment(p);
  EXPECT_EQ(line.rfind("specstream-generate shape=flat-curved points=2000000 noise=0.0023", 0), 0u);
  auto back = parse_generator_comment({"other", line});
  ASSERT_TRUE(back.has_value());
  EXPECT_EQ(*back, p);
  back = parse_generator_comment({"comment " + line});
  ASSERT_TRUE(back.has_value());
  EXPECT_EQ(*back, p);
  EXPECT_FALSE(parse_generator_comment({"specstream-generated-by-someone", "x"}).has_value());
  EXPECT_FALSE(parse_generator_comment({}).has_value());
  EXPECT_THROW(parse_generator_comment({"specstream-generate shape=cube points=3"}), FormatError);
  EXPECT_THROW(parse_generator_comment({"specstream-generate shape=sphere points=x"}), FormatError);
  EXPECT_THROW(parse_generator_comment({"specstream-generate shape=sphere"}), FormatError);
}

TEST(Generate, RejectsBadParameters) {
  EXPECT_THROW(validate(params_for(Shape::kSphere, 0)), UsageError);
  EXPECT_THROW(validate(params_for(Shape::kSphere, 10, -1)), UsageError);
  EXPECT_THROW(validate(params_for(Shape::kSphere, 10, 0, NAN)), UsageError);
  EXPECT_NO_THROW(validate(params_for(Shape::kSphere, 10, 0.01, 0.01)));
  EXPECT_EQ(parse_shape("bumpy-torus"), Shape::kBumpyTorus);
  EXPECT_FALSE(parse_shape("cube").has_value());
}

// The kd-tree's answers equal brute force, including ties (lowest index wins).
TEST(Nearest, MatchesBruteForce) {
  Rng rng(5);
  std::vector<std::array<double, 3>> pts;
  for (int i = 0; i < 3000; ++i) pts.push_back({rng.uniform(), rng.uniform(), rng.uniform() * 0.1});
  // Duplicates and grid coordinates make ties and split-value collisions.
  for (int i = 0; i < 500; ++i) pts.push_back(pts[i * 3]);
  for (int i = 0; i < 500; ++i)
    pts.push_back({std::floor(rng.uniform() * 4) / 4, std::floor(rng.uniform() * 4) / 4, 0});
  const KdTree tree(pts);
  for (int qi = 0; qi < 2000; ++qi) {
    std::array<double, 3> q =
        qi % 4 == 0 ? pts[qi]
                    : std::array<double, 3>{rng.uniform(-0.2, 1.2), rng.uniform(-0.2, 1.2),
                                            rng.uniform(-0.1, 0.2)};
    if (qi % 7 == 0) q = {std::floor(rng.uniform() * 8) / 8, std::floor(rng.uniform() * 8) / 8, 0};
    size_t best = 0;
    double bd = 1e300;
    for (size_t i = 0; i < pts.size(); ++i) {
      const double d = (pts[i][0] - q[0]) * (pts[i][0] - q[0]) +
                       (pts[i][1] - q[1]) * (pts[i][1] - q[1]) +
                       (pts[i][2] - q[2]) * (pts[i][2] - q[2]);
      if (d < bd) {
        bd = d;
        best = i;
      }
    }
    const auto nb = tree.nearest(q);
    ASSERT_EQ(nb.index, best) << qi;
    ASSERT_EQ(nb.dist2, bd);
  }
  EXPECT_EQ(KdTree().nearest({0, 0, 0}).index, SIZE_MAX);
}

// Cloud-to-cloud: a cloud against itself is at distance 0 with 0 angle; a noisy cloud against
// its clean twin is within the noise.
TEST(Measure, CloudToCloud) {
  const auto clean = generate(params_for(Shape::kSphere, 20000));
  const auto noisy = generate(params_for(Shape::kSphere, 20000, 0.002));
  std::vector<std::array<double, 3>> pos_c;
  std::vector<std::array<float, 3>> nrm_c;
  for (const auto& q : clean) {
    pos_c.push_back({q.p[0], q.p[1], q.p[2]});
    nrm_c.push_back({q.n[0], q.n[1], q.n[2]});
  }
  const ReferenceCloud ref(pos_c, nrm_c);
  ErrorAccumulator self;
  accumulate_cloud_to_cloud(ref, clean, true, self);
  EXPECT_EQ(self.result().distance.max, 0.0);
  EXPECT_EQ(self.result().normal.max_deg, 0.0);
  ErrorAccumulator acc;
  accumulate_cloud_to_cloud(ref, noisy, true, acc);
  const auto e = acc.result();
  const double sigma = 0.002 * make_shape(Shape::kSphere)->diagonal();
  EXPECT_EQ(e.distance.count, 20000u);
  EXPECT_GT(e.distance.rms, 0.3 * sigma);
  EXPECT_LT(e.distance.rms, 1.5 * sigma);
  EXPECT_EQ(e.normal.count, 20000u);
}

TEST(Measure, AngleStatistics) {
  ErrorAccumulator acc;
  for (double a : {1.0, 2.0, 3.0, 10.0, 120.0}) acc.add_angle_deg(a);
  const auto e = acc.result();
  EXPECT_NEAR(e.normal.median_deg, 3.0, 0.001);
  EXPECT_NEAR(e.normal.mean_deg, 27.2, 1e-12);
  EXPECT_EQ(e.normal.max_deg, 120.0);
  EXPECT_EQ(e.normal.flipped, 1u);
  const double x[3] = {1, 0, 0}, y[3] = {std::cos(1e-6), std::sin(1e-6), 0};
  EXPECT_NEAR(angle_deg(x, y), 1e-6 * 180 / kPi, 1e-15);
}

// Throughput figure (printed, not asserted: the machine is shared).
TEST(Generate, Throughput) {
  const auto params = params_for(Shape::kBumpyTorus, 1000000, 0.002);
  uint64_t count = 0;
  const auto t0 = std::chrono::steady_clock::now();
  generate(params, [&](std::span<const Point> b) { count += b.size(); });
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  EXPECT_EQ(count, 1000000u);
  std::printf("bumpy-torus generation: %.2f M points/s\n", count / s / 1e6);
}

}  // namespace
}  // namespace specstream::synth
