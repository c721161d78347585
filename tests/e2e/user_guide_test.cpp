// Every example in docs/user-guide.md runs as written, in order, in one directory: the guide is
// the front door, so a command, option or file name it shows must exist and work.
#include <gtest/gtest.h>

#include <fstream>
#include <sstream>

#include "e2e_support.hpp"

namespace fs = std::filesystem;

namespace {

// The lines of the ```sh blocks, in order (comment lines and blank lines dropped).
std::vector<std::string> guide_commands(const fs::path& guide) {
  std::ifstream in(guide);
  std::vector<std::string> out;
  std::string line;
  bool in_block = false;
  while (std::getline(in, line)) {
    if (line.rfind("```", 0) == 0) {
      in_block = !in_block && line == "```sh";
      continue;
    }
    if (!in_block || line.empty() || line[0] == '#') continue;
    out.push_back(line);
  }
  return out;
}

}  // namespace

TEST(UserGuide, EveryExampleRunsAsWritten) {
  const fs::path guide = fs::path(SPECSTREAM_SOURCE_DIR) / "docs" / "user-guide.md";
  const auto commands = guide_commands(guide);
  ASSERT_GE(commands.size(), 20u) << "no examples found in " << guide;
  const fs::path dir = e2e::temp_dir("guide");
  int ran = 0;
  for (const std::string& c : commands) {
    ASSERT_EQ(c.rfind("specstream ", 0), 0u) << "an example that is not a specstream command: " << c;
    // Run through the shell from the guide's directory, as a reader would type it.
    const std::string cmd = "cd '" + dir.string() + "' && " + std::string(SPECSTREAM_CLI) +
                            " -q " + c.substr(std::string("specstream ").size()) + " 2>&1";
    FILE* p = popen(cmd.c_str(), "r");
    ASSERT_NE(p, nullptr);
    std::string output;
    char buf[4096];
    size_t n;
    while ((n = fread(buf, 1, sizeof buf, p)) > 0) output.append(buf, n);
    const int status = pclose(p);
    ASSERT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0)
        << "docs/user-guide.md example failed:\n  " << c << "\n" << output;
    ++ran;
  }
  // The pictures and files the guide refers to were made.
  for (const char* f : {"before-after.png", "patches.png", "spectrum.png", "smooth-run.ply",
                        "run.job/job.json", "noisy.job/patches.rec", "adaptive.ply",
                        "local-editing.png", "edits.ply"})
    EXPECT_TRUE(fs::exists(dir / f)) << f;
  std::printf("%d examples of docs/user-guide.md ran\n", ran);
  fs::remove_all(dir);
}

// Off a terminal, progress is whole lines (no carriage returns, no bar); with --quiet a
// successful run prints nothing at all.
TEST(Progress, LineBasedOffATerminalAndSilentWithQuiet) {
  const fs::path dir = e2e::temp_dir("progress");
  const std::string in = (dir / "in.ply").string();
  ASSERT_EQ(e2e::run("-q generate --shape torus --points 60000 --noise 0.001 --seed 3 --out " + in)
                .exit_code,
            0);
  auto loud = e2e::run("run " + in + " " + (dir / "a.ply").string() + " --job " +
                       (dir / "a.job").string());
  ASSERT_EQ(loud.exit_code, 0) << loud.output;
  EXPECT_EQ(loud.output.find('\r'), std::string::npos) << "a terminal bar in a pipe";
  EXPECT_EQ(loud.output.find("\033["), std::string::npos);
  ASSERT_FALSE(loud.output.empty());
  EXPECT_EQ(loud.output.back(), '\n');
  for (const char* phase : {"import: done (", "layout: done (", "records: done (", "filter: done ("})
    EXPECT_NE(loud.output.find(phase), std::string::npos) << phase << "\n" << loud.output;
  auto quiet = e2e::run("-q run " + in + " " + (dir / "b.ply").string() + " --job " +
                        (dir / "b.job").string());
  EXPECT_EQ(quiet.exit_code, 0);
  EXPECT_EQ(quiet.output, "") << "--quiet printed something";
  fs::remove_all(dir);
}
