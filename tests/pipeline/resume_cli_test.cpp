// Crash safety of `specstream run` end to end (issue 6): SIGKILL at random moments of every
// phase, injected I/O failures at every kind of site, damaged journaled files, SIGINT, a
// second process on the same job, and a job directory that belongs to another job. The oracle
// is always the same: the final output is byte-identical to an uninterrupted run's.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>
#include <nlohmann/json.hpp>
#include <random>
#include <thread>

#include "../e2e/e2e_support.hpp"

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

namespace {

using e2e::kSanitized;
using e2e::slurp;


// A child `specstream` with extra environment variables; output goes to `log`.
class Child {
 public:
  Child(const std::vector<std::string>& args, const std::map<std::string, std::string>& env,
        const fs::path& log) {
    pid_ = fork();
    if (pid_ == 0) {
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
  }
  // Exit code, or 128 + signal; waits.
  int wait() {
    int status = 0;
    waitpid(pid_, &status, 0);
    done_ = true;
    return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
  }
  bool running() {
    if (done_) return false;
    int status = 0;
    const pid_t r = waitpid(pid_, &status, WNOHANG);
    if (r == pid_) {
      done_ = true;
      code_ = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
      return false;
    }
    return true;
  }
  int code() const { return code_; }
  void signal(int sig) { kill(pid_, sig); }
  pid_t pid() const { return pid_; }

 private:
  pid_t pid_ = -1;
  bool done_ = false;
  int code_ = -1;
};

struct Trace {
  std::string phase;
  uint64_t items = 0;
};
Trace read_trace(const fs::path& p) {
  Trace t;
  std::istringstream in(slurp(p));
  in >> t.phase >> t.items;
  return t;
}

const std::vector<std::string> kPhases = {"import", "bsp", "layout", "records", "filter"};

struct Fixture {
  fs::path dir;
  fs::path input;
  std::vector<std::string> args(const fs::path& out, const fs::path& job,
                                const std::vector<std::string>& extra = {}) const {
    std::vector<std::string> a = {"-q",  "run",           input.string(), out.string(),
                                  "--job", job.string(), "--unit-points", "65536",
                                  "--block-points", "32768"};
    a.insert(a.end(), extra.begin(), extra.end());
    return a;
  }
};

Fixture make_fixture(const std::string& name, uint64_t points) {
  Fixture f;
  f.dir = e2e::temp_dir(name);
  f.input = f.dir / "in.ply";
  auto g = e2e::run("-q generate --shape bumpy-torus --points " + std::to_string(points) +
                    " --noise 0.001 --seed 7 --out " + f.input.string());
  EXPECT_EQ(g.exit_code, 0) << g.output;
  return f;
}

int run_to_end(const Fixture& f, const fs::path& out, const fs::path& job,
               const std::map<std::string, std::string>& env = {},
               const std::vector<std::string>& extra = {}) {
  Child c(f.args(out, job, extra), env, f.dir / "log.txt");
  return c.wait();
}

}  // namespace

// R1: SIGKILL at seeded random moments inside every phase, each resume killed again, one job
// all along. The final PLY is byte-identical to the uninterrupted run's, and a resume redoes
// at most the unit that was in flight (measured: the items the killed run had finished beyond
// the checkpoint the next run continued from).
TEST(Resume, KilledAtRandomMomentsOfEveryPhaseGivesByteIdenticalOutput) {
  const uint64_t points = kSanitized ? 150000 : 1000000;
  const int kills_per_phase = kSanitized ? 2 : 5;
  Fixture f = make_fixture("kill", points);
  const fs::path ref = f.dir / "ref.ply", ref_job = f.dir / "ref.job";
  const auto t0 = Clock::now();
  ASSERT_EQ(run_to_end(f, ref, ref_job, {}, {"--report", (f.dir / "ref.json").string()}), 0)
      << slurp(f.dir / "log.txt");
  const double ref_seconds = std::chrono::duration<double>(Clock::now() - t0).count();
  const auto report = nlohmann::json::parse(slurp(f.dir / "ref.json"));
  std::map<std::string, double> phase_seconds;
  for (const auto& p : report["phases"]) phase_seconds[p["phase"]] = p["seconds"];
  const double points_per_patch = double(points) / double(report["patches"].get<uint64_t>());

  std::mt19937_64 rng(20261213);
  const fs::path out = f.dir / "out.ply", job = f.dir / "out.job", trace = f.dir / "trace",
                 resume_log = f.dir / "resume.log";
  const std::map<std::string, std::string> env = {{"SPECSTREAM_TRACE", trace.string()},
                                                  {"SPECSTREAM_RESUME_LOG", resume_log.string()}};
  auto phase_index = [](const std::string& p) -> long {
    return std::find(kPhases.begin(), kPhases.end(), p) - kPhases.begin();
  };
  int kills = 0, runs = 0;
  std::map<std::string, int> kills_in;
  std::vector<std::string> lines;
  double max_redo_points = 0;
  Trace pending;  // where the last killed run was
  auto account_redo = [&](size_t log_offset) {
    if (pending.phase.empty()) return;
    const std::string log = slurp(resume_log).substr(log_offset);
    std::istringstream in(log);
    std::string phase;
    uint64_t from = 0;
    while (in >> phase >> from)
      if (phase == pending.phase) {
        double redo = pending.items > from ? double(pending.items - from) : 0.0;
        if (phase == "records" || phase == "filter") redo *= points_per_patch;
        if (phase == "layout") redo *= 32768;
        // (BSP items are points: of a streaming pass, or of an emitted block.)
        max_redo_points = std::max(max_redo_points, redo);
        char line[200];
        std::snprintf(line, sizeof line,
                      "kill %d in %s after item %llu; the resume continued from %llu: redo "
                      "%.0f points",
                      kills, phase.c_str(), static_cast<unsigned long long>(pending.items),
                      static_cast<unsigned long long>(from), redo);
        lines.push_back(line);
        break;
      }
    pending = Trace();
  };
  // The kill points: for each phase, random items of it (sorted).
  struct Target {
    std::string phase;
    uint64_t item = 0;
    double delay = 0;
  };
  std::vector<Target> targets;
  std::map<std::string, uint64_t> totals;
  for (const auto& p : report["phases"]) totals[p["phase"]] = p["items"];
  for (const std::string& phase : kPhases) {
    std::vector<Target> t;
    for (int k = 0; k < kills_per_phase; ++k) {
      Target x;
      x.phase = phase;
      const uint64_t n = phase == "import" ? points : totals[phase];
      x.item = std::uniform_int_distribution<uint64_t>(1, std::max<uint64_t>(1, n - 1))(rng);
      t.push_back(x);
    }
    std::sort(t.begin(), t.end(), [](const Target& a, const Target& b) {
      return a.item < b.item || (a.item == b.item && a.delay < b.delay);
    });
    targets.insert(targets.end(), t.begin(), t.end());
  }
  const auto t_all = Clock::now();
  bool finished = false;
  for (const Target& target : targets) {
    fs::remove(trace);
    const size_t log_offset = fs::exists(resume_log) ? fs::file_size(resume_log) : 0;
    Child c(f.args(out, job), env, f.dir / "log.txt");
    ++runs;
    while (c.running()) {
      const Trace t = read_trace(trace);
      if (!t.phase.empty()) {
        const auto have = phase_index(t.phase), want = phase_index(target.phase);
        if (have > want || (have == want && t.items >= target.item)) break;
      }
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    }
    if (target.delay > 0 && c.running())
      std::this_thread::sleep_for(std::chrono::duration<double>(target.delay));
    if (!c.running()) {
      finished = true;
      ASSERT_EQ(c.code(), 0) << slurp(f.dir / "log.txt");
      account_redo(log_offset);
      break;
    }
    c.signal(SIGKILL);
    ASSERT_EQ(c.wait(), 128 + SIGKILL);
    account_redo(log_offset);
    pending = read_trace(trace);
    ++kills;
    ++kills_in[pending.phase.empty() ? "start" : pending.phase];
  }
  if (!finished) {
    const size_t log_offset = fs::exists(resume_log) ? fs::file_size(resume_log) : 0;
    ASSERT_EQ(run_to_end(f, out, job, env), 0) << slurp(f.dir / "log.txt");
    ++runs;
    account_redo(log_offset);
  }
  const double all_seconds = std::chrono::duration<double>(Clock::now() - t_all).count();
  for (const auto& l : lines) std::printf("  %s\n", l.c_str());
  std::printf("%d kills (", kills);
  for (const auto& [p, n] : kills_in) std::printf(" %s %d", p.c_str(), n);
  std::printf(" ), %d runs in %.1f s against %.1f s uninterrupted; largest redo %.0f points "
              "(unit: 65536 points)\n",
              runs, all_seconds, ref_seconds, max_redo_points);
  EXPECT_EQ(slurp(out), slurp(ref)) << "the resumed output differs";
  EXPECT_GE(kills, kSanitized ? 8 : 20);
  for (const auto& p : kPhases) EXPECT_GE(kills_in[p], 1) << "no kill landed in " << p;
  // The killed run's finished-but-not-journaled work: at most one unit (plus a batch or a
  // patch of rounding).
  EXPECT_LE(max_redo_points, 2.0 * 65536);
}

// R4: the Nth open / read / write / fsync / rename of a whole run fails (EIO, or
// ENOSPC for writes), for N = 1, 2, ... over every such call of a small job (sampled for the
// kinds with thousands of calls). Each failure is one clear error naming the file and the
// operation, exit code 1; a resume without the fault then completes byte-identically.
// R4: every fsync and rename call failed in turn, open / write / read at N = 1..16 and then
// growing by half, one-shot and persistent, EIO / ENOSPC / EDQUOT; then EINTR and short
// transfers, which must change nothing. SPECSTREAM_FAULT_LONG=1 runs the plan's long size (a
// 200,000 point job) with the same schedule.
TEST(Resume, EveryInjectedIoFailureIsAClearErrorAndTheResumeCompletesIdentically) {
  const bool long_size = std::getenv("SPECSTREAM_FAULT_LONG") != nullptr;
  Fixture f = make_fixture("faults", long_size ? 200000 : 12000);
  const std::vector<std::string> small = {"--unit-points", "8192", "--block-points", "4096"};
  auto args = [&](const fs::path& out, const fs::path& job) {
    auto a = f.args(out, job);
    a.resize(a.size() - 4);  // drop the default unit / block sizes
    a.insert(a.end(), small.begin(), small.end());
    return a;
  };
  const fs::path ref = f.dir / "ref.ply";
  {
    Child c(args(ref, f.dir / "ref.job"), {}, f.dir / "log.txt");
    ASSERT_EQ(c.wait(), 0) << slurp(f.dir / "log.txt");
  }
  const std::string ref_bytes = slurp(ref);
  struct Kind {
    const char* op;
    const char* err;
    uint64_t step_growth;  // 0: every N; else N grows geometrically past 16
  };
  const std::vector<Kind> kinds = {{"fsync", "EIO", 0},
                                   {"rename", "EIO", 0},
                                   {"open", "EIO", 1},
                                   {"write", "ENOSPC", 1},
                                   {"read", "EIO", 1},
                                   {"write", "EDQUOT", 1},
                                   {"write", "ENOSPC:persistent", 1},
                                   {"fsync", "EIO:persistent", 1},
                                   {"read", "EIO:persistent", 1}};
  const fs::path out = f.dir / "out.ply", job = f.dir / "out.job";
  // How many calls of each op one uninterrupted job makes: each sweep goes through all of them
  // (a failure some caller tolerates, as a checkpoint it cannot read, is not the end of it).
  std::map<std::string, uint64_t> calls;
  {
    const fs::path counts = f.dir / "counts.txt";
    fs::remove(out);
    fs::remove_all(job);
    Child c(args(out, job), {{"SPECSTREAM_FAULT_COUNTS", counts.string()}}, f.dir / "log.txt");
    ASSERT_EQ(c.wait(), 0) << slurp(f.dir / "log.txt");
    ASSERT_EQ(slurp(out), ref_bytes);
    std::istringstream in(slurp(counts));
    std::string op;
    uint64_t n = 0;
    while (in >> op >> n) calls[op] = n;
    std::printf("one job makes:");
    for (const auto& [o, n2] : calls) std::printf(" %s %llu", o.c_str(), (unsigned long long)n2);
    std::printf(" calls\n");
    ASSERT_GT(calls["write"], 0u);
  }
  int tolerated = 0;
  int failures = 0, survived = 0;
  for (const Kind& k : kinds) {
    int failed_here = 0;
    uint64_t n = 1;
    for (; n <= calls[k.op];
         n = (k.step_growth && n >= (kSanitized ? 4u : 16u)) ? n + n / 2
                                                             : n + (kSanitized ? 3 : 1)) {
      fs::remove(out);
      fs::remove_all(job);
      Child c(args(out, job), {{"SPECSTREAM_FAULT", std::string(k.op) + ":" + std::to_string(n) +
                                                       ":" + k.err}},
              f.dir / "log.txt");
      const int code = c.wait();
      const std::string log = slurp(f.dir / "log.txt");
      if (code == 0) {
        // A caller tolerated the failure (a checkpoint or a size guess it could not read is
        // made again or estimated): the output must still be the uninterrupted one.
        EXPECT_EQ(slurp(out), ref_bytes) << k.op << ":" << n << ":" << k.err;
        ++tolerated;
        continue;
      }
      ++failures;
      ++failed_here;
      EXPECT_EQ(code, 1) << k.op << ":" << n << "\n" << log;
      EXPECT_NE(log.find("specstream: error: "), std::string::npos) << log;
      // The message names the operation and a path.
      const bool names_op = log.find(k.op) != std::string::npos ||
                            (std::string(k.op) == "open" && log.find("create") != std::string::npos);
      EXPECT_TRUE(names_op) << k.op << ":" << n << "\n" << log;
      EXPECT_NE(log.find(f.dir.string()), std::string::npos) << k.op << ":" << n << "\n" << log;
      // Nothing partial under the final name (a failure after the rename, e.g. the fsync of
      // the directory, leaves the complete file).
      if (fs::exists(out)) {
        EXPECT_EQ(slurp(out), ref_bytes) << "partial " << out;
      }
      // Resume without the fault.
      Child r(args(out, job), {}, f.dir / "log.txt");
      const int rc = r.wait();
      EXPECT_EQ(rc, 0) << k.op << ":" << n << "\n" << slurp(f.dir / "log.txt");
      if (rc == 0 && slurp(out) == ref_bytes) {
        ++survived;
      } else {
        ADD_FAILURE() << "resume after " << k.op << ":" << n << " differs";
      }
    }
    std::printf("  %-8s %-18s %3d injected failures, each resumed\n", k.op, k.err,
                failed_here);
    EXPECT_GT(failed_here, 0) << "no " << k.op << " call was ever failed";
  }
  std::printf("%d injected I/O failures: %d resumed to byte-identical output; %d more were "
              "tolerated by their caller, with byte-identical output\n",
              failures, survived, tolerated);
  EXPECT_EQ(survived, failures);

  // Transient faults: an interrupted call (EINTR) is retried and a short transfer continued,
  // so the job succeeds at every N with the uninterrupted bytes and nothing to resume.
  const std::vector<std::pair<const char*, const char*>> transient = {
      {"write", "EINTR"}, {"write", "short"}, {"write", "short:persistent"},
      {"read", "EINTR"},  {"read", "short"},  {"read", "short:persistent"}};
  int transient_runs = 0, transient_ok = 0;
  for (const auto& [op, err] : transient) {
    ASSERT_GT(calls[op], 1u) << op;
    int here = 0;
    for (uint64_t n = 1; n <= calls[op];
         n = n >= (kSanitized ? 4u : 16u) ? n + n / 2 : n + (kSanitized ? 3 : 1)) {
      fs::remove(out);
      fs::remove_all(job);
      Child c(args(out, job), {{"SPECSTREAM_FAULT", std::string(op) + ":" + std::to_string(n) +
                                                       ":" + err}},
              f.dir / "log.txt");
      const int code = c.wait();
      ++transient_runs;
      ++here;
      EXPECT_EQ(code, 0) << op << ":" << n << ":" << err << "\n" << slurp(f.dir / "log.txt");
      if (code == 0 && slurp(out) == ref_bytes) {
        ++transient_ok;
      } else {
        ADD_FAILURE() << op << ":" << n << ":" << err << " changed the output";
      }
    }
    std::printf("  %-8s %-18s %3d runs, each byte-identical\n", op, err, here);
  }
  std::printf("%d runs with EINTR or short transfers injected: %d byte-identical, 0 resumed\n",
              transient_runs, transient_ok);
  EXPECT_EQ(transient_ok, transient_runs);
}

namespace {

using e2e::spit;

void flip_bit(const fs::path& p, uint64_t offset) {
  std::string b = slurp(p);
  ASSERT_LT(offset, b.size()) << p;
  b[offset] = char(b[offset] ^ 0x10);
  spit(p, b);
}

}  // namespace

// Corruption: a flipped bit or a truncation in a journaled file (a checkpoint, a finished
// phase's store or record file, the journal itself) is found on resume; the damaged unit or
// phase is redone and the output is still byte-identical.
TEST(Resume, DamageToJournaledFilesIsDetectedAndRedone) {
  Fixture f = make_fixture("damage", 120000);
  const fs::path ref = f.dir / "ref.ply";
  ASSERT_EQ(run_to_end(f, ref, f.dir / "ref.job"), 0) << slurp(f.dir / "log.txt");
  const std::string ref_bytes = slurp(ref);
  const fs::path out = f.dir / "out.ply", job = f.dir / "out.job";
  struct Case {
    const char* name;
    const char* kill_at;
    std::function<void()> damage;
    const char* note;  // expected in the resumed run's output
  };
  auto newest = [&](const std::string& prefix) {
    fs::path best;
    for (auto& e : fs::directory_iterator(job / "ckpt"))
      if (e.path().filename().string().rfind(prefix, 0) == 0 &&
          (best.empty() || e.path().filename() > best.filename()))
        best = e.path();
    return best;
  };
  const std::vector<Case> cases = {
      {"checkpoint bit", "records:30", [&] { flip_bit(newest("records-"), 20); },
       "is missing or damaged"},
      {"checkpoint truncated", "filter:30",
       [&] {
         const auto p = newest("filter-");
         fs::resize_file(p, fs::file_size(p) / 2);
       },
       "is missing or damaged"},
      {"store chunk of an unfinished phase", "filter:20",
       [&] { flip_bit(job / "points.store" / "points.bin", 100); },
       "points.store is damaged; the layout is made again"},
      {"records of a finished phase", "filter:20",
       [&] {
         const auto p = job / "patches.rec";
         flip_bit(p, fs::file_size(p) / 2);
       },
       "patches.rec is damaged"},
      {"partial output", "filter:30",
       [&] { flip_bit(fs::path(out.string() + ".partial"), 600); },
       "cannot continue from unit"},
      {"journal tail torn", "records:30",
       [&] {
         const auto p = job / "journal.log";
         fs::resize_file(p, fs::file_size(p) - 5);
       },
       "journal: a torn or damaged tail"},
  };
  int detected = 0;
  for (const Case& c : cases) {
    fs::remove(out);
    fs::remove_all(job);
    fs::remove(out.string() + ".partial");
    ASSERT_EQ(run_to_end(f, out, job, {{"SPECSTREAM_KILL_AT", c.kill_at}}), 128 + SIGKILL)
        << c.name;
    c.damage();
    auto loud = f.args(out, job);
    loud.erase(loud.begin());  // without -q: the notes of the resume are the evidence
    Child r(loud, {}, f.dir / "log.txt");
    ASSERT_EQ(r.wait(), 0) << c.name << "\n" << slurp(f.dir / "log.txt");
    const std::string log = slurp(f.dir / "log.txt");
    if (*c.note) {
      EXPECT_NE(log.find(c.note), std::string::npos) << c.name << "\n" << log;
      if (log.find(c.note) != std::string::npos) ++detected;
    }
    // The partial output (a PLY body, no checksums of its own) is checked against the hash
    // its writer's checkpoint recorded: the flipped bit is found and the filtering redone.
    EXPECT_EQ(slurp(out), ref_bytes) << c.name;
  }
  std::printf("%d of %zu kinds of damage detected on resume, each redone to identical output\n",
              detected, cases.size());
}

// A job directory made for another job is refused with what differs; --force starts over;
// --resume needs a job; a finished job is not redone.
TEST(Resume, RefusesAnotherJobsDirectoryAndSaysWhatDiffers) {
  Fixture f = make_fixture("refuse", 20000);
  const fs::path out = f.dir / "out.ply", job = f.dir / "out.job";
  const std::string base = " run " + f.input.string() + " " + out.string() + " --job " +
                           job.string();
  auto r = e2e::run("-q" + base + " --resume");
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.output.find("nothing to resume: " + job.string() + " holds no job"),
            std::string::npos)
      << r.output;
  ASSERT_EQ(e2e::run("-q" + base).exit_code, 0);
  const std::string first = slurp(out);
  r = e2e::run(base);
  EXPECT_EQ(r.exit_code, 0);
  EXPECT_NE(r.output.find("is already complete"), std::string::npos) << r.output;
  r = e2e::run("-q" + base + " --filter lowpass --kappa 1.5");
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.output.find("specstream: error: job directory " + job.string() +
                          " holds a different job:\n"),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find("  filters: [\"gaussian\"] in the job, [\"lowpass\"] now\n"),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find("  layout.kappa: 1.0 in the job, 1.5 now\n"), std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find("add --force to discard it and start over"), std::string::npos);
  EXPECT_EQ(slurp(out), first) << "a refused run must not touch the output";
  // The input changed under the job.
  std::string in = slurp(f.input);
  in[in.size() - 10] = in[in.size() - 10] == '1' ? '2' : '1';
  spit(f.input.string() + ".changed", in);
  fs::rename(f.input.string() + ".changed", f.input);
  r = e2e::run("-q" + base);
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.output.find("  input.hash: "), std::string::npos) << r.output;
  r = e2e::run("-q" + base + " --force");
  EXPECT_EQ(r.exit_code, 0) << r.output;
  EXPECT_EQ(e2e::run("-q" + base + " --resume --force").exit_code, 2);
  // A directory that is not a job is never cleared.
  fs::create_directories(f.dir / "precious");
  spit(f.dir / "precious" / "thesis.tex", "x");
  r = e2e::run("-q run " + f.input.string() + " " + out.string() + " --job " +
               (f.dir / "precious").string());
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_TRUE(fs::exists(f.dir / "precious" / "thesis.tex"));
}

