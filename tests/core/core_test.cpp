#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>

#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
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
