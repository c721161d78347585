// Error types shared by every module.
//
// One base (Error, a std::runtime_error) so the command line can turn any failure into one
// line on stderr and an exit code. FormatError carries where in a file the input went wrong;
// IoError carries the path, the operation and errno; UsageError is a bad option or argument
// (exit 2). Messages are complete sentences a user can act on.
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>

namespace specstream {

class Error : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// Malformed or unsupported input. `where` is "file:line N" or "file: byte offset N".
class FormatError : public Error {
 public:
  using Error::Error;
  static FormatError at_line(const std::string& file, uint64_t line, const std::string& what);
  static FormatError at_offset(const std::string& file, uint64_t offset, const std::string& what);
  static FormatError in_file(const std::string& file, const std::string& what);
};

// A failed system call on a file: message names the operation, the path and strerror(errno).
class IoError : public Error {
 public:
  IoError(const std::string& op, const std::string& path, int err);
  int error_number() const { return errno_; }

 private:
  int errno_;
};

// A bad command-line option or argument (exit code 2).
class UsageError : public Error {
 public:
  using Error::Error;
};

}  // namespace specstream