// A killed process leaves its AtomicFile temporaries ("<name>.tmp.<pid>") wherever it was
// writing: the checkpoints in ckpt/, the layout summaries, store manifests. The next run (it
// holds the job lock, so no live process owns them) removes them everywhere in the job
// directory, says so, and the output is still the uninterrupted run's.
TEST(Resume, StaleTemporariesAnywhereInTheJobAreRemoved) {
  Fixture f = make_fixture("stale", 80000);
  const fs::path ref = f.dir / "ref.ply", out = f.dir / "out.ply", job = f.dir / "out.job";
  ASSERT_EQ(run_to_end(f, ref, f.dir / "ref.job"), 0);
  ASSERT_EQ(run_to_end(f, out, job, {{"SPECSTREAM_KILL_AT", "layout:1"}}), 128 + SIGKILL);
  const std::vector<fs::path> stale = {job / "ckpt" / "layout-000000.bin.tmp.4242",
                                       job / "layout" / "summary-000001.bin.tmp.4242",
                                       job / "input.store" / "manifest.tmp.4243",
                                       job / "job.json.tmp.4244"};
  for (const auto& p : stale) {
    ASSERT_TRUE(fs::is_directory(p.parent_path())) << p;
    spit(p, "half a checkpoint");
  }
  std::vector<std::string> loud = f.args(out, job);
  loud.erase(loud.begin());  // without -q: the note is the evidence
  Child c(loud, {}, f.dir / "resume.txt");
  ASSERT_EQ(c.wait(), 0) << slurp(f.dir / "resume.txt");
  for (const auto& p : stale) EXPECT_FALSE(fs::exists(p)) << p;
  EXPECT_NE(slurp(f.dir / "resume.txt").find("removed 4 temporary file(s) a killed run left"),
            std::string::npos)
      << slurp(f.dir / "resume.txt");
  EXPECT_EQ(slurp(out), slurp(ref));
}

