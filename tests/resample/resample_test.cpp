// Fourier resampling on generated surfaces with known truth: the error estimate, the patterns,
// adaptivity, quality against voxel-grid and random subsampling at equal output count,
// coverage, the requested bound against the truth, target counts, upsampling, determinism.
#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <map>
#include <memory>

#include "specstream/resample/baselines.hpp"
#include "specstream/resample/model_resampler.hpp"
#include "specstream/synth/generate.hpp"
#include "specstream/synth/measure.hpp"
#include "specstream/synth/nearest.hpp"

using namespace specstream;

namespace {

struct Scene {
  synth::GenerateParams params;
  std::vector<Point> points;
  std::unique_ptr<synth::Surface> truth;
  std::unique_ptr<pipeline::SpectralModel> model;
  std::unique_ptr<resample::ModelResampler> resampler;
};

// Scenes are built once per test executable (the layout is the expensive part).
const Scene& scene(synth::Shape shape, uint64_t n, double noise, bool colors = false) {
  static std::map<std::tuple<int, uint64_t, double, bool>, std::unique_ptr<Scene>> cache;
  auto& slot = cache[{int(shape), n, noise, colors}];
  if (!slot) {
    slot = std::make_unique<Scene>();
    slot->params.shape = shape;
    slot->params.points = n;
    slot->params.noise = noise;
    slot->params.colors = colors;
    slot->params.intensity = colors;
    slot->params.seed = 11;
    slot->points = synth::generate(slot->params);
    slot->truth = synth::make_true_surface(slot->params);
    slot->model = std::make_unique<pipeline::SpectralModel>(
        pipeline::SpectralModel::build(slot->points, {}));
    slot->resampler = std::make_unique<resample::ModelResampler>(*slot->model, slot->points);
  }
  return *slot;
}

std::vector<std::array<double, 3>> positions(std::span<const Point> pts) {
  std::vector<std::array<double, 3>> p(pts.size());
  for (size_t i = 0; i < pts.size(); ++i) p[i] = {pts[i].p[0], pts[i].p[1], pts[i].p[2]};
  return p;
}

const char* name(synth::Shape s) { return synth::shape_name(s).data(); }

// Field by field: Point has padding bytes, which no writer stores.
bool same_points(std::span<const Point> a, std::span<const Point> b) {
  if (a.size() != b.size()) return false;
  for (size_t i = 0; i < a.size(); ++i)
    if (std::memcmp(a[i].p, b[i].p, sizeof a[i].p) || std::memcmp(a[i].n, b[i].n, sizeof a[i].n) ||
        std::memcmp(&a[i].intensity, &b[i].intensity, sizeof(float)) ||
        std::memcmp(a[i].rgb, b[i].rgb, 3) || a[i].flags != b[i].flags)
      return false;
  return true;
}

}  // namespace

TEST(Resample, ProfileGivesTheParsevalErrorOfTheBandLimit) {
  const Scene& s = scene(synth::Shape::kBumpyTorus, 150000, 0.002);
  int checked = 0;
  for (uint32_t id = 0; id < s.model->patches().size(); id += 7) {
    const auto& spec = s.model->patches()[id].spectrum;
    const auto profile = resample::profile_spectrum(spec);
    EXPECT_NEAR(profile.signal + profile.energy[0], spectral::parseval_energy(spec),
                1e-6 * spectral::parseval_energy(spec));
    for (int b : {0, 3, int(profile.energy.size()) / 3}) {
      spectral::Spectrum f = spec;
      resample::band_limit(f, profile, b);
      const double exact = spectral::parseval_error(spec, f);
      EXPECT_NEAR(std::sqrt(profile.tail[b]), exact, 1e-4 * exact + 1e-12);
      ++checked;
    }
  }
  EXPECT_GT(checked, 10);
}

TEST(Resample, RateFollowsTheSamplingTheorem) {
  const Scene& s = scene(synth::Shape::kBumpyTorus, 150000, 0.002);
  resample::RateParams rp;
  rp.max_error = 0.001 * s.resampler->diagonal();
  rp.max_interval = 1e9;
  rp.min_interval = 0;
  const auto rates = s.resampler->rates(rp);
  for (uint32_t id = 0; id < rates.size(); ++id) {
    const auto& r = rates[id];
    const auto& prof = s.resampler->profile(id);
    EXPECT_LE(r.error, rp.max_error * (1 + 1e-9));
    if (r.cutoff_bin > 0) {
      EXPECT_NEAR(r.interval, 0.5 / r.cutoff, 1e-12 * r.interval);
      // The cut-off is the lowest that meets the bound.
      EXPECT_GT(std::sqrt(prof.tail[r.cutoff_bin - 1] / prof.nodes), rp.max_error);
    }
  }
}

