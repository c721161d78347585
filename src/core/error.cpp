#include "specstream/core/error.hpp"

#include <cstring>

namespace specstream {

FormatError FormatError::at_line(const std::string& file, uint64_t line, const std::string& what) {
  return FormatError(file + ":" + std::to_string(line) + ": " + what);
}

FormatError FormatError::at_offset(const std::string& file, uint64_t offset,
                                   const std::string& what) {
  return FormatError(file + ": at byte offset " + std::to_string(offset) + ": " + what);
}

FormatError FormatError::in_file(const std::string& file, const std::string& what) {
  return FormatError(file + ": " + what);
}

IoError::IoError(const std::string& op, const std::string& path, int err)
    : Error("cannot " + op + " '" + path + "': " + std::strerror(err)), errno_(err) {}

}  // namespace specstream
