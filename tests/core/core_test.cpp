#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <vector>

#ifdef __GLIBC__
#include <malloc.h>
#endif

#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/core/units.hpp"

using namespace specstream;
namespace fs = std::filesystem;

TEST(Units, ParsesByteSizes) {
  EXPECT_EQ(parse_byte_size("512MiB"), 512ull << 20);
  EXPECT_EQ(parse_byte_size("48MiB"), 48ull << 20);
  EXPECT_EQ(parse_byte_size("1.5GiB"), 3ull << 29);
  EXPECT_EQ(parse_byte_size("2GB"), 2000000000ull);
  EXPECT_EQ(parse_byte_size("4096"), 4096ull);
  EXPECT_THROW(parse_byte_size("lots"), UsageError);
  EXPECT_THROW(parse_byte_size("12XB"), UsageError);
  EXPECT_EQ(parse_count("2M"), 2000000ull);
}

TEST(AtomicFile, UncommittedLeavesNothing) {
  fs::path dir = fs::temp_directory_path() / ("ss_core_" + std::to_string(getpid()));
  fs::create_directories(dir);
  std::string target = (dir / "out.bin").string();
  {
    fileio::AtomicFile f(target);
    f.write("hello", 5);
    EXPECT_TRUE(fs::exists(f.temp_path()));
  }
  EXPECT_FALSE(fs::exists(target));
  EXPECT_TRUE(fs::is_empty(dir));
  {
    fileio::AtomicFile f(target);
    f.write("hello", 5);
    f.pwrite("J", 1, 0);
    f.write("!", 1);
    f.commit();
  }
  std::ifstream in(target);
  std::string s;
  in >> s;
  EXPECT_EQ(s, "Jello!");
  fs::remove_all(dir);
}

TEST(FaultInjection, NthWriteFailsWithErrno) {
  fs::path dir = fs::temp_directory_path() / ("ss_fault_" + std::to_string(getpid()));
  fs::create_directories(dir);
  std::string target = (dir / "out.bin").string();
  fileio::arm_fault(fileio::Op::Fsync, 1, ENOSPC);
  try {
    fileio::AtomicFile f(target);
    f.write("abc", 3);
    f.commit();
    FAIL() << "commit should have failed";
  } catch (const IoError& e) {
    EXPECT_EQ(e.error_number(), ENOSPC);
    EXPECT_NE(std::string(e.what()).find("fsync"), std::string::npos);
    EXPECT_NE(std::string(e.what()).find("No space left on device"), std::string::npos);
  }
  fileio::disarm_faults();
  EXPECT_FALSE(fs::exists(target));
  EXPECT_TRUE(fs::is_empty(dir));
  fs::remove_all(dir);
}

TEST(FileSource, DirectoryIsAClearError) {
  try {
    fileio::open_file_source(fs::temp_directory_path().string());
    FAIL();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("is a directory"), std::string::npos);
  }
}

// A large file is read straight from the device by a background thread: the bytes must be
// the file's, whatever the sizes of the reads asked for, with a tail that is not a multiple of
// the device's block, with short transfers, and a read error must surface as the same clear
// error as through the page cache.
namespace {
std::string write_pattern_file(const fs::path& path, uint64_t size) {
  std::vector<char> bytes(size);
  uint64_t x = 0x9E3779B97F4A7C15ull;
  for (uint64_t i = 0; i < size; ++i) {
    x ^= x << 13, x ^= x >> 7, x ^= x << 17;
    bytes[i] = char(x);
  }
  std::ofstream(path, std::ios::binary).write(bytes.data(), std::streamsize(size));
  return std::string(bytes.begin(), bytes.end());
}
std::string read_all(fileio::ByteSource& src, std::vector<size_t> sizes) {
  std::string out;
  std::vector<char> buf(*std::max_element(sizes.begin(), sizes.end()));
  for (size_t k = 0;; ++k) {
    const size_t want = sizes[k % sizes.size()];
    const size_t got = src.read(buf.data(), want);
    out.append(buf.data(), got);
    if (got < want) break;
  }
  return out;
}
}  // namespace

TEST(FileSource, LargeFileReadsGiveTheFileBytes) {
  const fs::path dir = fs::temp_directory_path() / ("ss_direct_" + std::to_string(getpid()));
  fs::create_directories(dir);
  const uint64_t size = fileio::kDirectReadMinBytes + 3 * (4 << 20) + 12345;  // unaligned tail
  const std::string want = write_pattern_file(dir / "big.bin", size);
  const std::string path = (dir / "big.bin").string();
  {
    auto src = fileio::open_file_source(path);
    ASSERT_EQ(src->size().value_or(0), size);
    EXPECT_TRUE(read_all(*src, {1 << 20}) == want);
  }
  {
    auto src = fileio::open_file_source(path);
    EXPECT_TRUE(read_all(*src, {777, 5 << 20, 4096, 1}) == want);
    char c;
    EXPECT_EQ(src->read(&c, 1), 0u);  // still at the end
  }
  // Every read transfers half of what it asks for: the bytes are still the file's.
  fileio::arm_fault(fileio::Op::Read, 1, fileio::kShortTransfer, true);
  {
    auto src = fileio::open_file_source(path);
    const std::string got = read_all(*src, {3 << 20});
    fileio::disarm_faults();
    EXPECT_TRUE(got == want);
  }
  fileio::disarm_faults();
  // The third read fails: the error names the operation and the file, after the bytes the
  // reads before it gave.
  fileio::arm_fault(fileio::Op::Read, 3, EIO);
  try {
    auto src = fileio::open_file_source(path);
    std::string got;
    std::vector<char> buf(1 << 20);
    for (size_t n; (n = src->read(buf.data(), buf.size())) > 0;) got.append(buf.data(), n);
    FAIL() << "the read error was lost (" << got.size() << " bytes read)";
  } catch (const IoError& e) {
    EXPECT_EQ(e.error_number(), EIO);
    EXPECT_NE(std::string(e.what()).find("read"), std::string::npos);
    EXPECT_NE(std::string(e.what()).find(path), std::string::npos);
  }
  fileio::disarm_faults();
  fs::remove_all(dir);
}