TEST(Resample, PatternIsATileableProgressivePoissonDiskSet) {
  const auto& p = resample::SamplePattern::standard();
  ASSERT_EQ(p.size(), 1024u);
  resample::SamplePattern again(1024, 0x5eed5a3b1e5ull);
  for (size_t i = 0; i < p.size(); ++i) {
    ASSERT_EQ(p[i][0], again[i][0]);
    ASSERT_EQ(p[i][1], again[i][1]);
  }
  // Every prefix keeps a minimum (toroidal) distance of a good fraction of the densest
  // packing's: random points would fall to ~1/sqrt(n) of it.
  for (size_t n : {4, 16, 64, 256, 1024}) {
    const double hex = std::sqrt(2.0 / (std::sqrt(3.0) * n));
    const double rel = p.min_distance(n) / hex;
    std::printf("[ figure ] pattern prefix %4zu: min distance %.3f of hexagonal packing\n", n, rel);
    EXPECT_GE(rel, 0.55);
  }
}

TEST(Resample, DensityAdaptsToCurvature) {
  const Scene& s = scene(synth::Shape::kFlatCurved, 100000, 0.0);
  resample::ResampleOptions o;
  o.rate.max_error = 0.0001 * s.resampler->diagonal();
  resample::ResampleStats st;
  const auto out = s.resampler->run(o, st);
  // flat for x <= -0.1, curved for x >= 0.2; compare strips away from the transition.
  auto density = [](std::span<const Point> pts, double x0, double x1) {
    size_t n = 0;
    for (const Point& p : pts) n += p.p[0] >= x0 && p.p[0] < x1 && std::abs(p.p[1]) < 0.9;
    return n / ((x1 - x0) * 1.8);
  };
  const double flat = density(out, -0.9, -0.3), curved = density(out, 0.4, 0.9);
  const double flat_in = density(s.points, -0.9, -0.3), curved_in = density(s.points, 0.4, 0.9);
  std::printf("[ figure ] flat-curved at max error 0.01%% of the diagonal: %zu -> %zu points; "
              "density flat %.0f, curved %.0f per unit area (ratio %.1f; input %.0f / %.0f)\n",
              s.points.size(), out.size(), flat, curved, curved / flat, flat_in, curved_in);
  EXPECT_GE(curved, 3 * flat);
  EXPECT_LT(out.size(), s.points.size() / 3);
}

TEST(Resample, BeatsVoxelGridAndRandomAtEqualCount) {
  for (synth::Shape shape : {synth::Shape::kBumpyTorus, synth::Shape::kTerrain}) {
    const Scene& s = scene(shape, 150000, 0.002);
    for (double fraction : {0.10, 0.05}) {
      resample::ResampleOptions o;
      o.target_points = uint64_t(fraction * s.points.size());
      resample::ResampleStats st;
      const auto out = s.resampler->run(o, st);
      const auto vox = resample::voxel_subsample_to_count(s.points, out.size());
      const auto rnd = resample::random_subsample(s.points, out.size(), 5);
      const auto es = synth::measure_against_surface(*s.truth, out, false).distance;
      const auto ev = synth::measure_against_surface(*s.truth, vox, false).distance;
      const auto er = synth::measure_against_surface(*s.truth, rnd, false).distance;
      std::printf("[ figure ] %s noise 0.2%%, %.0f%%: spectral %zu points rms %.5f max %.5f | "
                  "voxel %zu rms %.5f max %.5f | random %zu rms %.5f max %.5f (%u passes)\n",
                  name(shape), 100 * fraction, out.size(), es.rms, es.max, vox.size(), ev.rms,
                  ev.max, rnd.size(), er.rms, er.max, st.count_passes);
      EXPECT_NEAR(double(out.size()), double(o.target_points), 0.02 * o.target_points);
      EXPECT_NEAR(double(vox.size()), double(out.size()), 0.02 * out.size());
      EXPECT_LT(es.rms, 0.8 * ev.rms);
      EXPECT_LT(es.rms, 0.8 * er.rms);
      EXPECT_LT(es.max, ev.max);
      EXPECT_LT(es.max, er.max);
    }
  }
}

