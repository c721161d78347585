// The pieces of a resumable job: the checksummed journal (torn tails, damaged lines, damaged
// checkpoints), blobs, the job lock, the input fingerprint and the parameter comparison.
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>

#include "specstream/core/blob.hpp"
#include "specstream/core/error.hpp"
#include "specstream/pipeline/job.hpp"

namespace fs = std::filesystem;
using namespace specstream;
using namespace specstream::pipeline;

namespace {

fs::path fresh_dir(const std::string& name) {
  auto d = fs::temp_directory_path() / ("specstream-job-" + name + "-" + std::to_string(getpid()));
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

std::string slurp(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

void spit(const fs::path& p, const std::string& s) {
  std::ofstream out(p, std::ios::binary | std::ios::trunc);
  out << s;
}

std::string blob_of(uint64_t v) {
  BlobWriter w(7);
  w.u64(v);
  w.str(std::string(100, char('a' + v % 26)));
  return w.finish();
}

}  // namespace

TEST(Blob, RoundTripsAndRejectsEveryFlippedBitAndTruncation) {
  BlobWriter w(0x1234);
  w.u32(7);
  w.f64(2.5);
  w.str("state");
  w.vec(std::vector<uint32_t>{1, 2, 3});
  const std::string b = w.finish();
  BlobReader r(b, 0x1234, "t");
  EXPECT_EQ(r.u32(), 7u);
  EXPECT_EQ(r.f64(), 2.5);
  EXPECT_EQ(r.str(), "state");
  EXPECT_EQ(r.vec<uint32_t>(), (std::vector<uint32_t>{1, 2, 3}));
  r.expect_end();
  int detected = 0, total = 0;
  for (size_t i = 0; i < b.size(); ++i)
    for (int bit = 0; bit < 8; ++bit) {
      std::string d = b;
      d[i] = char(d[i] ^ (1 << bit));
      ++total;
      try {
        BlobReader bad(d, 0x1234, "t");
      } catch (const FormatError&) {
        ++detected;
      }
    }
  EXPECT_EQ(detected, total);
  for (size_t n = 0; n < b.size(); ++n)
    EXPECT_THROW(BlobReader(b.substr(0, n), 0x1234, "t"), FormatError) << n;
  EXPECT_THROW(BlobReader(b, 0x9999, "t"), FormatError);  // another kind of state
}

TEST(Journal, KeepsUnitsAcrossReopenAndCutsATornTail) {
  const auto dir = fresh_dir("torn");
  {
    Journal j(dir.string());
    for (uint64_t u = 0; u < 5; ++u) j.record("layout", u, blob_of(u), /*keep=*/0);
    j.record_done("import");
  }
  const std::string good = slurp(dir / "journal.log");
  // A torn last line: half of a line, no newline.
  spit(dir / "journal.log", good + good.substr(0, 20));
  {
    Journal j(dir.string());
    EXPECT_EQ(j.dropped_lines(), 1u);
    ASSERT_EQ(j.units("layout").size(), 5u);
    EXPECT_TRUE(j.phase_done("import"));
    EXPECT_FALSE(j.phase_done("layout"));
    auto l = j.latest("layout");
    ASSERT_TRUE(l);
    EXPECT_EQ(l->entry.unit, 4u);
    EXPECT_EQ(l->blob, blob_of(4));
    // New lines follow the last good one.
    j.record("layout", 5, blob_of(5), 0);
  }
  Journal j(dir.string());
  EXPECT_EQ(j.dropped_lines(), 0u);
  EXPECT_EQ(j.units("layout").size(), 6u);
  fs::remove_all(dir);
}

TEST(Journal, ADamagedLineEndsTheJournalThere) {
  const auto dir = fresh_dir("flip");
  {
    Journal j(dir.string());
    for (uint64_t u = 0; u < 4; ++u) j.record("records", u, blob_of(u), 0);
  }
  std::string text = slurp(dir / "journal.log");
  const size_t second = text.find('\n') + 1;
  text[second + 3] ^= 0x01;  // a bit of line 2
  spit(dir / "journal.log", text);
  Journal j(dir.string());
  EXPECT_EQ(j.units("records").size(), 1u);  // only line 1 is trusted
  EXPECT_EQ(j.dropped_lines(), 3u);
  fs::remove_all(dir);
}

TEST(Journal, FallsBackToAnOlderCheckpointWhenTheNewestIsDamagedAndKeepsOnlyTheNewest) {
  const auto dir = fresh_dir("fallback");
  Journal j(dir.string());
  for (uint64_t u = 0; u < 6; ++u) j.record("filter", u, blob_of(u), /*keep=*/3);
  // Only the newest three checkpoint files are kept.
  EXPECT_FALSE(fs::exists(dir / "ckpt/filter-000002.bin"));
  EXPECT_TRUE(fs::exists(dir / "ckpt/filter-000003.bin"));
  std::string b = slurp(dir / "ckpt/filter-000005.bin");
  b[10] ^= 0x40;
  spit(dir / "ckpt/filter-000005.bin", b);
  auto l = j.latest("filter");
  ASSERT_TRUE(l);
  EXPECT_EQ(l->entry.unit, 4u);
  EXPECT_EQ(l->skipped_damaged, 1u);
  fs::remove(dir / "ckpt/filter-000004.bin");
  l = j.latest("filter");
  ASSERT_TRUE(l);
  EXPECT_EQ(l->entry.unit, 3u);
  j.record_done("filter");
  EXPECT_FALSE(fs::exists(dir / "ckpt/filter-000003.bin"));  // a done phase needs none
  fs::remove_all(dir);
}

TEST(Journal, ResetFromForgetsThatPhaseAndTheLaterOnes) {
  const auto dir = fresh_dir("reset");
  const std::vector<std::string> order = {"import", "bsp", "layout", "records", "filter"};
  {
    Journal j(dir.string());
    j.record_done("import");
    j.record_done("bsp");
    j.record("layout", 0, blob_of(0));
    j.record_done("layout");
    j.record("records", 0, blob_of(1));
    j.reset_from("layout", order);
    EXPECT_TRUE(j.phase_done("bsp"));
    EXPECT_FALSE(j.phase_done("layout"));
    EXPECT_TRUE(j.units("records").empty());
    j.record("layout", 0, blob_of(2));
  }
  Journal j(dir.string());
  EXPECT_TRUE(j.phase_done("import"));
  EXPECT_TRUE(j.phase_done("bsp"));
  EXPECT_FALSE(j.phase_done("layout"));
  ASSERT_EQ(j.units("layout").size(), 1u);
  EXPECT_EQ(j.latest("layout")->blob, blob_of(2));
  fs::remove_all(dir);
}

TEST(JobLock, ASecondHolderIsRefusedWithThePidAndTheLockIsFreedOnRelease) {
  const auto dir = fresh_dir("lock");
  {
    JobLock a(dir.string());
    try {
      JobLock b(dir.string());
      FAIL() << "second lock taken";
    } catch (const Error& e) {
      EXPECT_EQ(std::string(e.what()), "job directory " + dir.string() +
                                           " is in use by another specstream process (pid " +
                                           std::to_string(getpid()) + ")");
    }
  }
  EXPECT_NO_THROW(JobLock c(dir.string()));
  fs::remove_all(dir);
}

TEST(Fingerprint, ChangesWithContentSizeAndStaysForTheSameFile) {
  const auto dir = fresh_dir("fp");
  std::string content(5 << 20, 'x');
  for (size_t i = 0; i < content.size(); i += 4096) content[i] = char(i / 4096);
  spit(dir / "a.xyz", content);
  const auto a = fingerprint_input((dir / "a.xyz").string());
  EXPECT_EQ(a.kind, "file");
  EXPECT_EQ(a.size, content.size());
  EXPECT_EQ(fingerprint_input((dir / "a.xyz").string()).hash, a.hash);
  std::string first = content;
  first[100] ^= 1;  // in the first MiB: sampled
  spit(dir / "a.xyz", first);
  EXPECT_NE(fingerprint_input((dir / "a.xyz").string()).hash, a.hash);
  spit(dir / "a.xyz", content + "y");
  EXPECT_NE(fingerprint_input((dir / "a.xyz").string()).size, a.size);
  fs::remove_all(dir);
}

TEST(JobDifferences, NamesEveryChangedParameter) {
  nlohmann::json a = {{"input", {{"size", 10}, {"hash", "0x1"}}}, {"filters", {"gaussian"}}};
  nlohmann::json b = {{"input", {{"size", 12}, {"hash", "0x1"}}}, {"filters", {"lowpass"}}};
  auto d = job_differences(a, b);
  ASSERT_EQ(d.size(), 2u);
  // Keys come in alphabetical order.
  EXPECT_EQ(d[0], "filters: [\"gaussian\"] in the job, [\"lowpass\"] now");
  EXPECT_EQ(d[1], "input.size: 10 in the job, 12 now");
  EXPECT_TRUE(job_differences(a, a).empty());
}
