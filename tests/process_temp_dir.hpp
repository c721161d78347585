// A test process's scratch directories. (ctest runs every test in a process of its own, so a
// directory left behind by each adds up: gigabytes of /dev/shm, hundreds of directories in
// /tmp, after a few runs of the suite.)
// - ProcessTempDir: memory-backed (/dev/shm) when there is one, named after the process id,
//   emptied when made and removed with everything in it when the process exits normally.
// - remove_if_passed(dir): a directory the test made itself, removed when the process exits if
//   every test it ran passed (a failed test's files are kept to look at).
#pragma once

#include <unistd.h>

#include <gtest/gtest.h>

#include <filesystem>
#include <string>
#include <system_error>
#include <vector>

namespace specstream::test_support {

class ProcessTempDir {
 public:
  // `under`: where to make it (default: /dev/shm, else the system's temporary directory). A
  // child process that is killed on purpose makes its directory under its parent's, so that
  // the parent's removal takes it too.
  explicit ProcessTempDir(const std::string& prefix, const std::string& under = "")
      : owner_(::getpid()) {
    namespace fs = std::filesystem;
    const fs::path base = !under.empty()                 ? fs::path(under)
                          : fs::is_directory("/dev/shm") ? fs::path("/dev/shm")
                                                         : fs::temp_directory_path();
    path_ = (base / (prefix + std::to_string(owner_))).string();
    fs::remove_all(path_);
    fs::create_directories(path_);
  }
  ~ProcessTempDir() {
    if (::getpid() != owner_) return;  // a forked child never removes its parent's directory
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
  }
  ProcessTempDir(const ProcessTempDir&) = delete;
  ProcessTempDir& operator=(const ProcessTempDir&) = delete;
  const std::string& path() const { return path_; }

 private:
  pid_t owner_;
  std::string path_;
};

// The directories remove_if_passed registered. Made on first use, inside a test, so after
// gtest's UnitTest and destroyed before it.
class PassedTempDirs {
 public:
  static PassedTempDirs& instance() {
    static PassedTempDirs dirs;
    return dirs;
  }
  void add(const std::filesystem::path& d) { dirs_.push_back(d); }
  ~PassedTempDirs() {
    // A forked child never removes its parent's directories.
    if (::getpid() != owner_ || !::testing::UnitTest::GetInstance()->Passed()) return;
    std::error_code ec;
    for (const auto& d : dirs_) std::filesystem::remove_all(d, ec);
  }

 private:
  PassedTempDirs() : owner_(::getpid()) {}
  pid_t owner_;
  std::vector<std::filesystem::path> dirs_;
};

// Registers `d` for removal at exit (if the tests passed) and returns it.
inline const std::filesystem::path& remove_if_passed(const std::filesystem::path& d) {
  PassedTempDirs::instance().add(d);
  return d;
}

}  // namespace specstream::test_support