TEST(Resample, NoHoles) {
  struct Case {
    synth::Shape shape;
    double noise, max_error, factor;
  };
  // Clean inputs: a noisy input point lies off the smooth output surface by its noise, which
  // is no hole. The cases span coarse adaptive output, dense output and uniform subsampling.
  for (const Case& c : {Case{synth::Shape::kBumpyTorus, 0.0, 0.0002, 0},
                        Case{synth::Shape::kTerrain, 0.0, 0.00002, 0},
                        Case{synth::Shape::kTerrain, 0.0, 0.0005, 0},
                        Case{synth::Shape::kTerrain, 0.0, 0, 0.2}}) {
    const Scene& s = scene(c.shape, 150000, c.noise);
    resample::ResampleOptions o;
    o.rate.max_error = c.max_error * s.resampler->diagonal();
    o.rate.factor = c.factor;
    o.measure = false;
    resample::ResampleStats st;
    const auto out = s.resampler->run(o, st);
    const auto local = s.resampler->local_intervals(s.resampler->rates(o.rate));
    synth::KdTree tree(positions(out));
    size_t far = 0;
    double worst = 0;
    for (size_t i = 0; i < s.points.size(); ++i) {
      const auto nn = tree.nearest({s.points[i].p[0], s.points[i].p[1], s.points[i].p[2]});
      const double rel = std::sqrt(nn.dist2) / local[i];
      worst = std::max(worst, rel);
      far += rel > 2;
    }
    std::printf("[ figure ] %s %s: %zu -> %zu points; farthest input point %.2f local intervals "
                "from an output sample; %zu beyond 2\n",
                name(c.shape), c.factor > 0 ? "factor 0.2" : "error bound", s.points.size(),
                out.size(), worst, far);
    EXPECT_EQ(far, 0u);
  }
}

TEST(Resample, ErrorAgainstTheTruthStaysWithinTheBound) {
  for (synth::Shape shape : {synth::Shape::kBumpyTorus, synth::Shape::kTerrain}) {
    const Scene& s = scene(shape, 150000, 0.0);
    for (double rel : {0.0002, 0.0005, 0.002}) {
      resample::ResampleOptions o;
      o.rate.max_error = rel * s.resampler->diagonal();
      resample::ResampleStats st;
      const auto out = s.resampler->run(o, st);
      const auto e = synth::measure_against_surface(*s.truth, out, false).distance;
      std::printf("[ figure ] %s clean, bound %.2f%% of the diagonal: %zu -> %zu points, "
                  "kept %.4f of the power; truth RMS %.3f x bound (max %.2f x); "
                  "estimate max %.2f x, measured at the input %.2f x\n",
                  name(shape), 100 * rel, s.points.size(), out.size(), st.signal_power_kept,
                  e.rms / o.rate.max_error, e.max / o.rate.max_error,
                  st.estimated_error_max / o.rate.max_error,
                  st.measured_error_rms / o.rate.max_error);
      EXPECT_LE(e.rms, 1.5 * o.rate.max_error);
      EXPECT_LE(st.estimated_error_max, o.rate.max_error * (1 + 1e-9));
      EXPECT_LE(st.measured_error_rms, 1.5 * o.rate.max_error);
    }
  }
}

TEST(Resample, KeepPowerKeepsAtLeastThatFraction) {
  const Scene& s = scene(synth::Shape::kTerrain, 150000, 0.0);
  uint64_t last = 0;
  for (double p : {0.9, 0.98, 0.995}) {
    resample::ResampleOptions o;
    o.rate.keep_power = p;
    o.measure = false;
    resample::ResampleStats st;
    const auto out = s.resampler->run(o, st);
    std::printf("[ figure ] terrain keep %.1f%% of the power: %zu -> %zu points, kept %.4f\n",
                100 * p, s.points.size(), out.size(), st.signal_power_kept);
    EXPECT_GE(st.signal_power_kept, p - 1e-9);
    EXPECT_GE(out.size(), last);
    last = out.size();
  }
}

