// Resumable patch record writing: a writer checkpointed after any record, "killed" with more
// records written after the checkpoint, and resumed from the blob commits a file
// byte-identical to one written in one go; a damaged record before the checkpoint, a truncated
// temporary, a damaged blob and an fsync failing during a checkpoint are clear errors, and the
// previous checkpoint still resumes to identical bytes.
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <random>

#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/layout/patch_records.hpp"
#include "process_temp_dir.hpp"

namespace fs = std::filesystem;
using namespace specstream;
using namespace specstream::layout;

namespace {

constexpr uint64_t kFileId = 0x5eed;

std::string temp_root() {
  // Memory-backed when possible: the damage tests rewrite a file many times.
  static const specstream::test_support::ProcessTempDir root("specstream_records_resume_");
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

void grid(std::mt19937_64& rng, sda::HeightGrid& g, int n) {
  g.nu = g.nv = n;
  g.set_cells(-0.5, -0.25, 1.0 / std::max(1, n), 1.0 / std::max(1, n));
  g.h.resize(size_t(n) * size_t(n));
  std::normal_distribution<double> noise(0, 1e-3);
  for (size_t i = 0; i < g.h.size(); ++i) g.h[i] = float(std::sin(0.1 * double(i)) + noise(rng));
}

// Records of varied size (empty grids to 40x40, up to 1500 overlap ids).
std::vector<PatchRecord> records(uint32_t n, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::vector<PatchRecord> out(n);
  uint64_t at = 0;
  for (uint32_t id = 0; id < n; ++id) {
    PatchRecord& r = out[id];
    r.id = id;
    r.frame.origin = {double(id), 1.5, -2.0};
    r.interior = {0, 0, 0.5, 0.5};
    r.extended = {-0.1, -0.1, 0.6, 0.6};
    r.spacing = 0.01 * (1 + id % 3);
    r.sda_rms = 1e-3 * double(rng() % 100);
    const int side = int(rng() % 41);
    grid(rng, r.grid, side);
    grid(rng, r.weight, side == 0 ? 0 : 1 + side / 2);
    for (int k = 0, m = int(rng() % 4); k < m; ++k) {
      const uint32_t c = uint32_t(1 + rng() % 800);
      r.interior_ranges.push_back({at, c});
      at += c + rng() % 100;
    }
    uint64_t o = rng() % 100000;
    for (int k = 0, m = int(rng() % 1500); k < m; ++k) r.overlap_ids.push_back(o += 1 + rng() % 4);
    for (uint32_t k = 0; k < rng() % 12; ++k) r.neighbours.push_back(id + k + 1);
  }
  return out;
}

struct Reference {
  std::vector<PatchRecord> recs;
  std::string bytes;
  std::vector<uint64_t> offsets;  // byte offset of each record (from the committed file)
};

const Reference& reference() {
  static const Reference ref = [] {
    Reference r;
    r.recs = records(120, 1);
    const std::string path = fresh_dir("ref") + "/ref.rec";
    PatchRecordWriter w(path, kFileId);
    for (const PatchRecord& p : r.recs) {
      r.offsets.push_back(w.bytes_written());
      w.append(p);
    }
    w.commit();
    r.bytes = read_bytes(path);
    return r;
  }();
  return ref;
}

}  // namespace

TEST(RecordsResume, SplitAnywhereGivesIdenticalBytes) {
  const Reference& ref = reference();
  const uint32_t n = uint32_t(ref.recs.size());
  std::vector<uint32_t> splits = {0, 1, n / 2, n - 1, n};
  std::mt19937_64 rng(77);
  for (int i = 0; i < 4; ++i) splits.push_back(uint32_t(rng() % (n + 1)));
  for (uint32_t split : splits) {
    for (uint32_t lost : {0u, 1u, 9u}) {
      const std::string what = "split " + std::to_string(split) + " lost " + std::to_string(lost);
      const std::string dir = fresh_dir("split");
      const std::string path = dir + "/p.rec", temp = dir + "/p.rec.partial";
      std::string state;
      {
        PatchRecordWriter w(path, kFileId, temp);
        for (uint32_t i = 0; i < split; ++i) w.append(ref.recs[i]);
        state = w.checkpoint();
        for (uint32_t i = split; i < std::min(n, split + lost); ++i) w.append(ref.recs[i]);
        if (lost > 1) (void)w.checkpoint();  // durable, but never journaled
        w.abandon();
      }
      ASSERT_TRUE(fs::exists(temp)) << what;
      ASSERT_FALSE(fs::exists(path)) << what;
      auto w = PatchRecordWriter::resume(path, state, temp);
      EXPECT_EQ(w->count(), split) << what;
      for (uint32_t i = split; i < n; ++i) w->append(ref.recs[i]);
      w->commit();
      EXPECT_TRUE(read_bytes(path) == ref.bytes) << what << ": file differs from the reference";
      EXPECT_FALSE(fs::exists(temp)) << what;
      PatchRecordReader r(path);
      EXPECT_TRUE(r.verify().empty()) << what;
    }
  }
}

TEST(RecordsResume, FlippedBitBeforeTheCheckpointIsFound) {
  const Reference& ref = reference();
  for (uint32_t victim : {0u, 17u, 59u}) {
    const std::string dir = fresh_dir("flip");
    const std::string path = dir + "/p.rec", temp = dir + "/p.partial";
    std::string state;
    {
      PatchRecordWriter w(path, kFileId, temp);
      for (uint32_t i = 0; i < 60; ++i) w.append(ref.recs[i]);
      state = w.checkpoint();
      w.abandon();
    }
    std::string b = read_bytes(temp);
    const uint64_t off = ref.offsets[victim];
    const uint64_t len = ref.offsets[victim + 1] - off;
    b[off + len / 2] ^= 0x04;
    write_bytes(temp, b);
    try {
      PatchRecordWriter::resume(path, state, temp);
      ADD_FAILURE() << "damaged record " << victim << " was not detected";
    } catch (const FormatError& e) {
      const std::string m = e.what();
      EXPECT_NE(m.find(temp), std::string::npos) << m;
      EXPECT_NE(m.find("patch record " + std::to_string(victim) + ":"), std::string::npos) << m;
      EXPECT_NE(m.find(std::to_string(off)), std::string::npos) << m;
    }
    EXPECT_TRUE(fs::exists(temp)) << "a failed resume must leave the temporary";
  }
}

TEST(RecordsResume, TruncatedTemporaryAndDamagedStateAreClearErrors) {
  const Reference& ref = reference();
  const std::string dir = fresh_dir("trunc");
  const std::string path = dir + "/p.rec", temp = dir + "/p.partial";
  std::string state;
  {
    PatchRecordWriter w(path, kFileId, temp);
    for (uint32_t i = 0; i < 30; ++i) w.append(ref.recs[i]);
    state = w.checkpoint();
    w.abandon();
  }
  const std::string good = read_bytes(temp);
  std::mt19937_64 rng(5);
  for (int i = 0; i < 60; ++i) {
    std::string bad = state;
    bad[rng() % bad.size()] ^= char(1 << (rng() % 8));
    try {
      PatchRecordWriter::resume(path, bad, temp);
      ADD_FAILURE() << "a damaged checkpoint was accepted";
    } catch (const FormatError& e) {
      EXPECT_NE(std::string(e.what()).find("patch record writer checkpoint: "), std::string::npos)
          << e.what();
    }
  }
  EXPECT_THROW(PatchRecordWriter::resume(path, state.substr(0, state.size() - 1), temp),
               FormatError);
  write_bytes(temp, good.substr(0, good.size() - 100));
  try {
    PatchRecordWriter::resume(path, state, temp);
    ADD_FAILURE() << "a truncated temporary was accepted";
  } catch (const FormatError& e) {
    EXPECT_NE(std::string(e.what()).find(temp), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find(std::to_string(good.size())), std::string::npos)
        << e.what();
  }
  fs::remove(temp);
  EXPECT_THROW(PatchRecordWriter::resume(path, state, temp), IoError);
  // With the bytes back in place, the same state resumes to the reference.
  write_bytes(temp, good);
  auto w = PatchRecordWriter::resume(path, state, temp);
  for (uint32_t i = 30; i < ref.recs.size(); ++i) w->append(ref.recs[i]);
  w->commit();
  EXPECT_TRUE(read_bytes(path) == ref.bytes);
}

TEST(RecordsResume, FsyncFailureDuringCheckpoint) {
  const Reference& ref = reference();
  const std::string dir = fresh_dir("fsync");
  const std::string path = dir + "/p.rec", temp = dir + "/p.partial";
  std::string good;
  {
    PatchRecordWriter w(path, kFileId, temp);
    for (uint32_t i = 0; i < 40; ++i) w.append(ref.recs[i]);
    good = w.checkpoint();
    for (uint32_t i = 40; i < 80; ++i) w.append(ref.recs[i]);
    fileio::arm_fault(fileio::Op::Fsync, 1);
    try {
      (void)w.checkpoint();
      ADD_FAILURE() << "the injected fsync failure was not reported";
    } catch (const IoError& e) {
      EXPECT_NE(std::string(e.what()).find(temp), std::string::npos) << e.what();
    }
    fileio::disarm_faults();
    w.abandon();
  }
  auto w = PatchRecordWriter::resume(path, good, temp);
  for (uint32_t i = 40; i < ref.recs.size(); ++i) w->append(ref.recs[i]);
  w->commit();
  EXPECT_TRUE(read_bytes(path) == ref.bytes);
}

TEST(RecordsResume, ChainWithDefaultTemporary) {
  const Reference& ref = reference();
  const std::string path = fresh_dir("chain") + "/p.rec";
  auto w = std::make_unique<PatchRecordWriter>(path, kFileId);
  uint32_t at = 0;
  for (uint32_t stop : {10u, 11u, 70u}) {
    for (; at < stop; ++at) w->append(ref.recs[at]);
    const std::string state = w->checkpoint();
    w->abandon();
    w = PatchRecordWriter::resume(path, state, "");
  }
  for (; at < ref.recs.size(); ++at) w->append(ref.recs[at]);
  w->commit();
  EXPECT_TRUE(read_bytes(path) == ref.bytes);
}