// R13 / R14: SIGINT / SIGTERM end a run within 2 s with exit 130 / 143 after journaling; the resume is
// identical. A second process on a job that is in use is refused with the holder's pid.
TEST(Resume, SigintStopsCleanlyAndASecondProcessIsRefused) {
  Fixture f = make_fixture("sigint", 400000);
  const fs::path ref = f.dir / "ref.ply";
  ASSERT_EQ(run_to_end(f, ref, f.dir / "ref.job"), 0);
  const fs::path out = f.dir / "out.ply", job = f.dir / "out.job", trace = f.dir / "trace";
  int stopped = 0;
  const std::vector<std::pair<const char*, int>> stops = {
      {"layout", SIGINT}, {"records", SIGTERM}, {"filter", SIGINT}};
  for (const auto& [phase, sig] : stops) {
    fs::remove(trace);
    Child c(f.args(out, job), {{"SPECSTREAM_TRACE", trace.string()}}, f.dir / "log.txt");
    while (c.running() && read_trace(trace).phase != phase)
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    if (!c.running()) break;
    // Meanwhile a second process on the same job is refused.
    auto second = e2e::run("-q run " + f.input.string() + " " + out.string() + " --job " +
                           job.string());
    EXPECT_EQ(second.exit_code, 1);
    EXPECT_NE(second.output.find("is in use by another specstream process (pid " +
                                 std::to_string(c.pid()) + ")"),
              std::string::npos)
        << second.output;
    const auto t0 = Clock::now();
    c.signal(sig);
    const int code = c.wait();
    const double s = std::chrono::duration<double>(Clock::now() - t0).count();
    if (code == 0) break;  // it finished first
    EXPECT_EQ(code, 128 + sig) << slurp(f.dir / "log.txt");
    EXPECT_LT(s, 2.0) << "took " << s << " s to stop";
    EXPECT_NE(slurp(f.dir / "log.txt")
                  .find(sig == SIGINT ? "interrupted by SIGINT" : "interrupted by SIGTERM"),
              std::string::npos);
    ++stopped;
  }
  EXPECT_GE(stopped, 2);
  ASSERT_EQ(run_to_end(f, out, job), 0) << slurp(f.dir / "log.txt");
  EXPECT_EQ(slurp(out), slurp(ref));
}

