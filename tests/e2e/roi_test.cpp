// Local editing (--roi, FILTER@REGION) end to end, measured against the true surface of a
// generated noisy scan: outside the region the output is the unfiltered reconstruction (within
// the SDA error of the input), inside it the filter does what it does everywhere else, and two
// regions can carry two filters. Both drivers: `filter` in memory and `run` out of core.
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <nlohmann/json.hpp>

#include "e2e/e2e_support.hpp"
#include "specstream/spectral/region.hpp"
#include "specstream/synth/generate.hpp"

using namespace specstream;
namespace fs = std::filesystem;

namespace {

struct Scan {
  fs::path dir;
  std::string file;
  std::vector<Point> input;
  std::unique_ptr<synth::Surface> truth;
};

// 120 k points of a bumpy torus (major radius ~1, tube ~0.4) with noise 0.2% of the diagonal.
const Scan& scan() {
  static Scan s = [] {
    Scan s;
    s.dir = e2e::temp_dir("roi");
    s.file = (s.dir / "in.ply").string();
    auto r = e2e::run("-q generate --shape bumpy-torus --points 120000 --noise 0.002 --seed 4 "
                      "--out " + s.file);
    EXPECT_EQ(r.exit_code, 0) << r.output;
    s.input = e2e::read_all(s.file);
    synth::GenerateParams g;
    g.shape = synth::Shape::kBumpyTorus;
    s.truth = synth::make_true_surface(g);
    return s;
  }();
  return s;
}

double dist(const Point& a, const Point& b) {
  return std::hypot(a.p[0] - b.p[0], a.p[1] - b.p[1], a.p[2] - b.p[2]);
}

struct Rms {
  double sum = 0;
  size_t n = 0;
  void add(double d) { sum += d * d, ++n; }
  double value() const { return n ? std::sqrt(sum / n) : NAN; }
};

double truth_distance(const Point& p) {
  return scan().truth->distance({p.p[0], p.p[1], p.p[2]});
}

std::vector<Point> filter(const std::string& name, const std::string& args) {
  const std::string out = (scan().dir / (name + ".ply")).string();
  auto r = e2e::run("-q filter " + scan().file + " " + out + " " + args);
  EXPECT_EQ(r.exit_code, 0) << args << "\n" << r.output;
  auto pts = e2e::read_all(out);
  EXPECT_EQ(pts.size(), scan().input.size());
  return pts;
}

// The scan's directory goes when the tests are done.
struct RemoveScan : ::testing::Environment {
  void TearDown() override {
    std::error_code ec;
    fs::remove_all(scan().dir, ec);
  }
};
[[maybe_unused]] ::testing::Environment* const kRemoveScan =
    ::testing::AddGlobalTestEnvironment(new RemoveScan);

}  // namespace

// One region: outside equals the identity reconstruction, inside equals the global filter.
TEST(LocalEditing, OutsideUnchangedInsideFiltered) {
  const auto& s = scan();
  const std::string roi = "sphere:1,0,0,0.6";
  const auto id = filter("identity", "--filter identity --report " + (s.dir / "id.json").string());
  const auto all = filter("all", "--filter gaussian:wavelength=8s");
  const auto local = filter("local", "--filter gaussian:wavelength=8s --roi " + roi);
  const spectral::Region region = spectral::parse_region(roi);
  std::ifstream rf(s.dir / "id.json");
  const double sda_rms = nlohmann::json::parse(rf)["sda_rms"].get<double>();

  // Mean movement against the identity run across the boundary, deep inside to outside:
  // it falls off through the edge band, without a step.
  double band_sum[4] = {0, 0, 0, 0};
  size_t band_n[4] = {0, 0, 0, 0};
  double max_outside_change = 0;
  Rms outside_vs_input, inside_local, inside_all, inside_input;
  size_t outside = 0, inside = 0;
  for (size_t i = 0; i < s.input.size(); ++i) {
    const Point& p = s.input[i];
    const double sd = region.signed_distance({p.p[0], p.p[1], p.p[2]});
    const int band = sd < -region.edge ? 0 : sd < -region.edge / 2 ? 1 : sd < 0 ? 2 : 3;
    band_sum[band] += dist(local[i], id[i]);
    ++band_n[band];
    if (sd > 0.03) {  // outside by more than ~2 spacings
      ++outside;
      max_outside_change = std::max(max_outside_change, dist(local[i], id[i]));
      outside_vs_input.add(dist(local[i], p));
    } else if (sd < -region.edge - 0.03) {  // past the edge band
      ++inside;
      inside_local.add(truth_distance(local[i]));
      inside_all.add(truth_distance(all[i]));
      inside_input.add(truth_distance(p));
    }
  }
  ASSERT_GT(outside, 60000u);
  ASSERT_GT(inside, 8000u);
  // Outside: the unfiltered reconstruction, so within the SDA error of the input.
  EXPECT_LT(max_outside_change, 1e-5) << "outside the region the output moved";
  EXPECT_LT(outside_vs_input.value(), 1.1 * sda_rms);
  // Inside: the filter's own effect (as filtering everywhere), far below the input noise.
  EXPECT_LT(inside_local.value(), 0.6 * inside_input.value());
  EXPECT_NEAR(inside_local.value(), inside_all.value(), 0.05 * inside_all.value());
  double mean[4];
  for (int b = 0; b < 4; ++b) mean[b] = band_sum[b] / double(band_n[b]);
  EXPECT_GT(mean[0], mean[1]);
  EXPECT_GT(mean[1], mean[2]);
  EXPECT_GT(mean[2], mean[3]);
  EXPECT_GT(mean[1], 0.3 * mean[0]) << "no gradual transition";
  std::printf("mean movement: inside %.5f, inner half of the edge band %.5f, outer half %.5f, "
              "outside %.5f\n", mean[0], mean[1], mean[2], mean[3]);
  std::printf("outside: max change vs identity %.3g, rms vs input %.5f (SDA rms %.5f); inside: "
              "truth rms input %.5f, roi %.5f, everywhere %.5f\n",
              max_outside_change, outside_vs_input.value(), sda_rms, inside_input.value(),
              inside_local.value(), inside_all.value());
}

