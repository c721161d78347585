// Resumable out-of-core BSP build: kills simulated in process at items spread over every
// stage (the journal's step() throws, as SIGKILL would stop the process there), each run
// resuming from the checkpoints the earlier ones left; the output store and the tree must be
// byte-identical to an uninterrupted build's, with any memory budget per run, and the work a
// kill cost must be at most the unit that was in flight. Damaged partition files and
// checkpoints are found and redone; an interrupt checkpoints and stops.
#include <gtest/gtest.h>
#include <signal.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <optional>

#include "specstream/bsp/block_tree.hpp"
#include "specstream/bsp/out_of_core.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/interrupt.hpp"
#include "specstream/store/store.hpp"
#include "specstream/synth/generate.hpp"

using namespace specstream;
using namespace specstream::bsp;
namespace fs = std::filesystem;

namespace {

struct Scratch {
  fs::path path;
  explicit Scratch(const std::string& name)
      : path(fs::temp_directory_path() /
             ("specstream_oocr_" + name + "_" + std::to_string(::getpid()))) {
    fs::remove_all(path);
    fs::create_directories(path);
  }
  ~Scratch() {
    std::error_code ec;
    fs::remove_all(path, ec);
  }
};

std::string slurp(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

// What a kill leaves: not an Error, so nothing in the build mistakes it for damage.
struct Killed {};

// An in-memory job journal: every state kept (resume tries the newest three, like a job),
// and a kill once `kill_at` items are done.
struct MemJournal : BuildJournal {
  std::vector<std::string> states;
  std::vector<uint64_t> state_items;  // items done when each state was made
  std::vector<std::string> notes;
  std::optional<uint64_t> kill_at;
  std::optional<uint64_t> kill_after;  // items beyond the run's start
  std::optional<uint64_t> interrupt_at;
  uint64_t items = 0, from = 0;
  bool resume(const std::function<void(const std::string&)>& try_state) override {
    for (size_t k = 0; k < 3 && k < states.size(); ++k) {
      try {
        try_state(states[states.size() - 1 - k]);
        return true;
      } catch (const Error& e) {
        notes.push_back(std::string("cannot continue: ") + e.what());
      }
    }
    return false;
  }
  void checkpoint(const std::string& s) override {
    states.push_back(s);
    state_items.push_back(items);
  }
  void started(uint64_t f) override {
    from = items = f;
    if (kill_after) kill_at = f + *kill_after;
  }
  void step(uint64_t i) override {
    items = i;
    if (kill_at && i >= *kill_at) throw Killed{};
    if (interrupt_at && i >= *interrupt_at) {
      set_interrupt_for_test(SIGINT);
      interrupt_at.reset();
    }
  }
  void note(const std::string& t) override { notes.push_back(t); }
};

struct Output {
  std::string points, manifest, tree;
  bool operator==(const Output&) const = default;
};

struct Job {
  fs::path dir;
  std::string input;
  BlockParams bp;
  uint64_t min_memory = 0;
  std::string out() const { return (dir / "bsp.store").string(); }
  std::string work() const { return (dir / "parts").string(); }
  Output result(const BlockTree& t) const {
    write_block_tree(t, (dir / "blocks.bin").string());
    return Output{slurp(fs::path(out()) / "points.bin"), slurp(fs::path(out()) / "manifest.bin"),
                  slurp(dir / "blocks.bin")};
  }
};

Job make_job(const fs::path& dir, uint64_t n, uint64_t seed) {
  Job j;
  j.dir = dir;
  synth::GenerateParams g;
  g.shape = synth::Shape::kBumpyTorus;
  g.points = n;
  g.seed = seed;
  g.noise = 0.002;
  const std::vector<Point> pts = synth::generate(g);
  j.input = (dir / "in.store").string();
  store::WriterOptions o;
  o.chunk_points = 4096;
  store::StoreWriter w(j.input, kAttrNormal, o);
  w.append(pts.data(), pts.size());
  w.commit();
  j.bp.block_points = 2000;
  j.bp.chunk_points = 4096;
  store::StoreReader in(j.input);
  j.min_memory = min_memory_bytes(in, j.bp);
  return j;
}

// One run of a journaled build; nullopt when it was killed.
std::optional<BlockTree> run_once(const Job& j, MemJournal& mj, uint64_t memory,
                                  BuildStats* st = nullptr, uint64_t unit_points = 32768) {
  store::StoreReader in(j.input);
  ResumeOptions ro;
  ro.journal = &mj;
  ro.unit_points = unit_points;
  try {
    return build_blocks(in, j.out(), j.bp, memory, j.work(), ro, st);
  } catch (const Killed&) {
    return std::nullopt;
  }
}

Output reference(const Job& j, uint64_t memory) {
  store::StoreReader in(j.input);
  const std::string ref = (j.dir / "ref.store").string();
  fs::remove_all(ref);
  BlockTree t = build_blocks(in, ref, j.bp, memory, (j.dir / "tmp").string());
  write_block_tree(t, (j.dir / "ref.bin").string());
  Output o{slurp(fs::path(ref) / "points.bin"), slurp(fs::path(ref) / "manifest.bin"),
           slurp(j.dir / "ref.bin")};
  fs::remove_all(ref);
  return o;
}

void clean(const Job& j) {
  fs::remove_all(j.out());
  fs::remove_all(j.out() + ".partial");
  fs::remove_all(j.work());
}

}  // namespace

// Kills at 10 items spread over the whole build (streamed splits, distribution, blocks), one
// job all along at the minimum budget; then again with the budget changing from run to run.
TEST(OutOfCoreBspResume, KilledAtItemsOfEveryStageResumesByteIdentically) {
  const Scratch scratch("kills");
  const Job j = make_job(scratch.path, 120000, 3);
  const Output ref = reference(j, j.min_memory);

  // Uninterrupted, journaled: the same bytes; its checkpoints give the unit sizes.
  MemJournal whole;
  BuildStats st;
  auto t = run_once(j, whole, j.min_memory, &st);
  ASSERT_TRUE(t);
  EXPECT_EQ(j.result(*t), ref) << "a journaled build differs from a plain one";
  ASSERT_GT(st.out_of_core_nodes, 0u) << "the budget must force streamed splits";
  const uint64_t total = st.items;
  uint64_t max_unit = 0, prev = 0;
  for (uint64_t i : whole.state_items) {
    max_unit = std::max(max_unit, i - prev);
    prev = i;
  }
  std::printf("uninterrupted: %llu items (%.1f x n), %zu checkpoints, largest unit %llu items "
              "(%.2f x n)\n",
              (unsigned long long)total, double(total) / 120000.0, whole.states.size(),
              (unsigned long long)max_unit, double(max_unit) / 120000.0);
  EXPECT_GE(whole.states.size(), 10u);
  EXPECT_LT(max_unit, total / 4) << "units must be small next to the whole build";

  for (const bool vary_budget : {false, true}) {
    clean(j);
    MemJournal mj;
    uint64_t max_redo = 0;
    int kills = 0, runs = 0;
    const std::vector<uint64_t> budgets = {j.min_memory, 3 * j.min_memory, j.min_memory * 3 / 2};
    std::optional<BlockTree> done;
    for (int k = 1; k <= 10; ++k) {
      // With budgets changing, the item counts of the streamed splits change too: each run
      // is killed a stretch after its own start.
      if (vary_budget) mj.kill_after = total / 40;
      else mj.kill_at = total * uint64_t(k) / 11;
      const uint64_t memory = vary_budget ? budgets[size_t(runs) % budgets.size()] : j.min_memory;
      ++runs;
      auto r = run_once(j, mj, memory);
      if (r) {
        done = std::move(r);
        break;
      }
      ++kills;
      const uint64_t killed_at = mj.items;
      // The next run's start shows what the kill cost.
      MemJournal probe = mj;
      probe.kill_at = 0;  // stop at its first step: only its start point matters
      probe.kill_after.reset();
      run_once(j, probe, memory);
      const uint64_t redo = killed_at > probe.from ? killed_at - probe.from : 0;
      if (!vary_budget) {
        EXPECT_LE(redo, max_unit) << "kill " << k << " at " << killed_at;
        max_redo = std::max(max_redo, redo);
      }
    }
    if (!done) {
      mj.kill_at.reset();
      mj.kill_after.reset();
      done = run_once(j, mj, vary_budget ? 2 * j.min_memory : j.min_memory);
      ++runs;
    }
    ASSERT_TRUE(done);
    EXPECT_EQ(j.result(*done), ref) << (vary_budget ? "budgets varied" : "one budget");
    EXPECT_GE(kills, vary_budget ? 3 : 9);
    if (!vary_budget)
      std::printf("%d kills, %d runs: largest redo %llu items (%.2f x n; the whole build is "
                  "%.1f x n)\n",
                  kills, runs, (unsigned long long)max_redo, double(max_redo) / 120000.0,
                  double(total) / 120000.0);
    else
      std::printf("%d kills, %d runs with budgets changing between runs: identical\n", kills,
                  runs);
  }
}

// A partition file damaged after its distribution is found when its node is loaded and
// written again by one pass; a partially written one found short at a resume restarts its
// distribution pass; a damaged newest checkpoint falls back to the one before.
TEST(OutOfCoreBspResume, DamagedPartitionFilesAndCheckpointsAreRedone) {
  const Scratch scratch("damage");
  const Job j = make_job(scratch.path, 120000, 5);
  const Output ref = reference(j, j.min_memory);
  MemJournal whole;
  BuildStats st;
  ASSERT_TRUE(run_once(j, whole, j.min_memory, &st));
  // The items where the blocks begin: the first state whose partition files are complete
  // is the distribution's last; find the distribution by the partition files' presence.
  const uint64_t total = st.items;

  auto partitions = [&] {
    std::vector<fs::path> v;
    for (const auto& e : fs::directory_iterator(j.work()))
      if (e.path().filename().string().rfind("node", 0) == 0) v.push_back(e.path());
    std::sort(v.begin(), v.end());
    return v;
  };
  // (1) Killed among the blocks (the last n items are the blocks' points); every partition
  // file left is damaged: those still to be emitted are written again.
  {
    clean(j);
    MemJournal mj;
    mj.kill_at = total - 120000 / 2;
    ASSERT_FALSE(run_once(j, mj, j.min_memory));
    const auto files = partitions();
    ASSERT_FALSE(files.empty());
    for (const auto& p : files) {
      std::fstream f(p, std::ios::in | std::ios::out | std::ios::binary);
      f.seekp(std::streamoff(fs::file_size(p) / 2));
      f.put('\x5a');
    }
    mj.kill_at.reset();
    BuildStats rs;
    auto t = run_once(j, mj, j.min_memory, &rs);
    ASSERT_TRUE(t);
    EXPECT_EQ(j.result(*t), ref);
    EXPECT_GE(rs.rewritten_partitions, 1u);
    bool noted = false;
    for (const auto& n : mj.notes) noted |= n.find("it is written again") != std::string::npos;
    EXPECT_TRUE(noted);
    std::printf("damaged partition files: %llu written again, output identical\n",
                (unsigned long long)rs.rewritten_partitions);
  }
  // (2) Killed during the distribution; a partition file is cut short of its checkpoint.
  {
    clean(j);
    MemJournal mj;
    // The distribution: the n items before the blocks' n (killed 80 % into it).
    std::optional<uint64_t> at = total - 120000 - 120000 / 5;
    mj.kill_at = at;
    ASSERT_FALSE(run_once(j, mj, j.min_memory, nullptr, 4096));
    ASSERT_TRUE(at) << "no kill landed in the distribution";
    for (const auto& f : partitions()) fs::resize_file(f, fs::file_size(f) / 3);
    mj.kill_at.reset();
    auto t = run_once(j, mj, j.min_memory, nullptr, 4096);
    ASSERT_TRUE(t);
    EXPECT_EQ(j.result(*t), ref);
    bool noted = false;
    for (const auto& n : mj.notes) noted |= n.find("distribution pass is redone") != std::string::npos;
    std::string all;
    for (const auto& n : mj.notes) all += n + "\n";
    EXPECT_TRUE(noted) << "kill at " << *at << " of " << total << ", from " << mj.from << "\n"
                       << all;
  }
  // (3) The newest checkpoint has a flipped bit: the one before it is used.
  {
    clean(j);
    MemJournal mj;
    mj.kill_at = total / 2;
    ASSERT_FALSE(run_once(j, mj, j.min_memory));
    const size_t states = mj.states.size();
    ASSERT_GE(states, 2u);
    mj.states.back()[mj.states.back().size() / 2] ^= 0x08;
    mj.kill_at.reset();
    auto t = run_once(j, mj, j.min_memory);
    ASSERT_TRUE(t);
    EXPECT_EQ(j.result(*t), ref);
    ASSERT_FALSE(mj.notes.empty());
    EXPECT_NE(mj.notes.front().find("cannot continue"), std::string::npos) << mj.notes.front();
  }
}

// SIGINT during the blocks: the build checkpoints what it has and throws Interrupted; the
// resume starts exactly there (nothing redone) and ends byte-identical.
TEST(OutOfCoreBspResume, InterruptCheckpointsThenStops) {
  const Scratch scratch("interrupt");
  const Job j = make_job(scratch.path, 60000, 9);
  const Output ref = reference(j, j.min_memory);
  MemJournal whole;
  BuildStats st;
  ASSERT_TRUE(run_once(j, whole, j.min_memory, &st));
  int stopped = 0;
  for (const uint64_t at : {st.items / 3, st.items - st.items / 20}) {
    clean(j);
    MemJournal mj;
    mj.interrupt_at = at;
    bool interrupted = false;
    try {
      run_once(j, mj, j.min_memory);
    } catch (const Interrupted& e) {
      interrupted = e.signal() == SIGINT;
    }
    set_interrupt_for_test(0);
    ASSERT_TRUE(interrupted) << "at " << at;
    ++stopped;
    const uint64_t stopped_at = mj.items;
    auto t = run_once(j, mj, j.min_memory);
    ASSERT_TRUE(t);
    EXPECT_EQ(j.result(*t), ref);
    // Among the blocks the interrupt is journaled first: the resume loses nothing.
    if (at > st.items / 2) {
      EXPECT_EQ(mj.from, stopped_at);
    }
  }
  EXPECT_EQ(stopped, 2);
}
