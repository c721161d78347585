// `specstream verify STORE|JOB|FILE` end to end: a clean store, finished job, killed job and
// point file pass (exit 0); a flipped bit in a store chunk, the patch records, a checkpoint, a
// layout summary or the journal, a torn journal and a truncated PLY are each reported (exit 1)
// naming the damaged file and where in it; bad arguments are usage errors (exit 2). verify
// never changes what it checks.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <csignal>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <nlohmann/json.hpp>

#include "e2e_support.hpp"
#include "specstream/core/error.hpp"

namespace fs = std::filesystem;

namespace {

std::string slurp(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

void spit(const fs::path& p, const std::string& s) {
  std::ofstream out(p, std::ios::binary | std::ios::trunc);
  out << s;
}

void flip_bit(const fs::path& p, uint64_t offset) {
  std::string b = slurp(p);
  ASSERT_LT(offset, b.size()) << p;
  b[offset] = char(b[offset] ^ 0x10);
  spit(p, b);
}

// Every file of a directory tree with its bytes, to prove verify changed nothing.
std::map<std::string, std::string> snapshot(const fs::path& dir) {
  std::map<std::string, std::string> m;
  for (auto& e : fs::recursive_directory_iterator(dir))
    if (e.is_regular_file() && e.path().filename() != "lock")
      m[fs::relative(e.path(), dir).string()] = slurp(e.path());
  return m;
}

// A run killed by the engine's SPECSTREAM_KILL_AT hook; returns the exit status (128 + signal).
int run_killed(const std::string& args, const std::string& kill_at) {
  const pid_t pid = fork();
  if (pid == 0) {
    setenv("SPECSTREAM_KILL_AT", kill_at.c_str(), 1);
    const int fd = open("/dev/null", O_WRONLY);
    dup2(fd, 1);
    dup2(fd, 2);
    execl("/bin/sh", "sh", "-c", (std::string(SPECSTREAM_CLI) + " " + args).c_str(), nullptr);
    _exit(127);
  }
  int status = 0;
  waitpid(pid, &status, 0);
  return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
}

struct Data {
  fs::path dir, input, store, done_job, killed_job;
};

const Data& data() {
  static const Data d = [] {
    Data x;
    x.dir = e2e::temp_dir("verify");
    x.input = x.dir / "in.ply";
    x.store = x.dir / "in.store";
    x.done_job = x.dir / "done.job";
    x.killed_job = x.dir / "killed.job";
    auto g = e2e::run("-q generate --shape bumpy-torus --points 60000 --noise 0.001 --seed 3 --out " +
                      x.input.string());
    EXPECT_EQ(g.exit_code, 0) << g.output;
    auto i = e2e::run("-q import " + x.input.string() + " --store " + x.store.string());
    EXPECT_EQ(i.exit_code, 0) << i.output;
    const std::string common = " --unit-points 8192 --block-points 16384";
    auto r = e2e::run("-q run " + x.input.string() + " " + (x.dir / "done.ply").string() +
                      " --job " + x.done_job.string() + common);
    EXPECT_EQ(r.exit_code, 0) << r.output;
    EXPECT_EQ(run_killed("-q run " + x.input.string() + " " + (x.dir / "killed.ply").string() +
                             " --job " + x.killed_job.string() + common,
                         "filter:25"),
              128 + SIGKILL);
    return x;
  }();
  return d;
}

// The data directory is removed when the test program ends.
struct Cleanup : ::testing::Environment {
  void TearDown() override {
    std::error_code ec;
    // The name e2e::temp_dir("verify") gives.
    fs::remove_all(fs::temp_directory_path() / ("specstream-e2e-verify-" + std::to_string(getpid())),
                   ec);
    if (ec) std::fprintf(stderr, "cleanup: %s\n", ec.message().c_str());
  }
};
[[maybe_unused]] auto* const kCleanup = ::testing::AddGlobalTestEnvironment(new Cleanup);

e2e::CommandResult verify(const fs::path& p, const std::string& extra = "") {
  return e2e::run("verify " + p.string() + extra);
}

// A fresh copy of a job directory to damage.
fs::path copy_of(const fs::path& job, const std::string& name) {
  const fs::path c = job.parent_path() / name;
  fs::remove_all(c);
  fs::copy(job, c, fs::copy_options::recursive);
  return c;
}

fs::path newest_ckpt(const fs::path& job, const std::string& prefix) {
  fs::path best;
  for (auto& e : fs::directory_iterator(job / "ckpt"))
    if (e.path().filename().string().rfind(prefix, 0) == 0 &&
        (best.empty() || e.path().filename() > best.filename()))
      best = e.path();
  return best;
}

}  // namespace

TEST(Verify, CleanStoreJobsAndFilePass) {
  const Data& d = data();
  auto s = verify(d.store);
  EXPECT_EQ(s.exit_code, 0) << s.output;
  EXPECT_NE(s.output.find("points checked"), std::string::npos) << s.output;
  EXPECT_NE(s.output.find("60000 points"), std::string::npos) << s.output;

  const auto before = snapshot(d.done_job);
  auto j = verify(d.done_job);
  EXPECT_EQ(j.exit_code, 0) << j.output;
  EXPECT_NE(j.output.find("filter done"), std::string::npos) << j.output;
  EXPECT_NE(j.output.find("patches.rec belongs to points.store"), std::string::npos) << j.output;
  EXPECT_EQ(j.output.find("DAMAGED"), std::string::npos) << j.output;
  EXPECT_TRUE(snapshot(d.done_job) == before) << "verify changed the job directory";

  // The killed job: unfinished filter phase with its checkpoints and partial output.
  ASSERT_FALSE(newest_ckpt(d.killed_job, "filter-").empty());
  auto k = verify(d.killed_job, " --json");
  EXPECT_EQ(k.exit_code, 0) << k.output;
  const auto report = nlohmann::json::parse(k.output);
  EXPECT_TRUE(report["ok"].get<bool>());
  EXPECT_EQ(report["kind"], "job");
  EXPECT_EQ(report["details"]["state"]["records"], "done");
  const std::string filter_state = report["details"]["state"]["filter"];
  EXPECT_EQ(filter_state.rfind("unit ", 0), 0u) << filter_state;
  EXPECT_GE(report["details"]["checkpoints"]["checked"].get<int>(), 1);
  bool partial_checked = false;
  for (const auto& line : report["checked"])
    partial_checked |= line.get<std::string>().find("killed.ply.partial: the ") == 0;
  EXPECT_TRUE(partial_checked) << k.output;

  auto f = verify(d.input);
  EXPECT_EQ(f.exit_code, 0) << f.output;
  EXPECT_NE(f.output.find("no checksums in this format; parsed 60000 points"), std::string::npos)
      << f.output;
}

TEST(Verify, AFlippedBitIsReportedNamingTheFile) {
  const Data& d = data();
  struct Case {
    const char* name;
    fs::path base;
    std::function<std::string(const fs::path&)> damage;  // returns the name expected in the report
    const char* where;                                    // also expected ("" = no location)
  };
  const std::vector<Case> cases = {
      {"store chunk", d.done_job,
       [](const fs::path& j) {
         flip_bit(j / "points.store" / "points.bin", fs::file_size(j / "points.store" / "points.bin") / 2);
         return "points.store/points.bin";
       },
       "chunk "},
      {"patch record", d.done_job,
       [](const fs::path& j) {
         flip_bit(j / "patches.rec", fs::file_size(j / "patches.rec") / 3);
         return "patches.rec";
       },
       "record "},
      {"checkpoint", d.killed_job,
       [](const fs::path& j) {
         const fs::path p = newest_ckpt(j, "filter-");
         flip_bit(p, fs::file_size(p) / 2);
         return "ckpt/" + p.filename().string();
       },
       "xxh64"},
      {"layout summary", d.done_job,
       [](const fs::path& j) {
         flip_bit(j / "layout" / "summary-000000.bin", 40);
         return "layout/summary-000000.bin";
       },
       "checksum mismatch"},
      {"journal line", d.done_job,
       [](const fs::path& j) {
         const std::string text = slurp(j / "journal.log");
         flip_bit(j / "journal.log", text.find('\n') + 3);  // in line 2
         return "journal.log";
       },
       "line 2,"},
      {"journal torn", d.killed_job,
       [](const fs::path& j) {
         fs::resize_file(j / "journal.log", fs::file_size(j / "journal.log") - 5);
         return "journal.log";
       },
       "torn last line"},
      {"blocks.bin", d.done_job,
       [](const fs::path& j) {
         flip_bit(j / "blocks.bin", fs::file_size(j / "blocks.bin") / 2);
         return "blocks.bin";
       },
       ""},
  };
  for (const Case& c : cases) {
    const fs::path job = copy_of(c.base, "damaged.job");
    const std::string named = c.damage(job);
    auto r = verify(job);
    EXPECT_EQ(r.exit_code, 1) << c.name << "\n" << r.output;
    // One DAMAGED line naming the file (and where in it), then the summary as the error line.
    const size_t at = r.output.find("DAMAGED  " + (job / named).string());
    EXPECT_NE(at, std::string::npos) << c.name << "\n" << r.output;
    if (at != std::string::npos && *c.where) {
      const std::string line = r.output.substr(at, r.output.find('\n', at) - at);
      EXPECT_NE(line.find(c.where), std::string::npos) << c.name << ": " << line;
    }
    EXPECT_NE(r.output.find("specstream: error: " + job.string() + " (job): 1 damaged item found"),
              std::string::npos)
        << c.name << "\n" << r.output;
  }
  // The output's temporary of the killed job (a PLY body: no checksums of its own) against
  // the hash its newest filter checkpoint recorded.
  {
    const fs::path partial = d.dir / "killed.ply.partial";
    ASSERT_TRUE(fs::exists(partial));
    flip_bit(partial, 600);
    auto r = verify(d.killed_job);
    flip_bit(partial, 600);  // undo: the killed job is shared by the tests
    EXPECT_EQ(r.exit_code, 1) << r.output;
    EXPECT_NE(r.output.find("DAMAGED  " + partial.string() + ": the first "), std::string::npos)
        << r.output;
    EXPECT_NE(r.output.find("changed since checkpoint ckpt/filter-"), std::string::npos)
        << r.output;
    EXPECT_NE(r.output.find("a resume starts the filter phase over"), std::string::npos)
        << r.output;
  }

  // The same through --json, and a standalone store.
  const fs::path job = copy_of(d.done_job, "damaged.job");
  flip_bit(job / "patches.rec", fs::file_size(job / "patches.rec") / 2);
  auto r = verify(job, " --json");
  EXPECT_EQ(r.exit_code, 1);
  const std::string json_text = r.output.substr(0, r.output.rfind("specstream: error:"));
  const auto report = nlohmann::json::parse(json_text);
  EXPECT_FALSE(report["ok"].get<bool>());
  ASSERT_EQ(report["damage"].size(), 1u);
  EXPECT_EQ(report["damage"][0]["file"], (job / "patches.rec").string());

  const fs::path store = d.dir / "damaged.store";
  fs::remove_all(store);
  fs::copy(d.store, store, fs::copy_options::recursive);
  flip_bit(store / "points.bin", 1000);
  auto s = verify(store);
  EXPECT_EQ(s.exit_code, 1) << s.output;
  EXPECT_NE(s.output.find("DAMAGED  " + (store / "points.bin").string() + ": at byte offset "),
            std::string::npos)
      << s.output;
  EXPECT_NE(s.output.find("chunk 0 of "), std::string::npos) << s.output;
}

TEST(Verify, TruncatedPlyGivesTheReadersMessage) {
  const Data& d = data();
  const fs::path cut = d.dir / "cut.ply";
  const std::string bytes = slurp(d.input);
  spit(cut, bytes.substr(0, bytes.size() - 1000));
  std::string expected;
  try {
    specstream::io::ReadOptions ro;
    ro.drop_invalid = false;
    auto reader = specstream::io::open_point_reader(cut.string(), ro);
    std::vector<specstream::Point> batch(4096);
    while (reader->read(batch.data(), batch.size())) {
    }
  } catch (const specstream::FormatError& e) {
    expected = e.what();
  }
  ASSERT_FALSE(expected.empty()) << "the reader accepted a truncated PLY";
  auto r = verify(cut);
  EXPECT_EQ(r.exit_code, 1) << r.output;
  // The reader's message (file and byte offset), without the file name said twice.
  const std::string tail = expected.substr(expected.find(cut.string()) + cut.string().size());
  EXPECT_NE(r.output.find("DAMAGED  " + cut.string()), std::string::npos) << r.output;
  EXPECT_NE(r.output.find(tail.substr(tail.find_first_not_of(": "))), std::string::npos)
      << "expected: " << expected << "\n" << r.output;
}

TEST(Verify, BadArgumentsAreUsageErrors) {
  const Data& d = data();
  EXPECT_EQ(verify(d.dir / "no-such-thing").exit_code, 2);
  const fs::path plain = d.dir / "plain-dir";
  fs::create_directories(plain);
  auto r = verify(plain);
  EXPECT_EQ(r.exit_code, 2) << r.output;
  EXPECT_NE(r.output.find("neither a point store"), std::string::npos) << r.output;
  EXPECT_EQ(e2e::run("verify").exit_code, 2);
}
