// Scratch directories a test process removes when it exits, if every test it ran passed (a
// failed test's files are kept to look at). ctest runs every test in a process of its own, so
// directories left behind by each add up run after run.
#pragma once

#include <unistd.h>

#include <filesystem>
#include <system_error>
#include <vector>

#include <gtest/gtest.h>

namespace specstream::test_support {

class PassedTempDirs {
 public:
  // (Made on first use, inside a test, so after gtest's UnitTest and destroyed before it.)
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