// Smooth one region and enhance another in the same run.
TEST(LocalEditing, TwoRegionsTwoFilters) {
  const auto& s = scan();
  const std::string a = "sphere:1,0,0,0.5", b = "sphere:-1,0,0,0.5";
  const auto id = filter("identity2", "--filter identity");
  const auto both = filter("both", "--filter 'gaussian:wavelength=8s@" + a +
                                       "' --filter 'enhance:low=0.15/s,gain=2@" + b + "'");
  const spectral::Region ra = spectral::parse_region(a), rb = spectral::parse_region(b);
  Rms in_a, in_a_input, in_b, in_b_id;
  double max_between = 0;
  for (size_t i = 0; i < s.input.size(); ++i) {
    const Point& p = s.input[i];
    const Eigen::Vector3d x(p.p[0], p.p[1], p.p[2]);
    const double da = ra.signed_distance(x), db = rb.signed_distance(x);
    if (da < -ra.edge - 0.03) {
      in_a.add(truth_distance(both[i]));
      in_a_input.add(truth_distance(p));
    } else if (db < -rb.edge - 0.03) {
      in_b.add(truth_distance(both[i]));
      in_b_id.add(truth_distance(id[i]));
    } else if (da > 0.03 && db > 0.03) {
      max_between = std::max(max_between, dist(both[i], id[i]));
    }
  }
  EXPECT_LT(in_a.value(), 0.6 * in_a_input.value()) << "region A not smoothed";
  EXPECT_GT(in_b.value(), 1.3 * in_b_id.value()) << "region B not enhanced";
  EXPECT_LT(max_between, 1e-5) << "between the regions the output moved";
  std::printf("A: truth rms %.5f -> %.5f; B: %.5f -> %.5f (enhanced); max change outside %.3g\n",
              in_a_input.value(), in_a.value(), in_b_id.value(), in_b.value(), max_between);
}

// The out-of-core driver: the same properties, on a job whose parameters record the region.
TEST(LocalEditing, OutOfCoreRunHonoursTheRegion) {
  const auto& s = scan();
  const std::string roi = "box:0.4,-0.6,-1,1.6,0.6,1";
  auto go = [&](const std::string& name, const std::string& args) {
    const std::string out = (s.dir / (name + ".ply")).string();
    auto r = e2e::run("-q run " + s.file + " " + out + " --job " + (s.dir / (name + ".job")).string() +
                      " " + args);
    EXPECT_EQ(r.exit_code, 0) << r.output;
    return e2e::read_all(out);
  };
  // Many BSP blocks, so patches cross block borders.
  const auto id = go("run-id", "--filter identity --block-points 16384");
  const auto local = go("run-roi", "--filter gaussian:wavelength=8s --block-points 16384 --roi " + roi);
  ASSERT_EQ(id.size(), local.size());
  // The engine writes in its own (BSP) order, the same for both runs of the same input.
  const spectral::Region region = spectral::parse_region(roi);
  double max_outside = 0;
  Rms inside_local, inside_id;
  for (size_t i = 0; i < id.size(); ++i) {
    const double sd = region.signed_distance({id[i].p[0], id[i].p[1], id[i].p[2]});
    if (sd > 0.03) max_outside = std::max(max_outside, dist(local[i], id[i]));
    if (sd < -region.edge - 0.03) {
      inside_local.add(truth_distance(local[i]));
      inside_id.add(truth_distance(id[i]));
    }
  }
  EXPECT_LT(max_outside, 1e-5);
  EXPECT_GT(inside_id.n, 10000u);
  EXPECT_LT(inside_local.value(), 0.7 * inside_id.value());
  std::printf("run: max change outside %.3g; inside truth rms %.5f -> %.5f\n", max_outside,
              inside_id.value(), inside_local.value());
  std::ifstream jf(s.dir / "run-roi.job" / "job.json");
  const std::string job((std::istreambuf_iterator<char>(jf)), std::istreambuf_iterator<char>());
  EXPECT_NE(job.find("@box:0.4,-0.6,-1,1.6,0.6,1,edge=0.15"), std::string::npos) << job;
  // Another region on the same job directory is another job: refused, naming the filters.
  auto r = e2e::run("-q run " + s.file + " " + (s.dir / "run-roi.ply").string() + " --job " +
                    (s.dir / "run-roi.job").string() + " --block-points 16384 --roi sphere:0,0,0,1");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("holds a different job:\n  filters: "), std::string::npos) << r.output;
}
