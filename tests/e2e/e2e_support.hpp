// Helpers for end-to-end tests that run the built `specstream` command.
#pragma once

#include <sys/wait.h>
#include <unistd.h>

#include <array>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

#include "process_temp_dir.hpp"
#include "specstream/io/point_stream.hpp"

namespace e2e {

struct CommandResult {
  int exit_code = -1;
  std::string output;  // stdout and stderr
};

// Sanitizer builds run the heavy end-to-end tests at a smaller size (they are ~5x slower).
#if defined(__SANITIZE_ADDRESS__)
inline constexpr bool kSanitized = true;
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
inline constexpr bool kSanitized = true;
#else
inline constexpr bool kSanitized = false;
#endif
#else
inline constexpr bool kSanitized = false;
#endif

// A whole file's bytes, and writing them back (for damage tests).
inline std::string slurp(const std::filesystem::path& p) {
  std::ifstream in(p, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}
inline void spit(const std::filesystem::path& p, const std::string& s) {
  std::ofstream out(p, std::ios::binary | std::ios::trunc);
  out << s;
}

inline CommandResult run(const std::string& args) {
  CommandResult r;
  const std::string cmd = std::string(SPECSTREAM_CLI) + " " + args + " 2>&1";
  FILE* p = popen(cmd.c_str(), "r");
  if (!p) return r;
  std::array<char, 4096> buf;
  size_t n;
  while ((n = fread(buf.data(), 1, buf.size(), p)) > 0) r.output.append(buf.data(), n);
  const int status = pclose(p);
  r.exit_code = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
  return r;
}

inline std::filesystem::path temp_dir(const std::string& name) {
  auto d = std::filesystem::temp_directory_path() /
           ("specstream-e2e-" + name + "-" + std::to_string(getpid()));
  std::filesystem::remove_all(d);
  std::filesystem::create_directories(d);
  return specstream::test_support::remove_if_passed(d);
}

inline std::vector<specstream::Point> read_all(const std::string& path) {
  auto reader = specstream::io::open_point_reader(path);
  std::vector<specstream::Point> pts, batch(65536);
  while (size_t n = reader->read(batch.data(), batch.size()))
    pts.insert(pts.end(), batch.begin(), batch.begin() + n);
  return pts;
}

}  // namespace e2e