TEST(Resample, UpsamplingMultipliesTheCount) {
  const Scene& s = scene(synth::Shape::kBumpyTorus, 40000, 0.0, true);
  for (double f : {2.0, 4.0}) {
    resample::ResampleOptions o;
    o.rate.factor = f;
    o.measure = false;
    resample::ResampleStats st;
    const auto out = s.resampler->run(o, st);
    const auto e = synth::measure_against_surface(*s.truth, out, true);
    std::printf("[ figure ] bumpy torus x%.0f: %zu -> %zu points (%.3f x), truth RMS %.5f%% of "
                "the diagonal, normals %.2f deg mean\n",
                f, s.points.size(), out.size(), double(out.size()) / s.points.size(),
                100 * e.distance.rms / s.resampler->diagonal(), e.normal.mean_deg);
    EXPECT_NEAR(double(out.size()) / s.points.size(), f, 0.03 * f);
    EXPECT_LE(e.distance.rms, 0.0005 * s.resampler->diagonal());
    // A handful of samples on strongly bent patch rims get a normal across the surface (known;
    // see docs/subsampling.md).
    EXPECT_LE(e.normal.flipped, out.size() / 10000);
  }
}

TEST(Resample, CarriesColourFromTheNearestInputPoint) {
  const Scene& s = scene(synth::Shape::kBumpyTorus, 40000, 0.0, true);
  resample::ResampleOptions o;
  o.rate.factor = 0.25;
  o.measure = false;
  resample::ResampleStats st;
  const auto out = s.resampler->run(o, st);
  synth::KdTree tree(positions(s.points));
  size_t same = 0;
  for (const Point& q : out) {
    const Point& p = s.points[tree.nearest({q.p[0], q.p[1], q.p[2]}).index];
    same += std::memcmp(p.rgb, q.rgb, 3) == 0 && p.intensity == q.intensity;
  }
  // The nearest in the patch's parameter plane is almost always the nearest in space.
  EXPECT_GE(same, 0.9 * out.size());
}

TEST(Resample, TargetCountIsMetWithFewPlacements) {
  const Scene& s = scene(synth::Shape::kTerrain, 150000, 0.002);
  for (uint64_t target : {3000u, 30000u}) {
    resample::ResampleOptions o;
    o.target_points = target;
    uint32_t passes = 0;
    uint64_t count = 0;
    const double e = s.resampler->find_error_bound(o, &passes, &count);
    std::printf("[ figure ] terrain target %llu: bound %.5f%% of the diagonal, %llu points, "
                "%u placements\n",
                (unsigned long long)target, 100 * e / s.resampler->diagonal(),
                (unsigned long long)count, passes);
    EXPECT_NEAR(double(count), double(target), 0.02 * target);
    EXPECT_LE(passes, 8u);
  }
}

TEST(Resample, ByteIdenticalForOneAndTwoThreads) {
  std::vector<Point> outs[2];
  for (int t : {1, 2}) {
    tbb::global_control limit(tbb::global_control::max_allowed_parallelism, t);
    synth::GenerateParams g;
    g.shape = synth::Shape::kTerrain;
    g.points = 40000;
    g.noise = 0.002;
    g.seed = 4;
    const auto pts = synth::generate(g);
    const auto model = pipeline::SpectralModel::build(pts, {});
    resample::ModelResampler r(model, pts);
    resample::ResampleOptions o;
    o.target_points = 4000;
    resample::ResampleStats st;
    outs[t - 1] = r.run(o, st);
  }
  ASSERT_EQ(outs[0].size(), outs[1].size());
  ASSERT_GT(outs[0].size(), 0u);
  EXPECT_TRUE(same_points(outs[0], outs[1]));
}

TEST(Resample, BaselinesAreDeterministicAndExact) {
  const Scene& s = scene(synth::Shape::kTerrain, 40000, 0.002);
  const auto a = resample::random_subsample(s.points, 1234, 9);
  const auto b = resample::random_subsample(s.points, 1234, 9);
  ASSERT_EQ(a.size(), 1234u);
  EXPECT_TRUE(same_points(a, b));
  double side = 0;
  const auto v = resample::voxel_subsample_to_count(s.points, 4000, 0.005, &side);
  EXPECT_NEAR(double(v.size()), 4000.0, 0.01 * 4000);
  EXPECT_EQ(resample::voxel_subsample(s.points, side).size(), v.size());
}
