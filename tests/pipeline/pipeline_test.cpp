// End-to-end properties of the in-memory spectral pipeline on generated surfaces with known
// truth: SDA accuracy, identity, denoising, restoration, seams, layout invariance, determinism.
#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <algorithm>
#include <cmath>
#include <cstring>

#include "specstream/pipeline/patch_stages.hpp"
#include "specstream/pipeline/spectral_model.hpp"
#include "specstream/synth/generate.hpp"
#include "specstream/synth/measure.hpp"
#include "specstream/synth/nearest.hpp"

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

// 200k points: large enough that merging runs in several blocks in parallel.
TEST(Pipeline, OutputIsIdenticalForOneAndTwoThreads) {
  auto pts = make(synth::Shape::kBumpyTorus, 200000, 0.002);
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

TEST(Pipeline, WienerRestoresBlurBetterThanTheBestGaussian) {
  // Bumps blurred by a Gaussian of width 0.05 model units, plus noise; the truth is unblurred.
  const double blur = 0.05;
  synth::GenerateParams g;
  g.shape = synth::Shape::kBumpyTorus;
  g.points = 150000;
  g.noise = 0.0005;
  g.seed = 3;
  const double diag = synth::make_true_surface(g)->diagonal();
  g.blur = blur / diag;
  auto pts = synth::generate(g);
  auto model = pipeline::SpectralModel::build(pts, {});
  const double input = rms_to_truth(g.shape, pts);
  double best_gauss = 1e9;
  std::string best_name;
  for (const char* w : {"1.5s", "2s", "3s", "4s", "6s"}) {
    const double e = rms_to_truth(g.shape, run(model, pts, std::string("gaussian:wavelength=") + w));
    if (e < best_gauss) best_gauss = e, best_name = w;
  }
  const double wiener =
      rms_to_truth(g.shape, run(model, pts, "wiener:blur=" + std::to_string(blur)));
  std::printf("[ figure ] restoration: RMS to unblurred truth: input %.3e, best gaussian (%s) "
              "%.3e, wiener %.3e\n", input, best_name.c_str(), best_gauss, wiener);
  EXPECT_LT(wiener, best_gauss);
}

TEST(Pipeline, NoSeamsAtPatchBorders) {
  auto noisy = make(synth::Shape::kBumpyTorus, 150000, 0.002, 0, 11);
  auto model = pipeline::SpectralModel::build(noisy, {});
  auto out = run(model, noisy, "gaussian");
  // A point is "at a border" when a point of another patch lies within 2 grid cells of it.
  std::vector<std::array<double, 3>> xyz(noisy.size());
  for (size_t i = 0; i < noisy.size(); ++i) xyz[i] = {noisy[i].p[0], noisy[i].p[1], noisy[i].p[2]};
  synth::KdTree tree(xyz);
  const auto& home = model.layout().home_patch;
  synth::GenerateParams g;
  g.shape = synth::Shape::kBumpyTorus;
  auto truth = synth::make_true_surface(g);
  double se_border = 0, se_inner = 0;
  size_t n_border = 0, n_inner = 0;
  for (size_t i = 0; i < noisy.size(); ++i) {
    const auto& patch = model.patches()[home[i]];
    const double cell = std::max(patch.spectrum.du, patch.spectrum.dv);
    // Nearest point of another patch: search the overlap partners' points via the tree by
    // probing points around i; the exact test uses the covering list as candidates.
    bool border = false;
    for (uint32_t c : model.covering(i)) {
      for (uint32_t j : model.layout().patches[c].points) {
        double d2 = 0;
        for (int a = 0; a < 3; ++a) d2 += (xyz[j][a] - xyz[i][a]) * (xyz[j][a] - xyz[i][a]);
        if (d2 < 4 * cell * cell) {
          border = true;
          break;
        }
      }
      if (border) break;
    }
    const double d = truth->distance({out[i].p[0], out[i].p[1], out[i].p[2]});
    (border ? se_border : se_inner) += d * d;
    ++(border ? n_border : n_inner);
  }
  const double rms_border = std::sqrt(se_border / n_border), rms_inner = std::sqrt(se_inner / n_inner);
  std::printf("[ figure ] seams: RMS to truth within 2 cells of a border %.3e (%zu points), "
              "interior %.3e (%zu points), ratio %.3f\n", rms_border, n_border, rms_inner, n_inner,
              rms_border / rms_inner);
  ASSERT_GT(n_border, noisy.size() / 50);
  EXPECT_LE(rms_border, 1.5 * rms_inner);
}

TEST(Pipeline, OutputBarelyDependsOnTheLayout) {
  const double sigma_rel = 0.002;
  auto noisy = make(synth::Shape::kBumpyTorus, 120000, sigma_rel, 0, 5);
  pipeline::SpectralParams a, b;
  b.layout.leaf_min = 12;
  b.layout.leaf_max = 50;
  b.layout.max_patch_points = 1500;
  auto model_a = pipeline::SpectralModel::build(noisy, a);
  auto model_b = pipeline::SpectralModel::build(noisy, b);
  auto out_a = run(model_a, noisy, "gaussian");
  auto out_b = run(model_b, noisy, "gaussian");
  double se = 0;
  std::vector<double> diffs(noisy.size());
  for (size_t i = 0; i < noisy.size(); ++i) {
    // Each output point is its home patch's surface evaluated along that patch's axis, so two
    // layouts put the same point at slightly different places along the same surface. What
    // matters is the distance between the surfaces: the difference along the normal.
    double d = 0;
    for (int k = 0; k < 3; ++k) d += (out_a[i].p[k] - out_b[i].p[k]) * out_b[i].n[k];
    se += d * d;
    diffs[i] = std::abs(d);
  }
  std::sort(diffs.begin(), diffs.end());
  std::printf("[ figure ] layout difference percentiles: 50%% %.2e, 90%% %.2e, 99%% %.2e, max %.2e\n",
              diffs[diffs.size() / 2], diffs[diffs.size() * 9 / 10], diffs[diffs.size() * 99 / 100],
              diffs.back());
  const double rms = std::sqrt(se / noisy.size());
  const double sigma = sigma_rel * diagonal(noisy);
  std::printf("[ figure ] layout invariance: %u vs %u patches, RMS surface difference %.3e = %.2f of "
              "the noise sigma\n", model_a.stats().patches, model_b.stats().patches, rms,
              rms / sigma);
  EXPECT_NE(model_a.stats().patches, model_b.stats().patches);
  EXPECT_LT(rms, 0.15 * sigma);
}

// A patch's overlap takes in the neighbours' points that continue its surface into the overlap
// band, and not those of a parallel sheet of the surface above or below it (the far side of a
// torus' hole under a long arc-shaped patch, the other side of a thin plate) even though they
// lie over the extended box with normals inside the cone.
TEST(Pipeline, OverlapIgnoresAParallelSheet) {
  std::vector<Point> interior, candidates;
  auto point = [](double x, double y, double z) {
    Point p{};
    p.p[0] = x, p.p[1] = y, p.p[2] = z;
    p.n[2] = 1;
    return p;
  };
  for (int j = 0; j < 40; ++j)
    for (int i = 0; i < 40; ++i) interior.push_back(point(i * 0.025, j * 0.025, 0.002 * ((i + j) % 3)));
  // The band around the interior (the patch's own surface, slightly curved) and a sheet 0.6
  // above the whole extended box: 24 spacings up, beyond the 0.1-wide band's rise at the
  // steepest slope the widened cone allows (67.5 degrees: 0.24) plus 4 spacings of noise.
  size_t band = 0;
  for (int j = -4; j < 44; ++j)
    for (int i = -4; i < 44; ++i) {
      if (i < 0 || j < 0 || i >= 40 || j >= 40) {
        const double x = i * 0.025, y = j * 0.025;
        candidates.push_back(point(x, y, 0.05 * (std::max(0.0, -x) + std::max(0.0, x - 0.975))));
        ++band;
      }
      candidates.push_back(point(i * 0.025 + 0.01, j * 0.025 + 0.01, 0.6));
    }
  geom::NormalCone cone;
  cone.axis = Eigen::Vector3d::UnitZ();
  cone.half_angle = 0;
  pipeline::SpectralParams params;
  pipeline::PatchScratch scratch;
  pipeline::PreparedPatch patch;
  sda::HeightGrid grid;
  std::vector<uint32_t> overlap;
  pipeline::fit_patch(interior, cone, candidates, params, scratch, patch, grid, overlap);
  size_t sheet = 0, kept_band = 0;
  for (uint32_t k : overlap) (candidates[k].p[2] > 0.5 ? sheet : kept_band) += 1;
  EXPECT_EQ(sheet, 0u) << "points of the parallel sheet entered the overlap";
  EXPECT_GT(kept_band, band / 4) << "the band's own points were not taken in";
  // And the grid stays on the patch's surface.
  float hmax = 0;
  for (float h : grid.h) hmax = std::max(hmax, std::abs(h));
  EXPECT_LT(hmax, 0.05) << "the SDA grid was pulled towards the sheet";
}