// limit_heap_fragmentation() keeps blocks above its threshold out of the heap's arenas even
// after the C library's own threshold has risen: glibc raises it to the size of any mapped
// block that is freed, after which a 1 MiB block comes from the heap (mallinfo2's count of
// mapped blocks does not move); with the limit in force it is mapped again. (A block the heap
// can serve from free space it already holds is served there; malloc_trim empties it first.)
TEST(Memory, LargeBlocksAreMappedEvenAfterTheDefaultThresholdRose) {
#if !defined(__GLIBC__) || defined(__SANITIZE_ADDRESS__)
  GTEST_SKIP() << "needs glibc's own allocator";
#else
  auto mapped_blocks = [] { return mallinfo2().hblks; };
  auto touch = [](void* p, size_t n) {
    static_cast<volatile char*>(p)[0] = 1;
    static_cast<volatile char*>(p)[n - 1] = 1;
  };
  constexpr size_t kBlock = size_t(1) << 20;
  // A freed 4 MiB mapped block raises the default threshold above 1 MiB.
  void* big = std::malloc(size_t(4) << 20);
  ASSERT_NE(big, nullptr);
  touch(big, size_t(4) << 20);
  std::free(big);
  const size_t before = mapped_blocks();
  void* a = std::malloc(kBlock);
  ASSERT_NE(a, nullptr);
  touch(a, kBlock);
  EXPECT_EQ(mapped_blocks(), before) << "the default threshold was expected to have risen";
  std::free(a);
  malloc_trim(0);

  limit_heap_fragmentation(64 << 10);
  void* b = std::malloc(kBlock);
  ASSERT_NE(b, nullptr);
  touch(b, kBlock);
  EXPECT_EQ(mapped_blocks(), before + 1);
  std::free(b);
  EXPECT_EQ(mapped_blocks(), before);
  void* small = std::malloc(16 << 10);  // below the limit: still the heap's
  ASSERT_NE(small, nullptr);
  touch(small, 16 << 10);
  EXPECT_EQ(mapped_blocks(), before);
  std::free(small);
#endif
}

// trim_scratch keeps a scratch array up to the keep size (so warm calls allocate nothing) and
// gives back one that an outlier input grew beyond it.
TEST(Memory, TrimScratchGivesBackOnlyWhatIsAboveTheKeepSize) {
  std::vector<float> typical(1000), outlier(kScratchKeepBytes / sizeof(float) + 1);
  const float* kept = typical.data();
  trim_scratch(typical);
  EXPECT_EQ(typical.data(), kept);
  EXPECT_EQ(typical.size(), 1000u);
  trim_scratch(outlier);
  EXPECT_EQ(outlier.capacity(), 0u);
  std::vector<double> at_limit(kScratchKeepBytes / sizeof(double));
  trim_scratch(at_limit);
  EXPECT_EQ(at_limit.size(), kScratchKeepBytes / sizeof(double));
}

// release_free_heap() gives back the free pages between blocks still in use, which freeing
// alone leaves resident: 64 MiB of 16 KiB blocks, every other one freed, stay in RssAnon until
// the call, and most of the freed half leaves it after.
TEST(Memory, ReleaseFreeHeapReturnsTheHolesBetweenLiveBlocks) {
#if !defined(__GLIBC__) || defined(__SANITIZE_ADDRESS__)
  GTEST_SKIP() << "needs glibc's own allocator";
#else
  constexpr size_t kBlock = 16 << 10, kBlocks = 4096;  // 64 MiB, below the mmap threshold
  std::vector<char*> blocks(kBlocks);
  for (auto& b : blocks) {
    b = static_cast<char*>(std::malloc(kBlock));
    ASSERT_NE(b, nullptr);
    std::memset(b, 1, kBlock);
  }
  for (size_t i = 0; i < kBlocks; i += 2) {
    std::free(blocks[i]);
    blocks[i] = nullptr;
  }
  const uint64_t held = read_memory_use().rss_anon;
  release_free_heap();
  const uint64_t after = read_memory_use().rss_anon;
  EXPECT_GT(held, after + (20u << 20)) << "held " << held << ", after " << after;
  for (char* b : blocks) std::free(b);
#endif
}
