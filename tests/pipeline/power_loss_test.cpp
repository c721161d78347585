// Simulated power loss (issue 6, test plan R3). A SIGKILL loses nothing the kernel holds; a
// power failure also loses every write not fsynced and every create / rename / unlink whose
// directory was not fsynced since. core/file_io's test-only model (SPECSTREAM_POWER_LOSS)
// applies exactly that loss at a chosen I/O operation and ends the process. This file checks
// the model itself in-process, then sweeps seeded power losses over a whole `specstream run`
// job in three modes (drop, tear, unrename) and resumes each: the final output must be
// byte-identical to an uninterrupted run's, or the resume must refuse, naming the file and the
// cause. A silently wrong output fails the test.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <random>
#include <sstream>

#include "../e2e/e2e_support.hpp"
#include "specstream/core/file_io.hpp"

namespace fs = std::filesystem;
namespace fio = specstream::fileio;

namespace {

using e2e::kSanitized;
using e2e::slurp;
using e2e::spit;

// A scratch directory; on tmpfs when there is one (fsync costs nothing there, and the model
// does not need a real one: it decides what survives).
fs::path scratch(const std::string& name) {
  fs::path base = fs::temp_directory_path();
  std::error_code ec;
  if (fs::is_directory("/dev/shm", ec) && ::access("/dev/shm", W_OK) == 0) base = "/dev/shm";
  const fs::path d = base / ("specstream-powerloss-" + name + "-" + std::to_string(::getpid()));
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

struct Armed {
  explicit Armed(fio::PowerLossMode mode, uint64_t seed = 0) {
    fio::PowerLossSpec spec;
    spec.mode = mode;
    spec.seed = seed;
    spec.exit = false;
    fio::arm_power_loss(spec);
  }
  ~Armed() { fio::disarm_power_loss(); }
};

}  // namespace

// ---- the model, in-process -----------------------------------------------------------------

// Drop: a file is cut back to its length at its last fsync, and durable bytes overwritten
// since (a header patch) come back; a file fsynced after its last write is untouched; a file
// never fsynced loses everything written to it.
TEST(PowerLossModel, DropRestoresEveryFileToItsDurableBytes) {
  const fs::path d = scratch("drop");
  const std::string x(1000, 'x'), y(700, 'y'), z(300, 'z');
  Armed armed(fio::PowerLossMode::Drop);
  fio::AtomicFile a((d / "a").string(), 1 << 16, (d / "a.partial").string());
  a.write(x.data(), x.size());
  EXPECT_EQ(a.checkpoint(), 1000u);
  a.write(y.data(), y.size());
  a.pwrite("HEAD", 4, 0);  // flushes y, then overwrites 4 durable bytes
  fio::AtomicFile b((d / "b").string(), 1 << 16, (d / "b.partial").string());
  b.write(z.data(), z.size());
  b.checkpoint();
  const int raw = ::open((d / "raw").c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  ASSERT_GE(raw, 0);
  fio::write_all(raw, z.data(), z.size(), (d / "raw").string());
  ::close(raw);
  EXPECT_EQ(fs::file_size(d / "a.partial"), 1700u);
  EXPECT_GE(fio::power_loss_ops(), 7u);
  const std::string what = fio::power_loss_now();
  EXPECT_NE(what.find("drop: 1004 un-fsynced bytes lost in 2 file(s)"), std::string::npos) << what;
  EXPECT_EQ(slurp(d / "a.partial"), x);
  EXPECT_EQ(slurp(d / "b.partial"), z);
  EXPECT_EQ(fs::file_size(d / "raw"), 0u);
  a.abandon();
  b.abandon();
  fs::remove_all(d);
}

// Tear: the one file with an un-fsynced last write keeps it up to a 512-byte boundary inside
// it (or whole, or not at all), chosen by the seed; the bytes before it stay.
TEST(PowerLossModel, TearCutsTheLastWriteAtASectorBoundary) {
  const fs::path d = scratch("tear");
  const std::string x(1000, 'x'), y(3000, 'y');
  std::map<uint64_t, int> cuts;
  for (uint64_t seed = 0; seed < 24; ++seed) {
    Armed armed(fio::PowerLossMode::Tear, seed);
    fio::AtomicFile f((d / "f").string(), 16, (d / "f.partial").string());  // writes go through
    f.write(x.data(), x.size());
    f.checkpoint();
    f.write(y.data(), y.size());
    const std::string what = fio::power_loss_now();
    const std::string got = slurp(d / "f.partial");
    const uint64_t n = got.size();
    EXPECT_TRUE(n == 1000 || n == 4000 || (n % 512 == 0 && n > 1000 && n < 4000))
        << n << " " << what;
    EXPECT_EQ(got, (x + y).substr(0, n));
    EXPECT_NE(what.find("tore '" + (d / "f.partial").string() + "' at byte " + std::to_string(n) +
                        " of its last write [1000, 4000)"),
              std::string::npos)
        << what;
    ++cuts[n];
    f.abandon();
  }
  // 7 possible cuts (1000, 1024, 1536, ..., 3584, 4000): the seed spreads over them.
  EXPECT_GE(cuts.size(), 5u);
  fs::remove_all(d);
}

// Unrename: directory operations not followed by an fsync of their directory are undone,
// newest first; an fsynced directory keeps its operations.
TEST(PowerLossModel, UnrenameUndoesDirectoryOperationsThatWereNotFsynced) {
  const fs::path d = scratch("unrename");
  fs::create_directories(d / "kept");
  spit(d / "kept" / "old", "OLD");
  Armed armed(fio::PowerLossMode::Unrename);
  // Committed: fsync, rename, fsync of the directory: durable.
  {
    fio::AtomicFile f((d / "kept" / "done").string());
    f.write("DONE", 4);
    f.commit();
  }
  // Renamed over a durable file, directory not fsynced: the old file comes back.
  {
    fio::AtomicFile f((d / "kept" / "new").string());
    f.write("NEW", 3);
    f.commit();
  }
  fio::rename_file((d / "kept" / "new").string(), (d / "kept" / "old").string());
  // Created, written and fsynced, but its directory never fsynced: it vanishes.
  fio::fsync_dir(d.string());  // before the create: does not make it durable
  auto g =
      std::make_unique<fio::AtomicFile>((d / "g").string(), 1 << 16, (d / "g.partial").string());
  g->write("G", 1);
  g->pwrite("G", 1, 1);  // flushes
  const int fd = ::open((d / "g.partial").c_str(), O_RDONLY);
  fio::fsync_fd(fd, (d / "g.partial").string());
  ::close(fd);
  const std::string what = fio::power_loss_now();
  EXPECT_NE(what.find("undid 1 create 0 mkdir 1 rename 0 unlink (0 could not be undone)"),
            std::string::npos)
      << what;
  EXPECT_EQ(slurp(d / "kept" / "done"), "DONE");
  EXPECT_EQ(slurp(d / "kept" / "old"), "OLD");
  EXPECT_EQ(slurp(d / "kept" / "new"), "NEW");
  EXPECT_FALSE(fs::exists(d / "g.partial"));
  g->abandon();
  fs::remove_all(d);
}

// ---- the job, end to end -------------------------------------------------------------------
namespace {

// Runs the CLI with extra environment variables; stdout and stderr go to `log`. Exit code, or
// 128 + signal.
int run_cli(const std::vector<std::string>& args, const std::map<std::string, std::string>& env,
            const fs::path& log) {
  const pid_t pid = fork();
  if (pid == 0) {
    for (const auto& [k, v] : env) setenv(k.c_str(), v.c_str(), 1);
    const int fd = open(log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    dup2(fd, 1);
    dup2(fd, 2);
    std::vector<char*> argv;
    std::string cli = SPECSTREAM_CLI;
    argv.push_back(cli.data());
    std::vector<std::string> copy = args;
    for (auto& a : copy) argv.push_back(a.data());
    argv.push_back(nullptr);
    execv(cli.c_str(), argv.data());
    _exit(127);
  }
  int status = 0;
  waitpid(pid, &status, 0);
  return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
}

size_t count_lines(const fs::path& p) {
  const std::string s = slurp(p);
  return size_t(std::count(s.begin(), s.end(), '\n'));
}

}  // namespace

// R3: seeded power losses spread over every I/O operation of a whole job, each in three
// modes, each followed by a resume without the model. Counts printed; 0 silently wrong.
// SPECSTREAM_POWER_LOSS_CRASHES=N overrides the number of crash points (long runs).
TEST(PowerLoss, SeededPowerLossesOverAWholeJobNeverGiveASilentlyWrongOutput) {
  const uint64_t points = kSanitized ? 20000 : 60000;
  int crashes = kSanitized ? 6 : 67;  // 201 losses in Release: the plan's CI size (200)
  if (const char* n = std::getenv("SPECSTREAM_POWER_LOSS_CRASHES"); n && *n) crashes = std::atoi(n);
  const fs::path dir = scratch("job");
  const fs::path input = dir / "in.ply", log = dir / "log.txt";
  ASSERT_EQ(run_cli({"-q", "generate", "--shape", "bumpy-torus", "--points", std::to_string(points),
                     "--noise", "0.001", "--seed", "7", "--out", input.string()},
                    {}, log),
            0)
      << slurp(log);
  // One thread: the I/O operations come in the same order every run, so an operation number
  // names the same moment in every mode. 16 MiB: the BSP is built out of core, through its
  // journaled partition files.
  auto args = [&](const fs::path& out, const fs::path& job, bool quiet = true) {
    std::vector<std::string> a = {
        "--threads", "1",          "run",           input.string(), out.string(),
        "--job",     job.string(), "--unit-points", "8192",         "--block-points",
        "4096",      "--memory",   "16MiB"};
    if (quiet) a.insert(a.begin(), "-q");
    return a;
  };
  const auto t0 = std::chrono::steady_clock::now();
  ASSERT_EQ(run_cli(args(dir / "ref.ply", dir / "ref.job"), {}, log), 0) << slurp(log);
  const std::string ref = slurp(dir / "ref.ply");
  // Count the job's mutating I/O operations (the model armed, nothing lost).
  const fs::path out = dir / "out.ply", job = dir / "out.job", counts = dir / "counts.txt";
  ASSERT_EQ(run_cli(args(out, job), {{"SPECSTREAM_POWER_LOSS", "count:" + counts.string()}}, log),
            0)
      << slurp(log);
  EXPECT_EQ(slurp(out), ref) << "the model in count mode changed the output";
  std::map<std::string, uint64_t> kinds;
  {
    std::istringstream in(slurp(counts));
    std::string k;
    uint64_t n;
    while (in >> k >> n) kinds[k] = n;
  }
  const uint64_t total = kinds["ops"];
  ASSERT_GT(total, 100u) << slurp(counts);
  std::printf("one run: %llu mutating I/O operations:", static_cast<unsigned long long>(total));
  for (const auto& [k, n] : kinds)
    if (k != "ops") std::printf(" %s %llu", k.c_str(), static_cast<unsigned long long>(n));
  std::printf("\n");

  // Crash points: one seeded operation in each of `crashes` equal slices of the run (every
  // operation once when `crashes` is at least the total).
  crashes = int(std::min<uint64_t>(uint64_t(crashes), total));
  std::mt19937_64 rng(20261213);
  std::vector<uint64_t> at;
  for (int i = 0; i < crashes; ++i) {
    const uint64_t lo = 1 + uint64_t(i) * total / uint64_t(crashes);
    const uint64_t hi = std::max(lo, uint64_t(i + 1) * total / uint64_t(crashes));
    at.push_back(std::uniform_int_distribution<uint64_t>(lo, hi)(rng));
  }
  const std::vector<std::string> modes = {"drop", "tear", "unrename"};
  // `drop` and `unrename` are fixed by the operation; `tear` also by its seed (which file is
  // torn, and where). SPECSTREAM_POWER_LOSS_TEARS=R tears each crash point R times with R
  // seeds (the long size: every operation, R = 14, over 10,000 losses). The losses run in
  // rounds: the first has every crash point in all three modes, each later one a tear of every
  // point with a new seed, so a long run stopped early has still covered every point in every
  // mode. SPECSTREAM_POWER_LOSS_SHARD=i/n runs the crash points with index i mod n only (one
  // process per core).
  int tears = 1;
  if (const char* n = std::getenv("SPECSTREAM_POWER_LOSS_TEARS"); n && *n)
    tears = std::max(1, std::atoi(n));
  // SPECSTREAM_POWER_LOSS_FIRST_ROUND=r starts at round r (a long run continued later).
  int first_round = 0;
  if (const char* n = std::getenv("SPECSTREAM_POWER_LOSS_FIRST_ROUND"); n && *n)
    first_round = std::clamp(std::atoi(n), 0, tears);
  int shard = 0, shards = 1;
  if (const char* sh = std::getenv("SPECSTREAM_POWER_LOSS_SHARD"); sh && *sh) {
    ASSERT_EQ(std::sscanf(sh, "%d/%d", &shard, &shards), 2) << sh;
  }
  struct Loss {
    uint64_t op;
    size_t mode;
    uint64_t seed_extra;
  };
  std::vector<Loss> schedule;
  for (int r = first_round; r < tears; ++r)
    for (size_t i = 0; i < at.size(); ++i) {
      if (int(i % size_t(shards)) != shard) continue;
      if (r == 0) schedule.push_back({at[i], 0, 0});
      schedule.push_back({at[i], 1, uint64_t(r) * 1000003u});
      if (r == 0) schedule.push_back({at[i], 2, 0});
    }
  struct Tally {
    int crashed = 0, identical = 0, refused = 0, wrong = 0, not_reached = 0, started_over = 0;
    uint64_t journal_lines_lost = 0;  // against drop at the same operation
    int resumes_losing_lines = 0;
    int found_missing = 0;  // resumes that found a checkpointed file missing and redid it
  };
  std::map<std::string, Tally> tally;
  std::map<std::string, int> hit_kinds;
  std::vector<std::string> refusals, losing;
  std::map<uint64_t, size_t> drop_lines_at;  // journal lines `drop` left at each operation
  size_t done = 0;
  for (const Loss& loss : schedule) {
    if (done++ % 250 == 0 && done > 1) {
      int identical = 0, refused = 0, bad = 0;
      for (const auto& [mode, t] : tally) {
        identical += t.identical;
        refused += t.refused;
        bad += t.wrong + t.not_reached;
      }
      std::printf(
          "  ... %zu of %zu power losses: %d byte-identical, %d refused, %d failed, %.0f s\n",
          done - 1, schedule.size(), identical, refused, bad,
          std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
      std::fflush(stdout);
    }
    const uint64_t op = loss.op;
    {
      const size_t m = loss.mode;
      const std::string& mode = modes[m];
      Tally& t = tally[mode];
      fs::remove(out);
      fs::remove(out.string() + ".partial");
      fs::remove_all(job);
      const std::string spec =
          std::to_string(op) + ":" + mode + ":" + std::to_string(op * 3 + m + loss.seed_extra);
      const int code = run_cli(args(out, job), {{"SPECSTREAM_POWER_LOSS", spec}}, log);
      const std::string crash_log = slurp(log);
      if (code == 0) {
        ++t.not_reached;
        ADD_FAILURE() << spec << ": the run ended before the power loss";
        continue;
      }
      EXPECT_EQ(code, 137) << spec << "\n" << crash_log;
      const std::string tag =
          "simulated power loss before I/O operation " + std::to_string(op) + " (";
      const size_t p = crash_log.find(tag);
      EXPECT_NE(p, std::string::npos) << spec << "\n" << crash_log;
      if (p != std::string::npos && m == 0) {
        const size_t k = p + tag.size();
        ++hit_kinds[crash_log.substr(k, crash_log.find(' ', k) - k)];
      }
      ++t.crashed;
      const size_t lines = fs::exists(job / "journal.log") ? count_lines(job / "journal.log") : 0;
      const size_t drop_lines = drop_lines_at[op];
      if (m == 0) {
        drop_lines_at[op] = lines;
      } else if (lines < drop_lines) {
        t.journal_lines_lost += drop_lines - lines;
        ++t.resumes_losing_lines;
        const size_t e = crash_log.find("simulated power loss");
        losing.push_back(spec + ": " + std::to_string(drop_lines - lines) + " line(s); " +
                         (e == std::string::npos ? std::string("\n") : crash_log.substr(e)));
      }
      // The resume, without the model (and without -q: its notes say what it found).
      const int rc = run_cli(args(out, job, false), {}, log);
      const std::string resume_log = slurp(log);
      if (rc == 0) {
        if (resume_log.find("run (resumed)") == std::string::npos) ++t.started_over;
        if (resume_log.find("is missing") != std::string::npos) ++t.found_missing;
        if (slurp(out) == ref) {
          ++t.identical;
        } else {
          ++t.wrong;
          ADD_FAILURE() << spec << ": the resume succeeded with a different output\n"
                        << crash_log << resume_log;
        }
      } else {
        // A refusal must be one clear error naming a file of the job and the cause.
        const size_t e = resume_log.find("specstream: error: ");
        const bool clear = rc == 1 && e != std::string::npos &&
                           resume_log.find(dir.string(), e) != std::string::npos;
        if (clear) {
          ++t.refused;
          refusals.push_back(spec + ": " + resume_log.substr(e));
        } else {
          ++t.wrong;
          ADD_FAILURE() << spec << ": the resume failed without a clear message (exit " << rc
                        << ")\n"
                        << crash_log << resume_log;
        }
      }
    }
  }
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::printf("crash points by the operation they hit:");
  for (const auto& [k, n] : hit_kinds) std::printf(" %s %d", k.c_str(), n);
  std::printf("\n");
  int all = 0, wrong = 0;
  for (const std::string& mode : modes) {
    const Tally& t = tally[mode];
    std::printf(
        "  %-8s %4d power losses: %3d resumed to byte-identical output (%d of them "
        "started the job over, %d redid a checkpointed file found missing), %d "
        "refused with a clear message, %d silently wrong",
        mode.c_str(), t.crashed, t.identical, t.started_over, t.found_missing, t.refused, t.wrong);
    if (mode != "drop")
      std::printf("; %llu journal lines lost beyond drop's in %d",
                  static_cast<unsigned long long>(t.journal_lines_lost), t.resumes_losing_lines);
    std::printf("\n");
    all += t.crashed;
    wrong += t.wrong + t.not_reached;
  }
  for (const auto& r : refusals) std::printf("  refused: %s", r.c_str());
  // Not a failure (the resume redoes the work) but worth seeing: journaled units a power loss
  // took away beyond what dropping un-fsynced data alone takes (names not yet durable).
  for (const auto& l : losing) std::printf("  journal lines lost: %s", l.c_str());
  std::printf("%d simulated power losses in %.1f s: %d passed, %d failed\n", all, seconds,
              all - wrong, wrong);
  EXPECT_EQ(wrong, 0);
  EXPECT_EQ(all, int(schedule.size()));
  if (!HasFailure()) fs::remove_all(dir);
}