// R5: a real full disk. The job directory and the output live on a small tmpfs (needs root;
// skipped otherwise). (1) Too little space up front: refused before any work, saying how much
// is needed. (2) The disk fills while the job runs: one clear "No space left on device" error
// naming a file, exit 1 (never a SIGBUS), no partial output under its final name; after space
// is freed the resume completes byte-identically. In the suite the disk fills once the BSP
// starts; SPECSTREAM_DISKFULL_LONG=1 runs the plan's long size, 3 sizes x 3 phases (import,
// bsp, filter).
TEST(Resume, RealDiskFullIsAClearErrorAndTheResumeCompletesAfterSpaceIsFreed) {
  if (geteuid() != 0) GTEST_SKIP() << "needs root to mount a tmpfs";
  const bool long_size = std::getenv("SPECSTREAM_DISKFULL_LONG") != nullptr;
  struct Case {
    uint64_t points;
    const char* phase;
  };
  std::vector<Case> cases = {{300000, "bsp"}};
  if (long_size) {
    cases.clear();
    for (uint64_t n : {300000ull, 1000000ull, 2000000ull})
      for (const char* ph : {"import", "bsp", "filter"}) cases.push_back({n, ph});
  }
  uint64_t fixture_points = 0;
  Fixture f;
  fs::path ref;
  for (const Case& cs : cases) {
    if (cs.points != fixture_points) {
      f = make_fixture("diskfull", cs.points);
      fixture_points = cs.points;
      ref = f.dir / "ref.ply";
      ASSERT_EQ(run_to_end(f, ref, f.dir / "ref.job"), 0) << slurp(f.dir / "log.txt");
    }
    const fs::path mnt = f.dir / "small";
    fs::create_directories(mnt);
    const std::string mount_cmd = "mount -t tmpfs -o size=4M tmpfs '" + mnt.string() + "' 2>&1";
    if (std::system(mount_cmd.c_str()) != 0) GTEST_SKIP() << "cannot mount a tmpfs here";
    struct Unmount {
      fs::path m;
      ~Unmount() { [[maybe_unused]] int r = std::system(("umount '" + m.string() + "'").c_str()); }
    } unmount{mnt};
    const fs::path out = mnt / "out.ply", job = mnt / "out.job";
    // (1) refused up front
    Child small(f.args(out, job), {}, f.dir / "log.txt");
    EXPECT_EQ(small.wait(), 1);
    const std::string log1 = slurp(f.dir / "log.txt");
    EXPECT_NE(log1.find("not enough disk space in " + job.string() + ": the job needs about "),
              std::string::npos)
        << log1;
    // (2) enough space to start (the job's estimate is ~190 bytes a point); then the disk is
    // filled once the phase starts
    const uint64_t mib = std::max<uint64_t>(256, cs.points * 400 / (1 << 20));
    ASSERT_EQ(std::system(("mount -o remount,size=" + std::to_string(mib) + "M '" +
                           mnt.string() + "'").c_str()),
              0);
    const fs::path trace = f.dir / "trace", filler = mnt / "filler";
    fs::remove(trace);
    Child c(f.args(out, job), {{"SPECSTREAM_TRACE", trace.string()}}, f.dir / "log.txt");
    while (c.running() && read_trace(trace).phase != cs.phase)
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    ASSERT_TRUE(c.running()) << "the run ended before its " << cs.phase << " phase was seen";
    {
      // Take every free byte but a little.
      std::ofstream fill(filler, std::ios::binary);
      std::string block(1 << 20, 'z');
      for (uint64_t i = 0; i < 2 * mib && fill.write(block.data(), block.size()); ++i) {
      }
    }
    const auto t_full = Clock::now();
    const int code = c.wait();
    const double seconds = std::chrono::duration<double>(Clock::now() - t_full).count();
    const std::string log2 = slurp(f.dir / "log.txt");
    ASSERT_NE(code, 0) << "the run did not notice the full disk";
    EXPECT_EQ(code, 1) << log2;
    EXPECT_NE(log2.find("No space left on device"), std::string::npos) << log2;
    EXPECT_NE(log2.find(mnt.string()), std::string::npos) << log2;
    EXPECT_LT(seconds, 5.0);
    EXPECT_FALSE(fs::exists(out));
    const size_t at = log2.find("specstream: error");
    std::printf("disk full (%llu points, in %s): exit %d after %.2f s: %s",
                static_cast<unsigned long long>(cs.points), cs.phase, code, seconds,
                at == std::string::npos ? log2.c_str() : log2.substr(at).c_str());
    fs::remove(filler);
    ASSERT_EQ(run_to_end(f, out, job), 0) << slurp(f.dir / "log.txt");
    EXPECT_EQ(slurp(out), slurp(ref));
  }
}

