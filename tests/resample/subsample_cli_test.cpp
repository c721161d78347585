// `specstream subsample` end to end: the modes, the report, the baselines, usage errors.
#include <gtest/gtest.h>

#include <fstream>
#include <nlohmann/json.hpp>

#include "e2e/e2e_support.hpp"

namespace {

nlohmann::json read_json(const std::filesystem::path& p) {
  std::ifstream f(p);
  return nlohmann::json::parse(f);
}

class SubsampleCli : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new std::filesystem::path(e2e::temp_dir("subsample"));
    const auto r = e2e::run("-q generate --shape terrain --points 60000 --noise 0.001 --colors "
                            "--seed 3 --out " + (*dir_ / "in.ply").string());
    ASSERT_EQ(r.exit_code, 0) << r.output;
  }
  static void TearDownTestSuite() {
    std::filesystem::remove_all(*dir_);
    delete dir_;
  }
  static std::string path(const char* name) { return (*dir_ / name).string(); }
  static std::filesystem::path* dir_;
};
std::filesystem::path* SubsampleCli::dir_ = nullptr;

TEST_F(SubsampleCli, TargetPointsWithReport) {
  const auto r = e2e::run("subsample " + path("in.ply") + " " + path("out.ply") +
                          " --target-points 10% --report " + path("r.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("signal power kept"), std::string::npos) << r.output;
  const auto j = read_json(path("r.json"));
  EXPECT_EQ(j["points_in"], 60000);
  EXPECT_NEAR(double(j["points_out"]), 6000.0, 120.0);
  EXPECT_EQ(e2e::read_all(path("out.ply")).size(), size_t(j["points_out"]));
  EXPECT_GT(double(j["signal_power_kept"]), 0.5);
  EXPECT_GT(double(j["estimated_error"]["max"]), 0.0);
  EXPECT_GT(double(j["measured_error"]["rms"]), 0.0);
  // Colour is carried.
  const auto pts = e2e::read_all(path("out.ply"));
  size_t coloured = 0;
  for (const auto& p : pts) coloured += p.rgb[0] || p.rgb[1] || p.rgb[2];
  EXPECT_GT(coloured, pts.size() / 2);
}

TEST_F(SubsampleCli, ErrorBoundRelativeToTheDiagonal) {
  const auto a = e2e::run("-q subsample " + path("in.ply") + " " + path("a.ply") +
                          " --max-error 0.05% --report " + path("a.json"));
  ASSERT_EQ(a.exit_code, 0) << a.output;
  const auto ja = read_json(path("a.json"));
  EXPECT_NEAR(double(ja["max_error"]), 0.0005 * double(ja["diagonal"]), 1e-12);
  EXPECT_LE(double(ja["estimated_error"]["max"]), double(ja["max_error"]) * (1 + 1e-9));
  const auto b = e2e::run("-q subsample " + path("in.ply") + " " + path("b.ply") +
                          " --max-error 0.0005d --report " + path("b.json"));
  ASSERT_EQ(b.exit_code, 0) << b.output;
  EXPECT_EQ(read_json(path("b.json"))["points_out"], ja["points_out"]);
}

TEST_F(SubsampleCli, UpsamplingAndBaselines) {
  const auto up = e2e::run("-q subsample " + path("in.ply") + " " + path("up.ply") +
                           " --factor 2 --no-measure");
  ASSERT_EQ(up.exit_code, 0) << up.output;
  EXPECT_NEAR(double(e2e::read_all(path("up.ply")).size()), 120000.0, 3600.0);
  for (const char* m : {"voxel", "random"}) {
    const auto r = e2e::run(std::string("-q subsample ") + path("in.ply") + " " + path("m.ply") +
                            " --method " + m + " --target-points 5000");
    ASSERT_EQ(r.exit_code, 0) << r.output;
    EXPECT_NEAR(double(e2e::read_all(path("m.ply")).size()), 5000.0, 50.0) << m;
  }
}

TEST_F(SubsampleCli, UsageErrors) {
  for (const char* args : {"--factor 2 --max-error 0.1%", "--target-points 10% --keep-power 98%",
                           "--max-error abc", "--keep-power 150%", "--method voxel",
                           "--method nearest --target-points 10"}) {
    const auto r = e2e::run("subsample " + path("in.ply") + " " + path("x.ply") + " " + args);
    EXPECT_EQ(r.exit_code, 2) << args << ": " << r.output;
  }
  EXPECT_FALSE(std::filesystem::exists(path("x.ply")));
}

}  // namespace
