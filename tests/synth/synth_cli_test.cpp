// End-to-end tests of `specstream generate` and `specstream compare`.
#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>

namespace {

namespace fs = std::filesystem;

struct CliRun {
  int code;
  std::string out;
};

CliRun run(const std::string& args) {
  const std::string cmd = std::string(SPECSTREAM_CLI) + " " + args + " 2>/dev/null";
  FILE* p = popen(cmd.c_str(), "r");
  std::string out;
  char buf[4096];
  size_t n;
  while ((n = fread(buf, 1, sizeof buf, p)) > 0) out.append(buf, n);
  const int status = pclose(p);
  return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, out};
}

std::string slurp(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

class SynthCli : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() / ("specstream-synth-cli-" + std::to_string(getpid()));
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string path(const std::string& name) const { return (dir_ / name).string(); }
  fs::path dir_;
};

TEST_F(SynthCli, GenerateIsDeterministicAndCarriesItsParameters) {
  const std::string args =
      "generate --shape terrain --points 30k --noise 0.003 --colors "
      "--intensity --seed 9 -q --out ";
  ASSERT_EQ(run(args + path("a.ply")).code, 0);
  ASSERT_EQ(run(args + path("b.ply")).code, 0);
  const std::string a = slurp(path("a.ply")), b = slurp(path("b.ply"));
  EXPECT_EQ(a, b);
  EXPECT_NE(a.find("comment specstream-generate shape=terrain points=30000 noise=0.003 blur=0 "
                   "seed=9 colors=1 intensity=1\n"),
            std::string::npos);
  EXPECT_NE(a.find("element vertex 30000\n"), std::string::npos);
  EXPECT_NE(a.find("property uchar red"), std::string::npos);
  // Binary body: header + 30000 records of 3 doubles, 3 float normals, 3 uchar, 1 float.
  const size_t header = a.find("end_header\n") + 11;
  EXPECT_EQ(a.size() - header, 30000u * (24 + 12 + 3 + 4));
  // XYZ output works too, and is the same cloud.
  ASSERT_EQ(run("generate --shape terrain --points 1000 -q --out " + path("c.xyz")).code, 0);
  EXPECT_NE(slurp(path("c.xyz")).find("# specstream-generate shape=terrain"), std::string::npos);
}

TEST_F(SynthCli, CompareMeasuresAgainstTheTruth) {
  ASSERT_EQ(
      run("generate --shape bumpy-torus --points 40k --noise 0.002 -q --out " + path("noisy.ply"))
          .code,
      0);
  ASSERT_EQ(run("generate --shape bumpy-torus --points 40k -q --out " + path("clean.ply")).code, 0);
  // Noisy against clean: the truth comes from A's comment (B's says the same surface).
  CliRun r = run("compare " + path("noisy.ply") + " " + path("clean.ply") + " --json");
  ASSERT_EQ(r.code, 0) << r.out;
  auto j = nlohmann::json::parse(r.out);
  const double diag = j["diagonal"];
  EXPECT_EQ(j["diagonal_source"], "truth");
  EXPECT_NEAR(double(j["truth"]["distance"]["rms"]) / diag, 0.002, 0.002 * 0.03);
  EXPECT_EQ(j["truth"]["params"]["shape"], "bumpy-torus");
  EXPECT_EQ(j["a"]["points"], 40000);
  EXPECT_LT(double(j["truth"]["normal_angle_deg"]["max"]), 1e-3);
  EXPECT_GT(double(j["cloud_to_cloud"]["distance"]["rms"]), 0.0);

  // Clean against noisy: the clean points are on the true surface.
  r = run("compare " + path("clean.ply") + " " + path("noisy.ply") + " --json");
  ASSERT_EQ(r.code, 0);
  j = nlohmann::json::parse(r.out);
  EXPECT_LT(double(j["truth"]["distance"]["max"]), 1e-12);
  // Truth named explicitly, no B.
  r = run("compare " + path("clean.ply") + " --truth " + path("noisy.ply") + " --json");
  ASSERT_EQ(r.code, 0);
  j = nlohmann::json::parse(r.out);
  EXPECT_TRUE(j["cloud_to_cloud"].is_null());
  EXPECT_EQ(j["truth"]["source"], path("noisy.ply"));
  EXPECT_TRUE(j["warnings"].empty());
  // A generated from another surface than B: measured against A's truth, with a warning.
  ASSERT_EQ(run("generate --shape sphere --points 2000 -q --out " + path("sphere.ply")).code, 0);
  r = run("compare " + path("sphere.ply") + " " + path("clean.ply") + " --json");
  ASSERT_EQ(r.code, 0);
  j = nlohmann::json::parse(r.out);
  EXPECT_EQ(j["truth"]["params"]["shape"], "sphere");
  EXPECT_EQ(j["warnings"].size(), 1u);
  // The table names every row.
  r = run("compare " + path("noisy.ply") + " " + path("clean.ply"));
  ASSERT_EQ(r.code, 0);
  EXPECT_NE(r.out.find("A -> true surface"), std::string::npos);
  EXPECT_NE(r.out.find("A -> nearest of B"), std::string::npos);
  EXPECT_NE(r.out.find("A vs exact normals"), std::string::npos);
}

TEST_F(SynthCli, BlurredInputIsMeasuredAgainstBothSurfaces) {
  ASSERT_EQ(
      run("generate --shape terrain --points 20k --blur 0.01 -q --out " + path("blur.ply")).code,
      0);
  const CliRun r = run("compare " + path("blur.ply") + " --truth " + path("blur.ply") + " --json");
  ASSERT_EQ(r.code, 0);
  const auto j = nlohmann::json::parse(r.out);
  EXPECT_LT(double(j["blurred_surface"]["distance"]["max"]), 1e-9);
  EXPECT_GT(double(j["truth"]["distance"]["rms"]), 1e-4);  // blur moved it off the truth
}

TEST_F(SynthCli, ErrorsAndUsage) {
  EXPECT_EQ(run("generate --shape cube --out " + path("x.ply")).code, 2);
  EXPECT_EQ(run("generate --shape sphere --points 12q --out " + path("x.ply")).code, 2);
  EXPECT_EQ(run("generate --shape sphere --noise -1 --out " + path("x.ply")).code, 2);
  EXPECT_FALSE(fs::exists(path("x.ply")));
  EXPECT_EQ(run("compare " + path("missing.ply") + " " + path("missing.ply")).code, 1);
  ASSERT_EQ(run("generate --shape sphere --points 100 -q --out " + path("s.ply")).code, 0);
  EXPECT_EQ(run("compare " + path("s.ply")).code, 2);  // neither B nor --truth
  // A file without a generator comment cannot serve as --truth.
  {
    std::ofstream f(path("plain.xyz"));
    f << "0 0 0\n1 0 0\n";
  }
  EXPECT_EQ(run("compare " + path("s.ply") + " --truth " + path("plain.xyz")).code, 1);
  // Without any truth, only cloud-to-cloud is reported.
  const CliRun r = run("compare " + path("plain.xyz") + " " + path("plain.xyz") + " --json");
  ASSERT_EQ(r.code, 0);
  const auto j = nlohmann::json::parse(r.out);
  EXPECT_TRUE(j["truth"].is_null());
  EXPECT_EQ(double(j["cloud_to_cloud"]["distance"]["max"]), 0.0);
}

}  // namespace
