// The command line as a user runs it: generate, filter, compare; exit codes and messages.
#include <gtest/gtest.h>

#include "e2e_support.hpp"

namespace fs = std::filesystem;

TEST(Cli, GenerateFilterCompareRunsAndDenoises) {
  auto dir = e2e::temp_dir("cli");
  const std::string noisy = (dir / "noisy.ply").string(), out = (dir / "out.ply").string();
  auto g = e2e::run("generate --shape bumpy-torus --points 50000 --noise 0.002 --seed 2 --out " +
                    noisy);
  ASSERT_EQ(g.exit_code, 0) << g.output;
  auto f = e2e::run("filter " + noisy + " " + out + " --filter gaussian --report " +
                    (dir / "r.json").string());
  ASSERT_EQ(f.exit_code, 0) << f.output;
  EXPECT_TRUE(fs::exists(dir / "r.json"));
  auto c = e2e::run("compare " + out + " " + noisy);
  ASSERT_EQ(c.exit_code, 0) << c.output;
  EXPECT_NE(c.output.find("true surface"), std::string::npos) << c.output;
  fs::remove_all(dir);
}

TEST(Cli, FilterRejectsPointsWithoutNormals) {
  auto dir = e2e::temp_dir("cli-nonormal");
  const std::string in = (dir / "p.xyz").string();
  FILE* f = fopen(in.c_str(), "w");
  for (int i = 0; i < 100; ++i) fprintf(f, "%d %d 0\n", i % 10, i / 10);
  fclose(f);
  auto r = e2e::run("filter " + in + " " + (dir / "o.ply").string());
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.output.find("have no normals"), std::string::npos) << r.output;
  EXPECT_FALSE(fs::exists(dir / "o.ply"));
  fs::remove_all(dir);
}

TEST(Cli, BadFilterSpecIsAUsageError) {
  auto r = e2e::run("filter a.ply b.ply --filter 'gaussian:wavelength=banana'");
  EXPECT_EQ(r.exit_code, 2) << r.output;
}

TEST(Cli, EverySubcommandHasHelpWithAnExample) {
  for (const char* sub : {"generate", "import", "info", "filter", "export", "compare"}) {
    auto r = e2e::run(std::string(sub) + " --help");
    EXPECT_EQ(r.exit_code, 0) << sub;
    EXPECT_NE(r.output.find("specstream " + std::string(sub)), std::string::npos)
        << sub << " help has no example:\n" << r.output;
  }
}
