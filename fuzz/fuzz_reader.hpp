// Shared body of the point-reader fuzz targets: parse the input as the given format, twice,
// once from a source that knows its size (header counts checked up front) and once from one
// that does not (a pipe: only the streaming checks apply), in lenient and strict mode. Only
// specstream::Error may escape the reader; anything else (and any sanitizer report) is a bug.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/io/point_stream.hpp"

namespace specstream::fuzz {

class UnsizedSource final : public fileio::ByteSource {
 public:
  UnsizedSource(const uint8_t* data, size_t n) : data_(data), n_(n) {}
  size_t read(void* dst, size_t n) override {
    // Short, uneven refills exercise records that straddle buffer boundaries.
    const size_t k = std::min({n, n_ - pos_, size_t(1) + (pos_ * 7919) % 5000});
    if (k) std::memcpy(dst, data_ + pos_, k);
    pos_ += k;
    return k;
  }
  const std::string& name() const override { return name_; }
  std::optional<uint64_t> size() const override { return std::nullopt; }

 private:
  const uint8_t* data_;
  size_t n_, pos_ = 0;
  std::string name_ = "fuzz-pipe";
};

inline void run_reader(const uint8_t* data, size_t size, const char* format) {
  static std::vector<Point> batch(97);
  for (int mode = 0; mode < 4; ++mode) {
    io::ReadOptions options;
    options.drop_invalid = (mode & 2) == 0;
    // A small buffer makes records and lines straddle refills (and keeps runs fast).
    options.buffer_bytes = (mode & 1) ? 300 : 4096;
    try {
      std::unique_ptr<fileio::ByteSource> src;
      if (mode & 1) src = std::make_unique<UnsizedSource>(data, size);
      else src = fileio::memory_source(data, size, "fuzz-input");
      auto reader = io::open_point_reader(std::move(src), format, options);
      uint64_t total = 0;
      while (size_t n = reader->read(batch.data(), batch.size())) {
        total += n;
        for (size_t i = 0; i < n; ++i)  // every point handed out obeys the policy
          if (!finite_position(batch[i])) __builtin_trap();
      }
      if (reader->info().count && total + reader->dropped_points() > *reader->info().count &&
          reader->info().format.rfind("ply", 0) == 0)
        __builtin_trap();  // never more vertices than the header declared
    } catch (const Error&) {
    }
  }
}

}  // namespace specstream::fuzz
