// `specstream subsample JOB OUT`: out-of-core Fourier subsampling of a laid-out job directory,
// against the known surface, the in-memory driver, and itself under other thread counts and
// memory budgets.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <fstream>
#include <nlohmann/json.hpp>

#include "e2e/e2e_support.hpp"
#include "specstream/synth/surface.hpp"

namespace {

namespace fs = std::filesystem;

nlohmann::json read_json(const fs::path& p) {
  std::ifstream f(p);
  return nlohmann::json::parse(f);
}

struct Distances {
  double rms = 0, max = 0;
};
Distances to_truth(const std::vector<specstream::Point>& pts) {
  const auto torus = specstream::synth::make_shape(specstream::synth::Shape::kBumpyTorus);
  Distances d;
  double se = 0;
  for (const auto& p : pts) {
    const double e = torus->distance({p.p[0], p.p[1], p.p[2]});
    se += e * e;
    d.max = std::max(d.max, e);
  }
  d.rms = pts.empty() ? 0 : std::sqrt(se / double(pts.size()));
  return d;
}

class JobResampler : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new fs::path(e2e::temp_dir("job-subsample"));
    for (const std::string& cmd :
         {"-q generate --shape bumpy-torus --points 200000 --noise 0.0005 --seed 3 --out " +
              path("in.ply"),
          "-q import " + path("in.ply") + " --store " + path("in.store"),
          "-q layout " + path("in.store") + " --job " + path("in.job"),
          "-q subsample " + path("in.ply") + " " + path("mem.ply") +
              " --keep-power 98% --no-measure"}) {
      const auto r = e2e::run(cmd);
      ASSERT_EQ(r.exit_code, 0) << cmd << ": " << r.output;
    }
  }
  static void TearDownTestSuite() {
    fs::remove_all(*dir_);
    delete dir_;
  }
  static std::string path(const char* name) { return (*dir_ / name).string(); }
  static fs::path* dir_;
};
fs::path* JobResampler::dir_ = nullptr;

constexpr double kInput = 200000;
constexpr double kDiagonal = 3.98;  // of the bumpy torus's box (compare prints 3.98127)

