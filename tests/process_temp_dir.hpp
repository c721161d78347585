// A test process's scratch directory: memory-backed (/dev/shm) when there is one, named after
// the process id, emptied when made and removed with everything in it when the process exits
// normally. (ctest runs every test in a process of its own, so a directory left behind by each
// adds up: gigabytes of /dev/shm after a few runs of the suite.)
#pragma once

#include <unistd.h>

#include <filesystem>
#include <string>
#include <system_error>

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

}  // namespace specstream::test_support
