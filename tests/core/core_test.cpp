#include <fcntl.h>
#include <gtest/gtest.h>
#include <sys/mman.h>
#include <unistd.h>

#include <algorithm>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <vector>

#if defined(__GLIBC__) && !defined(SPECSTREAM_WITH_JEMALLOC)
#include <malloc.h>
#endif

#include "specstream/core/checksum.hpp"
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

// An output allowed direct I/O: once it passes kDirectWriteMinBytes its appends go past the
// page cache, written by a background thread. The bytes must be the ones written, whatever the
// sizes of the writes, with checkpoints (the durable prefix and its hash) at unaligned lengths,
// header patches (in the file and in the block still pending), a reopen at an unaligned
// length, short transfers; a write error surfaces as the same clear error; and the bytes
// written directly are not left in the page cache.
namespace {
std::string pattern(uint64_t size, uint64_t seed) {
  std::string bytes(size, '\0');
  uint64_t x = seed;
  for (char& c : bytes) {
    x ^= x << 13, x ^= x >> 7, x ^= x << 17;
    c = char(x);
  }
  return bytes;
}
std::string file_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}
// Pages of the file from byte `from` on that are in the page cache, of all those pages.
double cached_fraction(const std::string& path, uint64_t from) {
  const int fd = ::open(path.c_str(), O_RDONLY);
  const off_t size = ::lseek(fd, 0, SEEK_END);
  void* map = ::mmap(nullptr, size_t(size), PROT_READ, MAP_SHARED, fd, 0);
  const size_t pages = (size_t(size) + 4095) / 4096;
  std::vector<unsigned char> in(pages);
  ::mincore(map, size_t(size), in.data());
  in.erase(in.begin(), in.begin() + std::ptrdiff_t(from / 4096));
  ::munmap(map, size_t(size));
  ::close(fd);
  return double(std::count_if(in.begin(), in.end(), [](unsigned char c) { return c & 1; })) /
         double(pages);
}
bool takes_direct_writes(const fs::path& dir) {
  const std::string probe = (dir / "probe").string();
  const int fd = ::open(probe.c_str(), O_WRONLY | O_CREAT | O_DIRECT, 0644);
  if (fd >= 0) ::close(fd);
  fs::remove(probe);
  return fd >= 0;
}
}  // namespace

TEST(AtomicFile, DirectAppendsGiveTheBytesWritten) {
  const fs::path dir = fs::temp_directory_path() / ("ss_dwrite_" + std::to_string(getpid()));
  fs::create_directories(dir);
  const std::string target = (dir / "out.bin").string(), temp = (dir / "out.part").string();
  const uint64_t size = fileio::kDirectWriteMinBytes + (5 << 20) + 777;
  const std::string want = pattern(size, 0x9E3779B97F4A7C15ull);
  std::string expect = want;
  expect.replace(0, 6, "HEADER");
  fileio::disarm_faults();
  uint64_t durable = 0;
  {
    fileio::AtomicFile f(target, 1 << 20, temp);
    f.allow_direct_io();
    const size_t sizes[] = {1, 4095, 333333, 3 << 20, 70000, 4096, 12345};
    uint64_t at = 0;
    for (size_t k = 0; at < size; ++k) {
      const size_t n = std::min<uint64_t>(sizes[k % 7], size - at);
      f.write(want.data() + at, n);
      at += n;
      if (k % 5 == 3 && at > fileio::kDirectWriteMinBytes) {
        ASSERT_EQ(f.checkpoint(), at);
        ASSERT_EQ(fs::file_size(temp), at);
        ASSERT_TRUE(f.durable().hash.has_value());
        ASSERT_EQ(*f.durable().hash, xxh64(want.data(), at, 0)) << "after " << at << " bytes";
        if (durable == 0) durable = at;
      }
    }
    // A patch of bytes still pending: the block written later carries it.
    f.pwrite("TAIL", 4, size - 4);
    expect.replace(size - 4, 4, "TAIL");
    f.pwrite("HEADER", 6, 0);
    f.commit();
  }
  ASSERT_GT(durable, 0u);
  if (takes_direct_writes(dir)) {
    // (The first kDirectWriteMinBytes go through the page cache.)
    EXPECT_LT(cached_fraction(target, fileio::kDirectWriteMinBytes + (1 << 20)), 0.1)
        << "the appends went through the page cache";
  }
  EXPECT_TRUE(file_bytes(target) == expect);

  // Killed after a checkpoint at an unaligned length: the reopened file (its durable prefix
  // checked against the checkpoint's hash) goes on directly, the partial block read back, every
  // write transferring half of what it asks for.
  {
    fileio::AtomicFile f(target + "2", 1 << 20, temp);
    f.allow_direct_io();
    f.write(want.data(), durable);
    (void)f.checkpoint();
    f.write(want.data() + durable, 1 << 20);  // lost with the kill
    f.abandon();
  }
  {
    auto f =
        fileio::AtomicFile::reopen(target + "2", temp, {durable, xxh64(want.data(), durable, 0)});
    f->allow_direct_io();
    fileio::arm_fault(fileio::Op::Write, 1, fileio::kShortTransfer, true);
    for (uint64_t at = durable; at < size; at += 1 << 19)
      f->write(want.data() + at, std::min<uint64_t>(1 << 19, size - at));
    f->commit();
    fileio::disarm_faults();
  }
  EXPECT_TRUE(file_bytes(target + "2") == want);

  // A failed direct write: the error names the operation and the file, and nothing is left.
  try {
    fileio::AtomicFile f(target + "3");
    f.allow_direct_io();
    f.write(want.data(), fileio::kDirectWriteMinBytes);
    fileio::arm_fault(fileio::Op::Write, 2, EIO);
    f.write(want.data(), 8 << 20);
    f.commit();
    FAIL() << "the write error was lost";
  } catch (const IoError& e) {
    EXPECT_EQ(e.error_number(), EIO);
    EXPECT_NE(std::string(e.what()).find("write"), std::string::npos);
    EXPECT_NE(std::string(e.what()).find(target + "3"), std::string::npos);
  }
  fileio::disarm_faults();
  EXPECT_FALSE(fs::exists(target + "3"));
  fs::remove_all(dir);
}

// limit_heap_fragmentation() keeps blocks above its threshold out of the heap's arenas even
// after the C library's own threshold has risen: glibc raises it to the size of any mapped
// block that is freed, after which a 1 MiB block comes from the heap (mallinfo2's count of
// mapped blocks does not move); with the limit in force it is mapped again. (A block the heap
// can serve from free space it already holds is served there; malloc_trim empties it first.)
TEST(Memory, LargeBlocksAreMappedEvenAfterTheDefaultThresholdRose) {
#if !defined(__GLIBC__) || defined(__SANITIZE_ADDRESS__) || defined(SPECSTREAM_WITH_JEMALLOC)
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
#if (!defined(__GLIBC__) && !defined(SPECSTREAM_WITH_JEMALLOC)) || defined(__SANITIZE_ADDRESS__)
  GTEST_SKIP() << "needs glibc's allocator or jemalloc";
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