TEST_F(JobResampler, KeepPowerSubsamplesNearTheSurfaceLikeTheInMemoryDriver) {
  const auto r = e2e::run("subsample " + path("in.job") + " " + path("kp.ply") +
                          " --keep-power 98% --report " + path("kp.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("out of core"), std::string::npos) << r.output;
  const auto j = read_json(path("kp.json"));
  const auto pts = e2e::read_all(path("kp.ply"));
  const auto mem = e2e::read_all(path("mem.ply"));
  EXPECT_EQ(j["points_in"], 200000);
  EXPECT_EQ(size_t(j["points_out"]), pts.size());
  EXPECT_LT(double(pts.size()), 0.1 * kInput);
  EXPECT_GT(pts.size(), 1000u);
  // The layouts differ (blocks, BSP order), so the counts are close, not equal.
  const double ratio = double(pts.size()) / double(mem.size());
  EXPECT_NEAR(ratio, 1.0, 0.15) << pts.size() << " vs in-memory " << mem.size();
  EXPECT_GE(double(j["signal_power_kept"]), 0.98 - 1e-9);
  const Distances d = to_truth(pts), dm = to_truth(mem);
  std::printf("keep-power 98%%: job %zu points, in-memory %zu (ratio %.3f); to the true surface: "
              "job RMS %.3g max %.3g, in-memory RMS %.3g max %.3g; measured RMS %.3g; "
              "%.2f s, peak private %.1f MiB\n",
              pts.size(), mem.size(), ratio, d.rms, d.max, dm.rms, dm.max,
              double(j["measured_error"]["rms"]), double(j["seconds"]["total"]),
              double(j["peak_private_memory_bytes"]) / (1 << 20));
  // Every sample lies on the band-limited surface: within a few noise widths of the truth
  // on average, and well inside 0.4% of the diagonal everywhere (the in-memory driver's own
  // worst is about 0.23%).
  EXPECT_LT(d.rms, 0.0005 * kDiagonal);
  EXPECT_LT(d.max, 0.004 * kDiagonal);
  EXPECT_LT(d.rms, 1.25 * dm.rms);
  // Normals are unit and orientation is carried from the input.
  size_t bad = 0;
  for (const auto& p : pts)
    bad += std::abs(std::sqrt(p.n[0] * p.n[0] + p.n[1] * p.n[1] + p.n[2] * p.n[2]) - 1) > 1e-3;
  EXPECT_EQ(bad, 0u);
}

TEST_F(JobResampler, ByteIdenticalForAnyThreadCountAndMemoryBudget) {
  struct Run {
    const char* name;
    const char* args;
  };
  const Run runs[] = {{"t1.ply", "--threads 1 "}, {"t2.ply", "--threads 2 "}};
  for (const Run& run : runs) {
    const auto r = e2e::run(std::string("-q ") + run.args + "subsample " + path("in.job") + " " +
                            path(run.name) + " --keep-power 98% --memory 64MiB --no-measure");
    ASSERT_EQ(r.exit_code, 0) << r.output;
  }
  // A 16 MiB budget leaves a 2 MiB surface cache: neighbours' surfaces are evicted and made
  // again, which must not change a byte.
  const Run budgets[] = {{"g1.ply", "1GiB"}, {"m16.ply", "16MiB"}};
  for (const Run& b : budgets) {
    const std::string out = path(b.name);
    const char* m = b.args;
    const auto r = e2e::run("-q --threads 2 subsample " + path("in.job") + " " + out +
                            " --keep-power 98% --no-measure --memory " + m + " --report " +
                            out + ".json");
    ASSERT_EQ(r.exit_code, 0) << r.output;
  }
  const std::string a = e2e::slurp(path("t1.ply"));
  ASSERT_GT(a.size(), 1000u);
  EXPECT_EQ(a, e2e::slurp(path("t2.ply")));
  EXPECT_EQ(a, e2e::slurp(path("g1.ply")));
  EXPECT_EQ(a, e2e::slurp(path("m16.ply")));
  const auto big = read_json(path("g1.ply") + ".json");
  const auto small = read_json(path("m16.ply") + ".json");
  std::printf("surfaces made: 1GiB %d, 16MiB %d (of %d patches); peak private 1GiB %.1f MiB, "
              "16MiB %.1f MiB\n",
              int(big["surfaces_computed"]), int(small["surfaces_computed"]),
              int(small["patches"]), double(big["peak_private_memory_bytes"]) / (1 << 20),
              double(small["peak_private_memory_bytes"]) / (1 << 20));
  EXPECT_GT(int(small["surfaces_computed"]), int(small["patches"]));  // the cache did evict
  EXPECT_GT(int(small["surfaces_computed"]), int(big["surfaces_computed"]));
}

TEST_F(JobResampler, MaxErrorBoundsTheEstimate) {
  const auto r = e2e::run("-q subsample " + path("in.job") + " " + path("me.ply") +
                          " --max-error 0.05% --report " + path("me.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const auto j = read_json(path("me.json"));
  const double bound = double(j["max_error"]);
  EXPECT_NEAR(bound, 0.0005 * double(j["diagonal"]), 1e-12);
  EXPECT_LE(double(j["estimated_error"]["max"]), bound * (1 + 1e-9));
  EXPECT_GT(double(j["estimated_error"]["max"]), 0.0);
  const auto pts = e2e::read_all(path("me.ply"));
  EXPECT_LT(double(pts.size()), kInput);
  const Distances d = to_truth(pts);
  std::printf("max-error 0.05%% (%.4g): %zu points, estimate max %.4g RMS %.4g, measured RMS "
              "%.4g, to the truth RMS %.3g max %.3g\n",
              bound, pts.size(), double(j["estimated_error"]["max"]),
              double(j["estimated_error"]["rms"]), double(j["measured_error"]["rms"]), d.rms,
              d.max);
  EXPECT_LT(d.max, 0.004 * kDiagonal);
  // A tighter bound keeps more points.
  const auto t = e2e::run("-q subsample " + path("in.job") + " " + path("me2.ply") +
                          " --max-error 0.02% --no-measure");
  ASSERT_EQ(t.exit_code, 0) << t.output;
  EXPECT_GT(e2e::read_all(path("me2.ply")).size(), pts.size());
}

TEST_F(JobResampler, TargetPointsSearchesTheBoundByStreamedCounts) {
  const auto r = e2e::run("-q --threads 2 subsample " + path("in.job") + " " + path("tp.ply") +
                          " --target-points 10% --no-measure --memory 32MiB --report " +
                          path("tp.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const auto j = read_json(path("tp.json"));
  const auto pts = e2e::read_all(path("tp.ply"));
  EXPECT_EQ(size_t(j["points_out"]), pts.size());
  EXPECT_NEAR(double(pts.size()), 20000.0, 200.0);  // the in-memory tolerance, 1%
  EXPECT_GE(int(j["count_passes"]), 1);
  EXPECT_LE(int(j["count_passes"]), 6);
  EXPECT_LE(double(j["estimated_error"]["max"]), double(j["max_error"]) * (1 + 1e-9));
  std::printf("target 20000: %zu points, bound %.4g, %d placement passes, search %.2f s\n",
              pts.size(), double(j["max_error"]), int(j["count_passes"]),
              double(j["seconds"]["search"]));
  // The search is as deterministic as the rest.
  const auto o = e2e::run("-q --threads 1 subsample " + path("in.job") + " " + path("tp1.ply") +
                          " --target-points 10% --no-measure");
  ASSERT_EQ(o.exit_code, 0) << o.output;
  EXPECT_EQ(e2e::slurp(path("tp.ply")), e2e::slurp(path("tp1.ply")));
}

TEST_F(JobResampler, FactorResamplesUniformly) {
  const auto r = e2e::run("-q subsample " + path("in.job") + " " + path("f.ply") +
                          " --factor 0.1 --no-measure");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NEAR(double(e2e::read_all(path("f.ply")).size()), 0.1 * kInput, 0.1 * 0.1 * kInput);
}

TEST_F(JobResampler, ClearErrors) {
  // A job whose patch records are missing (a layout or run that never got that far).
  const fs::path broken = *dir_ / "broken.job";
  fs::create_directories(broken);
  fs::copy_file(*dir_ / "in.job" / "layout.json", broken / "layout.json");
  const auto r = e2e::run("subsample " + broken.string() + " " + path("x.ply") +
                          " --keep-power 98%");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("no patch records"), std::string::npos) << r.output;
  EXPECT_FALSE(fs::exists(path("x.ply")));
  // The baselines are in-memory only.
  const auto t = e2e::run("subsample " + path("in.job") + " " + path("x.ply") +
                          " --method voxel --target-points 10%");
  EXPECT_EQ(t.exit_code, 2) << t.output;
  EXPECT_NE(t.output.find("not on a job directory"), std::string::npos) << t.output;
  EXPECT_FALSE(fs::exists(path("x.ply")));
}

}  // namespace