// R2: whitebox kill points: every phase killed at its first, middle and last item, one job
// all along; every point is reached and survived, and the output is
// byte-identical.
TEST(Resume, KilledAtTheFirstMiddleAndLastItemOfEveryPhase) {
  const uint64_t points = kSanitized ? 60000 : 200000;
  Fixture f = make_fixture("whitebox", points);
  const fs::path ref = f.dir / "ref.ply";
  ASSERT_EQ(run_to_end(f, ref, f.dir / "ref.job", {}, {"--report", (f.dir / "ref.json").string()}),
            0);
  const auto report = nlohmann::json::parse(slurp(f.dir / "ref.json"));
  // SPECSTREAM_WHITEBOX_RANDOM=K adds K seeded random items per phase (the plan's long size,
  // R2: every point x 10 random n); the points of a phase are hit in ascending order, one job
  // all along.
  const char* extra = std::getenv("SPECSTREAM_WHITEBOX_RANDOM");
  const int random_per_phase = extra ? std::atoi(extra) : 0;
  std::mt19937_64 rng(11);
  std::vector<std::string> kill_points;
  for (const auto& p : report["phases"]) {
    const std::string name = p["phase"];
    const uint64_t n = name == "import" ? points : p["items"].get<uint64_t>();
    std::vector<uint64_t> at = {uint64_t(1), std::max<uint64_t>(1, n / 2),
                                std::max<uint64_t>(1, n - 1)};
    for (int k = 0; k < random_per_phase; ++k) at.push_back(1 + rng() % std::max<uint64_t>(1, n - 1));
    std::sort(at.begin(), at.end());
    at.erase(std::unique(at.begin(), at.end()), at.end());
    for (uint64_t a : at) kill_points.push_back(name + ":" + std::to_string(a));
  }
  const fs::path out = f.dir / "out.ply", job = f.dir / "out.job";
  int survived = 0;
  for (const auto& kp : kill_points) {
    const int code = run_to_end(f, out, job, {{"SPECSTREAM_KILL_AT", kp}});
    EXPECT_EQ(code, 128 + SIGKILL) << "kill point " << kp << " was never reached";
    if (code == 128 + SIGKILL) ++survived;
  }
  ASSERT_EQ(run_to_end(f, out, job), 0) << slurp(f.dir / "log.txt");
  EXPECT_EQ(slurp(out), slurp(ref));
  std::printf("%zu kill points (first, middle, last item of each phase, %d random more each): "
              "%d reached and survived\n",
              kill_points.size(), random_per_phase, survived);
}

