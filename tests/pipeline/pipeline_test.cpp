// End-to-end properties of the in-memory spectral pipeline on generated surfaces with known
// truth: SDA accuracy, identity, denoising, restoration, seams, layout invariance, determinism.
#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <cmath>
#include <cstring>

#include "specstream/pipeline/spectral_model.hpp"
#include "specstream/synth/generate.hpp"
#include "specstream/synth/measure.hpp"

using namespace specstream;

namespace {

std::vector<Point> make(synth::Shape shape, uint64_t n, double noise, double blur = 0,
                        uint64_t seed = 7) {
  synth::GenerateParams g;
  g.shape = shape;
  g.points = n;
  g.noise = noise;
  g.blur = blur;
  g.seed = seed;
  return synth::generate(g);
}

double rms_to_truth(synth::Shape shape, std::span<const Point> pts) {
  synth::GenerateParams g;
  g.shape = shape;
  auto truth = synth::make_true_surface(g);
  return synth::measure_against_surface(*truth, pts, false).distance.rms;
}

std::vector<Point> run(const pipeline::SpectralModel& model, std::span<const Point> pts,
                       const std::string& filter, pipeline::FilterRunStats* stats_out = nullptr) {
  pipeline::FilterRunStats stats;
  auto out = model.filter(pts, spectral::FilterChain(spectral::parse_filter_chain(filter)), stats);
  if (stats_out) *stats_out = stats;
  return out;
}

// RMS of the displacement from the plain torus (major R, minor r): the bump signal.
double bump_rms(std::span<const Point> pts) {
  double s = 0;
  for (const Point& p : pts) {
    const double rho = std::hypot(p.p[0], p.p[1]);
    const double d = std::hypot(rho - synth::kTorusMajor, p.p[2]) - synth::kTorusMinor;
    s += d * d;
  }
  return std::sqrt(s / pts.size());
}

double diagonal(std::span<const Point> pts) {
  Box3 b;
  for (const Point& p : pts) b.add(p.p);
  return b.diagonal();
}

}  // namespace

TEST(Pipeline, SdaSurfaceIsAccurateOnCleanSurfaces) {
  for (synth::Shape shape : {synth::Shape::kBumpyTorus, synth::Shape::kTerrain}) {
    auto pts = make(shape, 100000, 0.0);
    auto model = pipeline::SpectralModel::build(pts, {});
    const double rel = model.stats().sda_rms / model.stats().diagonal;
    std::printf("[ figure ] %s: SDA RMS at the input points = %.5f%% of the diagonal "
                "(%u patches)\n", std::string(synth::shape_name(shape)).c_str(), 100 * rel,
                model.stats().patches);
    EXPECT_LE(rel, 0.0005);
  }
}

TEST(Pipeline, IdentityKeepsEveryPointWithinSdaError) {
  auto pts = make(synth::Shape::kBumpyTorus, 60000, 0.0);
  auto model = pipeline::SpectralModel::build(pts, {});
  auto out = run(model, pts, "identity");
  ASSERT_EQ(out.size(), pts.size());
  double se = 0;
  for (size_t i = 0; i < pts.size(); ++i) {
    for (int a = 0; a < 3; ++a) ASSERT_TRUE(std::isfinite(out[i].p[a]));
    double d2 = 0;
    for (int a = 0; a < 3; ++a) d2 += (out[i].p[a] - pts[i].p[a]) * (out[i].p[a] - pts[i].p[a]);
    se += d2;
  }
  const double rms = std::sqrt(se / pts.size());
  const double diag = model.stats().diagonal;
  std::printf("[ figure ] identity: RMS displacement %.5f%% of diagonal, SDA RMS %.5f%%\n",
              100 * rms / diag, 100 * model.stats().sda_rms / diag);
  EXPECT_LE(rms, 0.0005 * diag);
  EXPECT_LE(rms, 3.0 * model.stats().sda_rms + 1e-9 * diag);
}

TEST(Pipeline, GaussianDenoisesBumpyTorusAndKeepsBumps) {
  auto clean = make(synth::Shape::kBumpyTorus, 200000, 0.0);
  auto noisy = make(synth::Shape::kBumpyTorus, 200000, 0.002);
  auto model = pipeline::SpectralModel::build(noisy, {});
  pipeline::FilterRunStats stats;
  auto out = run(model, noisy, "gaussian", &stats);
  const double before = rms_to_truth(synth::Shape::kBumpyTorus, noisy);
  const double after = rms_to_truth(synth::Shape::kBumpyTorus, out);
  const double amp_truth = bump_rms(clean), amp_out = bump_rms(out);
  std::printf("[ figure ] denoise: RMS to truth %.3e -> %.3e (%.2fx), bump RMS %.4f vs true "
              "%.4f (%.1f%%), refitted normals %llu\n", before, after, before / after, amp_out,
              amp_truth, 100 * (amp_out / amp_truth - 1),
              static_cast<unsigned long long>(stats.refitted_normals));
  EXPECT_GE(before / after, 3.0);
  EXPECT_NEAR(amp_out / amp_truth, 1.0, 0.10);
}

TEST(Pipeline, OutputIsIdenticalForOneAndTwoThreads) {
  auto pts = make(synth::Shape::kBumpyTorus, 40000, 0.002);
  std::vector<Point> a, b;
  {
    tbb::global_control c(tbb::global_control::max_allowed_parallelism, 1);
    auto model = pipeline::SpectralModel::build(pts, {});
    a = run(model, pts, "gaussian");
  }
  {
    tbb::global_control c(tbb::global_control::max_allowed_parallelism, 2);
    auto model = pipeline::SpectralModel::build(pts, {});
    b = run(model, pts, "gaussian");
  }
  ASSERT_EQ(a.size(), b.size());
  EXPECT_EQ(0, std::memcmp(a.data(), b.data(), a.size() * sizeof(Point)));
}
