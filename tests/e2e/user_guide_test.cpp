// Every example in docs/user-guide.md and docs/tutorial.md runs as written, in order, in one
// directory: the guides are the front door, so a command, option or file name they show must
// exist and work.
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

// Runs the ```sh lines of `doc` in order in `dir` through the shell, as a reader would type
// them: `specstream ...` lines with -q, and `tar ...` lines (unpacking test data) as they are.
// Returns how many ran; stops at the first failure.
int run_examples(const fs::path& doc, const fs::path& dir, size_t at_least) {
  const auto commands = guide_commands(doc);
  EXPECT_GE(commands.size(), at_least) << "no examples found in " << doc;
  int ran = 0;
  for (const std::string& c : commands) {
    std::string line;
    if (c.rfind("specstream ", 0) == 0)
      line = std::string(SPECSTREAM_CLI) + " -q " + c.substr(std::string("specstream ").size());
    else if (c.rfind("tar ", 0) == 0)
      line = c;
    else
      ADD_FAILURE() << "an example that is not a specstream command: " << c;
    if (line.empty()) return ran;
    const std::string cmd = "cd '" + dir.string() + "' && " + line + " 2>&1";
    FILE* p = popen(cmd.c_str(), "r");
    if (!p) {
      ADD_FAILURE() << "popen failed";
      return ran;
    }
    std::string output;
    char buf[4096];
    size_t n;
    while ((n = fread(buf, 1, sizeof buf, p)) > 0) output.append(buf, n);
    const int status = pclose(p);
    if (!(WIFEXITED(status) && WEXITSTATUS(status) == 0)) {
      ADD_FAILURE() << doc.filename() << " example failed:\n  " << c << "\n" << output;
      return ran;
    }
    ++ran;
  }
  return ran;
}

}  // namespace

TEST(UserGuide, EveryExampleRunsAsWritten) {
  const fs::path guide = fs::path(SPECSTREAM_SOURCE_DIR) / "docs" / "user-guide.md";
  const fs::path dir = e2e::temp_dir("guide");
  const int ran = run_examples(guide, dir, 20);
  // The pictures and files the guide refers to were made.
  for (const char* f : {"before-after.png", "patches.png", "spectrum.png", "smooth-run.ply",
                        "run.job/job.json", "noisy.job/patches.rec", "adaptive.ply",
                        "local-editing.png", "edits.ply"})
    EXPECT_TRUE(fs::exists(dir / f)) << f;
  std::printf("%d examples of docs/user-guide.md ran\n", ran);
  fs::remove_all(dir);
}

// The real-scan tutorial, on Debian's libcgal-demo data (skipped where it is not installed).
TEST(Tutorial, EveryExampleRunsAsWritten) {
  if (!fs::exists("/usr/share/doc/libcgal-dev/data.tar.gz"))
    GTEST_SKIP() << "libcgal-demo is not installed";
  const fs::path doc = fs::path(SPECSTREAM_SOURCE_DIR) / "docs" / "tutorial.md";
  const fs::path dir = e2e::temp_dir("tutorial");
  const int ran = run_examples(doc, dir, 15);
  for (const char* f : {"bunny.ply", "bunny-average.png", "bunny-patches.png", "smooth.png",
                        "enhanced.png", "local.png", "density.png", "bunny-subsampled.ply",
                        "bunny-run.ply", "bunny-job-average.png"})
    EXPECT_TRUE(fs::exists(dir / f)) << f;
  std::printf("%d examples of docs/tutorial.md ran\n", ran);
  if (!::testing::Test::HasFailure()) fs::remove_all(dir);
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