// The BSP build out of core (--memory 16MiB on 400,000 points: streamed splits, partition
// files, blocks from several partitions), killed at eight whitebox points spread over its
// items, one job all along, then stopped by SIGTERM inside it: every kill point is reached,
// each resume continues from the BSP's newest unit (the redo is measured: at most one unit,
// a group of streamed splits of at most 3 passes, or unit-points points of partitions or
// blocks plus a batch), and the final output is byte-identical.
TEST(Resume, KilledInsideTheOutOfCoreBspAtSeveralUnits) {
  const uint64_t points = kSanitized ? 120000 : 400000;
  Fixture f = make_fixture("bspunits", points);
  const std::vector<std::string> mem = {"--memory", "16MiB"};
  const fs::path ref = f.dir / "ref.ply";
  ASSERT_EQ(run_to_end(f, ref, f.dir / "ref.job", {},
                       {"--memory", "16MiB", "--report", (f.dir / "ref.json").string()}),
            0)
      << slurp(f.dir / "log.txt");
  const auto report = nlohmann::json::parse(slurp(f.dir / "ref.json"));
  uint64_t total = 0;
  for (const auto& p : report["phases"])
    if (p["phase"] == "bsp") total = p["items"];
  ASSERT_GT(total, 4 * points) << "the BSP did not run out of core (items = points handled)";
  const fs::path out = f.dir / "out.ply", job = f.dir / "out.job", trace = f.dir / "trace",
                 resume_log = f.dir / "resume.log";
  const std::map<std::string, std::string> env = {{"SPECSTREAM_TRACE", trace.string()},
                                                  {"SPECSTREAM_RESUME_LOG", resume_log.string()}};
  auto last_bsp_start = [&] {
    std::istringstream in(slurp(resume_log));
    std::string phase;
    uint64_t from = 0, last = 0;
    while (in >> phase >> from)
      if (phase == "bsp") last = from;
    return last;
  };
  int reached = 0;
  uint64_t max_redo = 0, killed_at = 0;
  bool pending = false;
  for (int k = 1; k <= 8; ++k) {
    const uint64_t at = total * uint64_t(k) / 9;
    auto e = env;
    e["SPECSTREAM_KILL_AT"] = "bsp:" + std::to_string(at);
    const int code = run_to_end(f, out, job, e, mem);
    if (pending) {  // this run's start shows what the previous kill cost
      const uint64_t from = last_bsp_start();
      const uint64_t redo = killed_at > from ? killed_at - from : 0;
      std::printf("  kill at bsp item %llu: resumed from %llu, redo %llu items (%.2f passes)\n",
                  (unsigned long long)killed_at, (unsigned long long)from,
                  (unsigned long long)redo, double(redo) / double(points));
      max_redo = std::max(max_redo, redo);
    }
    EXPECT_EQ(code, 128 + SIGKILL) << "kill point bsp:" << at << " was never reached";
    if (code != 128 + SIGKILL) break;
    ++reached;
    killed_at = read_trace(trace).items;
    pending = true;
  }
  // SIGTERM inside the BSP: stops within a second, after journaling.
  {
    fs::remove(trace);
    Child c(f.args(out, job, mem), {{"SPECSTREAM_TRACE", trace.string()},
                                    {"SPECSTREAM_RESUME_LOG", resume_log.string()}},
            f.dir / "log.txt");
    while (c.running() && read_trace(trace).phase != "bsp")
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    if (pending) {
      const uint64_t from = last_bsp_start();
      const uint64_t redo = killed_at > from ? killed_at - from : 0;
      std::printf("  kill at bsp item %llu: resumed from %llu, redo %llu items (%.2f passes)\n",
                  (unsigned long long)killed_at, (unsigned long long)from,
                  (unsigned long long)redo, double(redo) / double(points));
      max_redo = std::max(max_redo, redo);
    }
    const auto t0 = Clock::now();
    c.signal(SIGTERM);
    const int code = c.wait();
    const double s = std::chrono::duration<double>(Clock::now() - t0).count();
    if (code != 0) {
      EXPECT_EQ(code, 128 + SIGTERM) << slurp(f.dir / "log.txt");
      EXPECT_LT(s, kSanitized ? 3.0 : 1.0) << "took " << s << " s to stop";
      std::printf("  SIGTERM inside the BSP at item %llu: exit %d after %.3f s\n",
                  (unsigned long long)read_trace(trace).items, code, s);
    }
  }
  ASSERT_EQ(run_to_end(f, out, job, {}, mem), 0) << slurp(f.dir / "log.txt");
  EXPECT_EQ(slurp(out), slurp(ref));
  EXPECT_EQ(reached, 8);
  // One unit in flight at most: a group of streamed splits (histogram, refinements, split
  // pass) is the largest.
  EXPECT_LE(max_redo, 3 * points);
  std::printf("8 kill points inside the BSP (%llu items = %.1f passes): %d reached, largest "
              "redo %llu items (%.2f passes); output identical\n",
              (unsigned long long)total, double(total) / double(points), reached,
              (unsigned long long)max_redo, double(max_redo) / double(points));
}
