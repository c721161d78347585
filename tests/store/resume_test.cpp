// Resumable store writing: a writer checkpointed anywhere, "killed" (abandon(), or a real
// SIGKILL of a child process), and resumed from its checkpoint blob must commit a store whose
// files are byte-identical to a store written in one go; damage to what the checkpoint
// covers (a flipped bit in points.bin, a truncated temporary, a corrupted blob) is a clear
// error naming the file and chunk; an fsync failing during a checkpoint is an IoError and the
// previous checkpoint still resumes to identical bytes.
#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <csignal>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <random>

#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/store/store.hpp"
#include "process_temp_dir.hpp"

namespace fs = std::filesystem;
using namespace specstream;
using namespace specstream::store;

namespace {

constexpr uint32_t kAttrs = kAttrNormal | kAttrColor | kAttrIntensity;
constexpr uint32_t kChunk = 1000;

std::string temp_root() {
  // Memory-backed when possible: the damage tests rewrite a file many times.
  // (The child that KilledProcessResumes kills works under the parent's directory.)
  static const char* child_job = std::getenv("SPECSTREAM_RESUME_CHILD");
  static const specstream::test_support::ProcessTempDir root("specstream_store_resume_",
                                                             child_job ? child_job : "");
  return root.path();
}

std::string fresh_dir(const std::string& name) {
  const std::string d = temp_root() + "/" + name;
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

std::string read_bytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

void write_bytes(const std::string& path, const std::string& b) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(b.data(), std::streamsize(b.size()));
}

std::vector<Point> cloud(size_t n, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(-10, 10);
  std::vector<Point> pts(n);
  for (size_t i = 0; i < n; ++i) {
    Point& q = pts[i];
    // A scan-like walk so chunks compress like real data, plus noise.
    q.p[0] = double(i) * 0.01 + u(rng) * 1e-3;
    q.p[1] = std::sin(double(i) * 1e-3) * 5 + u(rng) * 1e-3;
    q.p[2] = u(rng);
    q.n[0] = 0, q.n[1] = 0.6f, q.n[2] = 0.8f;
    q.intensity = float(rng() % 4096);
    for (auto& c : q.rgb) c = uint8_t(rng());
  }
  return pts;
}

WriterOptions opts(const std::string& temp = "") {
  WriterOptions o;
  o.chunk_points = kChunk;
  o.batch_chunks = 3;  // several batches in flight over a few thousand points
  o.temp_dir = temp;
  return o;
}

// Appends pts[from, to) in uneven pieces (the piece sizes never change the bytes).
void append_range(StoreWriter& w, const std::vector<Point>& pts, size_t from, size_t to,
                  std::mt19937_64& rng) {
  while (from < to) {
    const size_t k = std::min<size_t>(to - from, 1 + rng() % 1700);
    w.append(pts.data() + from, k);
    from += k;
  }
}

struct Reference {
  std::vector<Point> pts;
  std::string dir, manifest, points;
};

const Reference& reference() {
  static const Reference r = [] {
    Reference ref;
    ref.pts = cloud(10'500, 7);
    ref.dir = fresh_dir("ref") + "/ref.store";
    StoreWriter w(ref.dir, kAttrs, opts());
    w.append(ref.pts.data(), ref.pts.size());
    w.commit();
    ref.manifest = read_bytes(ref.dir + "/" + kManifestName);
    ref.points = read_bytes(ref.dir + "/" + kPointsName);
    return ref;
  }();
  return r;
}

void expect_identical(const std::string& dir, const Reference& ref, const std::string& what) {
  EXPECT_EQ(read_bytes(dir + "/" + kManifestName), ref.manifest) << what << ": manifest differs";
  EXPECT_EQ(read_bytes(dir + "/" + kPointsName), ref.points) << what << ": points.bin differs";
  std::vector<std::string> names;
  for (const auto& e : fs::directory_iterator(dir)) names.push_back(e.path().filename());
  EXPECT_EQ(names.size(), 2u) << what << ": extra files in the store";
}

}  // namespace

TEST(StoreResume, SplitAnywhereGivesIdenticalBytes) {
  const Reference& ref = reference();
  const size_t n = ref.pts.size();
  std::vector<size_t> splits = {0, 1, kChunk, 3 * kChunk, 4321, n - 1, n};
  std::mt19937_64 rng(2024);
  for (int i = 0; i < 4; ++i) splits.push_back(rng() % (n + 1));
  const std::vector<Point> junk = cloud(2600, 99);  // "lost" work appended after a checkpoint
  for (size_t split : splits) {
    for (size_t lost : {size_t(0), size_t(17), junk.size()}) {
      const std::string what = "split " + std::to_string(split) + " lost " + std::to_string(lost);
      const std::string base = fresh_dir("split");
      const std::string dir = base + "/out.store", temp = base + "/out.store.partial";
      std::string state;
      {
        StoreWriter w(dir, kAttrs, opts(temp));
        append_range(w, ref.pts, 0, split, rng);
        state = w.checkpoint();
        w.append(junk.data(), lost);
        if (lost == junk.size()) (void)w.checkpoint();  // a later checkpoint the job never journaled
        w.abandon();
      }
      ASSERT_TRUE(fs::is_directory(temp)) << what << ": abandon() removed the temporary";
      ASSERT_FALSE(fs::exists(dir)) << what;
      auto w = StoreWriter::resume(dir, state, opts(temp));
      EXPECT_EQ(w->count(), split) << what;
      append_range(*w, ref.pts, split, n, rng);
      const WriteSummary s = w->commit();
      EXPECT_EQ(s.points, n);
      expect_identical(dir, ref, what);
      EXPECT_FALSE(fs::exists(temp)) << what;
      // The resumed store reads back (the reader validates everything).
      StoreReader r(dir);
      EXPECT_TRUE(r.verify().ok());
    }
  }
}

TEST(StoreResume, ChainOfKillsAndDefaultTempDir) {
  // Killed three times, each time after some more work; in-process so the default
  // "<dir>.tmp.<pid>" temporary works too.
  const Reference& ref = reference();
  const std::string dir = fresh_dir("chain") + "/out.store";
  std::mt19937_64 rng(5);
  auto w = std::make_unique<StoreWriter>(dir, kAttrs, opts());
  size_t at = 0;
  for (size_t stop : {size_t(2500), size_t(2999), size_t(7000)}) {
    append_range(*w, ref.pts, at, stop, rng);
    const std::string state = w->checkpoint();
    at = stop;
    w->abandon();
    w = StoreWriter::resume(dir, state, opts());
    EXPECT_EQ(w->count(), at);
  }
  append_range(*w, ref.pts, at, ref.pts.size(), rng);
  w->commit();
  expect_identical(dir, ref, "chain");
}

TEST(StoreResume, CheckpointIsSmall) {
  // O(chunk directory + one chunk): nothing proportional to the points already written.
  const Reference& ref = reference();
  const std::string base = fresh_dir("small");
  StoreWriter w(base + "/o.store", kAttrs, opts(base + "/t"));
  w.append(ref.pts.data(), 10'500);
  const auto t0 = std::chrono::steady_clock::now();
  const std::string state = w.checkpoint();
  const double ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  const size_t chunks = 10, pending = 500;
  std::cout << "checkpoint of 10 chunks + 500 pending points: " << state.size() << " bytes, "
            << ms << " ms\n";
  EXPECT_LE(state.size(), 200 + 100 * chunks + 44 * pending);
  EXPECT_GE(state.size(), 100 * chunks + 44 * pending);
}

TEST(StoreResume, FlippedBitInPointsIsFoundOnResume) {
  const Reference& ref = reference();
  StoreReader rr(ref.dir);
  for (uint64_t chunk : {uint64_t(0), uint64_t(2), uint64_t(4)}) {
    const std::string base = fresh_dir("flip");
    const std::string dir = base + "/o.store", temp = base + "/o.partial";
    std::string state;
    {
      StoreWriter w(dir, kAttrs, opts(temp));
      w.append(ref.pts.data(), 5500);
      state = w.checkpoint();
      w.abandon();
    }
    const std::string pf = temp + "/points.bin.tmp";
    std::string bytes = read_bytes(pf);
    const ChunkInfo& c = rr.chunk_info(chunk);
    const uint64_t at = c.offset + c.compressed_size / 2;
    ASSERT_LT(at, bytes.size());
    bytes[at] ^= 0x10;
    write_bytes(pf, bytes);
    try {
      StoreWriter::resume(dir, state, opts(temp));
      ADD_FAILURE() << "a damaged chunk " << chunk << " was not detected";
    } catch (const FormatError& e) {
      const std::string m = e.what();
      EXPECT_NE(m.find(pf), std::string::npos) << m;
      EXPECT_NE(m.find("chunk " + std::to_string(chunk)), std::string::npos) << m;
      EXPECT_NE(m.find(std::to_string(c.offset)), std::string::npos) << m;
      EXPECT_NE(m.find("checksum"), std::string::npos) << m;
    }
    EXPECT_TRUE(fs::exists(pf)) << "a failed resume must leave the temporary";
  }
}

TEST(StoreResume, TruncatedOrMissingTemporaryIsAClearError) {
  const Reference& ref = reference();
  const std::string base = fresh_dir("trunc");
  const std::string dir = base + "/o.store", temp = base + "/o.partial";
  std::string state;
  {
    StoreWriter w(dir, kAttrs, opts(temp));
    w.append(ref.pts.data(), 4200);
    state = w.checkpoint();
    w.abandon();
  }
  const std::string pf = temp + "/points.bin.tmp";
  const uint64_t size = fs::file_size(pf);
  fs::resize_file(pf, size - 10);
  try {
    StoreWriter::resume(dir, state, opts(temp));
    ADD_FAILURE() << "a truncated temporary was accepted";
  } catch (const FormatError& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find(pf), std::string::npos) << m;
    EXPECT_NE(m.find(std::to_string(size)), std::string::npos) << m;
  }
  fs::remove_all(temp);
  EXPECT_THROW(StoreWriter::resume(dir, state, opts(temp)), IoError);
  // Another temp_dir than the checkpointed writer's: nothing there either.
  EXPECT_THROW(StoreWriter::resume(dir, state, opts(base + "/elsewhere")), IoError);
}

TEST(StoreResume, CorruptedStateIsAClearError) {
  const Reference& ref = reference();
  const std::string base = fresh_dir("blob");
  const std::string dir = base + "/o.store", temp = base + "/o.partial";
  std::string state;
  {
    StoreWriter w(dir, kAttrs, opts(temp));
    w.append(ref.pts.data(), 3500);
    state = w.checkpoint();
    w.abandon();
  }
  auto expect_refused = [&](const std::string& blob, const std::string& why) {
    try {
      StoreWriter::resume(dir, blob, opts(temp));
      ADD_FAILURE() << why << ": accepted";
    } catch (const FormatError& e) {
      EXPECT_NE(std::string(e.what()).find("store writer checkpoint: "), std::string::npos)
          << e.what();
    }
  };
  std::mt19937_64 rng(3);
  for (int i = 0; i < 50; ++i) {
    std::string bad = state;
    bad[rng() % bad.size()] ^= char(1 << (rng() % 8));
    expect_refused(bad, "bit flip");
  }
  expect_refused(state.substr(0, state.size() / 2), "truncated");
  expect_refused("", "empty");
  std::string other = state;
  other[0] = 'X';
  expect_refused(other, "foreign tag");
  // The good blob still works after all those refusals (they left the temporary alone).
  auto w = StoreWriter::resume(dir, state, opts(temp));
  w->append(ref.pts.data() + 3500, ref.pts.size() - 3500);
  w->commit();
  expect_identical(dir, ref, "after refusals");
}

TEST(StoreResume, FsyncFailureDuringCheckpoint) {
  const Reference& ref = reference();
  const std::string base = fresh_dir("fsync");
  const std::string dir = base + "/o.store", temp = base + "/o.partial";
  std::string good;
  {
    StoreWriter w(dir, kAttrs, opts(temp));
    w.append(ref.pts.data(), 2345);
    good = w.checkpoint();
    w.append(ref.pts.data() + 2345, 6000 - 2345);
    fileio::arm_fault(fileio::Op::Fsync, 1);
    try {
      (void)w.checkpoint();
      ADD_FAILURE() << "the injected fsync failure was not reported";
    } catch (const IoError& e) {
      EXPECT_NE(std::string(e.what()).find(temp + "/points.bin.tmp"), std::string::npos)
          << e.what();
    }
    fileio::disarm_faults();
    EXPECT_THROW(w.append(ref.pts.data(), 1), Error);  // the writer is failed now
    w.abandon();
  }
  auto w = StoreWriter::resume(dir, good, opts(temp));
  w->append(ref.pts.data() + 2345, ref.pts.size() - 2345);
  w->commit();
  expect_identical(dir, ref, "after fsync failure");
}

TEST(StoreResume, TruncateFailureOnResumeIsIoError) {
  const Reference& ref = reference();
  const std::string base = fresh_dir("truncfault");
  const std::string dir = base + "/o.store", temp = base + "/o.partial";
  std::string state;
  {
    StoreWriter w(dir, kAttrs, opts(temp));
    w.append(ref.pts.data(), 1500);
    state = w.checkpoint();
    w.abandon();
  }
  {
    // Bytes a killed process wrote past its checkpoint: resume must cut them off.
    std::ofstream f(temp + "/points.bin.tmp", std::ios::binary | std::ios::app);
    f << std::string(1000, 'x');
  }
  fileio::arm_fault(fileio::Op::Truncate, 1, ENOSPC);
  EXPECT_THROW(StoreWriter::resume(dir, state, opts(temp)), IoError);
  fileio::disarm_faults();
  auto w = StoreWriter::resume(dir, state, opts(temp));
  w->append(ref.pts.data() + 1500, ref.pts.size() - 1500);
  w->commit();
  expect_identical(dir, ref, "after truncate failure");
}

// The child half of KilledProcessResumes: writes a prefix, checkpoints, journals the blob
// (fsynced), keeps writing, and is SIGKILLed by itself mid-way.
TEST(StoreResume, ChildWriter) {
  const char* job = std::getenv("SPECSTREAM_RESUME_CHILD");
  if (!job) GTEST_SKIP() << "run by KilledProcessResumes only";
  const Reference& ref = reference();
  const std::string j = job;
  StoreWriter w(j + "/out.store", kAttrs, opts(j + "/out.partial"));
  w.append(ref.pts.data(), 6789);
  {
    fileio::AtomicFile blob(j + "/state.bin");
    const std::string s = w.checkpoint();
    blob.write(s.data(), s.size());
    blob.commit();
  }
  w.append(ref.pts.data() + 6789, 3000);
  ::raise(SIGKILL);
}

TEST(StoreResume, KilledProcessResumes) {
  const Reference& ref = reference();
  const std::string job = fresh_dir("killed");
  const std::string self = fs::read_symlink("/proc/self/exe");
  const std::string cmd = "SPECSTREAM_RESUME_CHILD='" + job + "' '" + self +
                          "' --gtest_filter=StoreResume.ChildWriter > /dev/null 2>&1";
  const int status = std::system(cmd.c_str());
  ASSERT_TRUE(WIFSIGNALED(status) || (WIFEXITED(status) && WEXITSTATUS(status) != 0))
      << "the child was expected to die";
  ASSERT_TRUE(fs::is_directory(job + "/out.partial"));
  ASSERT_FALSE(fs::exists(job + "/out.store"));
  auto w = StoreWriter::resume(job + "/out.store", read_bytes(job + "/state.bin"),
                               opts(job + "/out.partial"));
  EXPECT_EQ(w->count(), 6789u);
  w->append(ref.pts.data() + 6789, ref.pts.size() - 6789);
  w->commit();
  expect_identical(job + "/out.store", ref, "killed process");
}
